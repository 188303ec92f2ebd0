"""How a `MeshField` is built: exact geometry on a triangle mesh, and the two passes over the grid.

Mesh preparation (vertex welding, edge-connected components, each shell's orientation, vertex
clustering of dense user meshes), the exact kernels (point-triangle distance, solid angles for the
generalised winding number), and the grid passes: exact node distances by octree culling
(`grid_distances`) and inside flags by signed ray crossings along one axis (`ray_inside`), which
`MeshField` votes over x, y and z. numpy only, like the rest of core/.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

_BATCH_NODES = 32768   # grid nodes per batch of the grid build (bounds its memory)


# ---------------------------------------------------------------- mesh preparation

def merge_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weld coincident vertices (meshes from Blender split them at seams) and drop degenerate faces."""
    ext = float(np.ptp(vertices, axis=0).max()) if len(vertices) else 1.0
    tol = 1e-7 * max(ext, 1e-9)
    keys = np.round((vertices - vertices.min(0)) / tol).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    verts = vertices[first]
    faces = inverse.reshape(-1)[faces]
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    return verts, faces[area2 > 1e-12 * ext * ext]


def components(faces: np.ndarray, n_verts: int) -> np.ndarray:
    """Connected component (0..C-1) of every face; faces are connected when they share an edge.

    Edge (not vertex) adjacency keeps closed shells that merely touch at a corner apart (our box
    chairs' legs touch the seat's corners). Vectorised union-find over the face graph.
    """
    nf = len(faces)
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    key = e[:, 0] * np.int64(n_verts) + e[:, 1]
    order = np.argsort(key, kind="stable")
    key, fid = key[order], np.tile(np.arange(nf), 3)[order]
    same = key[1:] == key[:-1]
    u, v = fid[:-1][same], fid[1:][same]
    parent = np.arange(nf)
    while True:
        pu, pv = parent[u], parent[v]
        if np.array_equal(pu, pv):
            break
        np.minimum.at(parent, np.maximum(pu, pv), np.minimum(pu, pv))  # hook roots onto smaller roots
        while True:  # pointer jumping until every face points at its root
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand
    return np.unique(parent, return_inverse=True)[1].reshape(-1)


def shell_orientation(a: np.ndarray, b: np.ndarray, c: np.ndarray, comp: np.ndarray,
                      comp_starts: np.ndarray) -> np.ndarray:
    """Orientation of every component (+1 outward, -1 inside out) from its signed volume.

    Faces (vertex arrays a, b, c) are sorted by component `comp`, which starts at `comp_starts`.
    The volume is taken about the component's own area-weighted centre so an open shell still
    gets a sensible sign.
    """
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    centre = np.add.reduceat((a + b + c) / 3 * area[:, None], comp_starts) / np.maximum(
        np.add.reduceat(area, comp_starts), 1e-30)[:, None]
    o = centre[comp]
    vol = np.add.reduceat(np.einsum("ij,ij->i", a - o, np.cross(b - o, c - o)), comp_starts)
    return np.where(vol < 0, -1.0, 1.0)


def cluster_mesh(vertices: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: vertices in one `cell`-sized voxel merge into their mean, collapsed and
    repeated triangles are dropped. Moves the surface by at most about a cell; thin parts thinner
    than a cell may collapse (fine for the sensors, whose cells are 5-30 cm)."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    keys = np.floor((v - v.min(0)) / cell).astype(np.int64)
    _, inv, counts = _unique_rows(keys, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    merged = np.zeros((len(counts), 3))
    np.add.at(merged, inv, v)
    merged /= counts[:, None]
    nf = inv[f]
    nf = nf[(nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])]
    _, first = _unique_rows(np.sort(nf, axis=1), return_index=True)
    return merged, nf[np.sort(first)]


def _unique_rows(keys: np.ndarray, **kwargs: bool) -> tuple[np.ndarray, ...]:
    """np.unique(keys, axis=0, **kwargs) for (N, 3) non-negative integers: the rows packed into one
    int64 each (in the same lexicographic order), which sorts ~10x faster than rows; the same
    results (uniques as rows, indices, inverse, counts)."""
    span = keys.max(0) + 1 if len(keys) else np.ones(3, np.int64)
    if len(keys) == 0 or keys.min() < 0 or float(np.prod(span.astype(np.float64))) >= 2.0 ** 62:
        return np.unique(keys, axis=0, **kwargs)
    packed = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    out = np.unique(packed, **kwargs)
    rows = np.stack([out[0] // (span[1] * span[2]), out[0] // span[2] % span[1], out[0] % span[2]], 1)
    return (rows, *out[1:])


# ---------------------------------------------------------------- exact kernels

def closest_offsets(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """p minus its closest point on the triangle, (P, 3), for points p (P, 3) and triangles tri
    (P, 12) row by row (Ericson's regions).

    tri rows are (a, ab, ac, |ab|^2, |ac|^2, ab.ac); the closest point is a + v ab + w ac.
    """
    a, ab, ac = tri[:, 0:3], tri[:, 3:6], tri[:, 6:9]
    ab2, ac2, abac = tri[:, 9], tri[:, 10], tri[:, 11]
    ap = p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    d3, d4 = d1 - ab2, d2 - abac     # ab.bp, ac.bp
    d5, d6 = d1 - abac, d2 - ac2     # ab.cp, ac.cp
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        v = np.where(den != 0, vb / den, 0.0)
        w = np.where(den != 0, vc / den, 0.0)
        # Regions from lowest to highest priority; each overwrites the ones before it.
        e1, e2 = d4 - d3, d5 - d6
        m = (va <= 0) & (e1 >= 0) & (e2 >= 0)                       # edge bc
        t = np.where(m, e1 / np.where(e1 + e2 != 0, e1 + e2, 1.0), 0.0)
        v, w = np.where(m, 1 - t, v), np.where(m, t, w)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)                       # edge ac
        t = d2 / np.where(d2 - d6 != 0, d2 - d6, 1.0)
        v, w = np.where(m, 0.0, v), np.where(m, t, w)
        m = (d6 >= 0) & (d5 <= d6)                                  # vertex c
        v, w = np.where(m, 0.0, v), np.where(m, 1.0, w)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)                       # edge ab
        t = d1 / np.where(d1 - d3 != 0, d1 - d3, 1.0)
        v, w = np.where(m, t, v), np.where(m, 0.0, w)
        m = (d3 >= 0) & (d4 <= d3)                                  # vertex b
        v, w = np.where(m, 1.0, v), np.where(m, 0.0, w)
        m = (d1 <= 0) & (d2 <= 0)                                   # vertex a
        v, w = np.where(m, 0.0, v), np.where(m, 0.0, w)
    return ap - v[:, None] * ab - w[:, None] * ac


def point_triangle_dist2(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Squared distance from points p (P, 3) to triangles tri (P, 12) row by row (`closest_offsets`)."""
    q = closest_offsets(p, tri)
    return np.einsum("ij,ij->i", q, q)


def pair_distances(points: np.ndarray, tri: np.ndarray, pp: np.ndarray, pt: np.ndarray,
                    chunk: int = 32768) -> np.ndarray:
    """Distances from points[pp[i]] to triangle tri[pt[i]] for every pair i, in cache-sized chunks.

    Chunking makes this ~7x faster than one pass over millions of pairs (numpy temporaries stay in
    cache).
    """
    out = np.empty(len(pp))
    for s in range(0, len(pp), chunk):
        out[s:s + chunk] = point_triangle_dist2(points[pp[s:s + chunk]], tri[pt[s:s + chunk]])
    return np.sqrt(out, out=out)


def pair_offsets(points: np.ndarray, tri: np.ndarray, pp: np.ndarray, pt: np.ndarray,
                 chunk: int = 8192) -> tuple[np.ndarray, np.ndarray]:
    """`pair_distances` and the offsets from each pair's closest point to its point ((N, 3),
    `closest_offsets`), in chunks that keep numpy's temporaries in cache."""
    q = np.empty((len(pp), 3))
    for s in range(0, len(pp), chunk):
        q[s:s + chunk] = closest_offsets(points[pp[s:s + chunk]], tri[pt[s:s + chunk]])
    return np.sqrt(np.einsum("ij,ij->i", q, q)), q


def solid_angles(p: np.ndarray, va: np.ndarray, vb: np.ndarray, vc: np.ndarray) -> np.ndarray:
    """(P, F) signed solid angles of triangles (vertex arrays (F, 3)) seen from points (P, 3).

    Van Oosterom-Strackee: tan(omega / 2) = a.(b x c) / (|a||b||c| + (a.b)|c| + (a.c)|b| + (b.c)|a|).
    Written per coordinate on (P, F) arrays, which numpy runs much faster than (P, F, 3) einsums.
    """
    ax, ay, az = (va[None, :, i] - p[:, i, None] for i in range(3))
    bx, by, bz = (vb[None, :, i] - p[:, i, None] for i in range(3))
    cx, cy, cz = (vc[None, :, i] - p[:, i, None] for i in range(3))
    la = np.sqrt(ax * ax + ay * ay + az * az)
    lb = np.sqrt(bx * bx + by * by + bz * bz)
    lc = np.sqrt(cx * cx + cy * cy + cz * cz)
    num = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
    den = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc + (ax * cx + ay * cy + az * cz) * lb
           + (bx * cx + by * cy + bz * cz) * la)
    return 2.0 * np.arctan2(num, den)


# ---------------------------------------------------------------- the grid passes

def _octants(depth: int) -> np.ndarray:
    """(8^depth, 3) offsets of a block's children `depth` levels down, in its child units."""
    r = range(2 ** depth)
    return np.array([[i, j, k] for i in r for j in r for k in r])


_TOP_BLOCKS = 64        # about this many top-level blocks; each tests every triangle
_SLACK = 1e-9           # m: the culling bounds' allowance for rounding (distances are ~0.01-1 m)
_GRADIENT_MIN = 1e-6    # m: closer than this to a triangle, its distance's gradient is not trusted
_DEPTH2_MAX = 4_000_000  # (pair, node) bounds held at once when 4^3-node blocks go straight to nodes
_MAX_WORKERS = 4        # threads sharing the grid's top-level batches


def grid_distances(tri: np.ndarray, lo: np.ndarray, n: np.ndarray, h: float) -> np.ndarray:
    """Exact unsigned distance at every grid node, by octree culling of (block, triangle) pairs.

    Blocks of 2^l nodes halve down to single nodes; a child block keeps triangle t only if t can be
    the nearest triangle of one of its nodes p. From the parent's centre c, where t's distance d_t(c)
    and closest point are exact: d_t is convex (distance to a convex set), so d_t(p) >= d_t(c) +
    g_t . (p - c) with g_t its gradient at c, and the nearest triangle's closest point x bounds every
    node's distance from above, d(p) <= |p - x|; both are taken at the child's worst node (a corner
    of its cube of nodes).
    Every node's nearest triangle survives, so each node's distance is the minimum of the same exact
    point-triangle distances as without culling (the same numbers), while dense meshes, whose far
    nodes see many near-equidistant triangles, test a few per node instead of dozens (`MeshField`
    builds a 2.4k-triangle chair in about a fifth of the time the plain 2 r test took).
    Top-level blocks are processed in batches of about _BATCH_NODES nodes so memory stays bounded.
    """
    nf = len(tri)
    top = 0
    while top < 10 and np.prod(-(-n // 2 ** top)) > _TOP_BLOCKS:
        top += 1
    tops = np.stack(np.meshgrid(*[np.arange(-(-k // 2 ** top)) for k in n], indexing="ij"),
                    -1).reshape(-1, 3)
    out = np.empty(tuple(n))
    per_batch = max(1, _BATCH_NODES // 8 ** top)

    def batch(start: int) -> None:
        coords = tops[start:start + per_batch]
        pb = np.repeat(np.arange(len(coords)), nf)
        pt = np.tile(np.arange(nf), len(coords))
        lower = np.full(len(pb), -np.inf)
        level = top
        while level > 0:
            # Blocks of 4^3 nodes go straight to their nodes: measuring every candidate at the
            # 2^3 blocks in between costs more than the looser bounds it saves at the nodes.
            depth = 2 if level == 2 and len(pb) * 64 <= _DEPTH2_MAX else 1
            coords, pb, pt, lower = _cull_to_children(tri, lo, n, h, level, coords, pb, pt, depth)
            level -= depth
        out[coords[:, 0], coords[:, 1], coords[:, 2]] = _node_distances(lo + h * coords.astype(np.float64), tri,
                                                                        pb, pt, lower)

    # Batches are independent and write disjoint nodes; numpy releases the GIL in its array work,
    # so threads (one per core, at most 4) share the build.
    starts = range(0, len(tops), per_batch)
    workers = min(_MAX_WORKERS, os.cpu_count() or 1, len(starts))
    if workers > 1:
        with ThreadPoolExecutor(workers) as pool:
            list(pool.map(batch, starts))
    else:
        for start in starts:
            batch(start)
    return out


def _node_distances(nodes: np.ndarray, tri: np.ndarray, pb: np.ndarray, pt: np.ndarray,
                    lower: np.ndarray) -> np.ndarray:
    """Each node's distance: the minimum over its candidate pairs (node pb, triangle pt, sorted by
    node), given a lower bound of each pair's distance. The candidate with the lowest bound is
    measured first; only those whose bound does not exceed that distance are measured too, so
    the minimum is the same number with about one point-triangle distance per node."""
    starts = np.flatnonzero(np.r_[True, pb[1:] != pb[:-1]])
    low = np.minimum.reduceat(lower, starts)
    hit = np.flatnonzero(lower == low[pb])
    first = hit[np.r_[True, pb[hit[1:]] != pb[hit[:-1]]]]                 # lowest bound of each node
    dmin = pair_distances(nodes, tri, pb[first], pt[first])
    rest = lower <= dmin[pb] + _SLACK
    rest[first] = False
    if rest.any():
        d = pair_distances(nodes, tri, pb[rest], pt[rest])
        np.minimum.at(dmin, pb[rest], d)
    return dmin


def _cull_to_children(tri: np.ndarray, lo: np.ndarray, n: np.ndarray, h: float, level: int, coords: np.ndarray,
                      pb: np.ndarray, pt: np.ndarray, depth: int = 1,
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One step of `grid_distances`: blocks of 2^level nodes (`coords`, with their candidate pairs
    (block pb, triangle pt), sorted by block) -> their children `depth` levels down (8^depth each),
    each child's candidates, and a lower bound of each candidate's distance from any node of its
    child."""
    size, half = 2 ** level, 2 ** (level - depth)
    octants = _octants(depth)
    centres = lo + h * (coords * size + (size - 1) / 2.0)
    d, q = pair_offsets(centres, tri, pb, pt)
    starts = np.flatnonzero(np.r_[True, pb[1:] != pb[:-1]])
    nearest = np.minimum.reduceat(d, starts)
    hit = np.flatnonzero(d == nearest[pb])
    first = hit[np.r_[True, pb[hit[1:]] != pb[hit[:-1]]]]                 # each block's nearest pair
    x = centres - q[first]                                                # a point on the mesh per block
    e = h * (half - 1) / 2.0                                              # a child's nodes: its centre +- e
    off = h * (octants * half + (half - 1) / 2.0 - (size - 1) / 2.0)        # child centre - parent centre
    child = coords[:, None, :] * 2 ** depth + octants[None]               # (B, 8^depth, 3)
    # Upper bound: the farthest node of the child from x (a corner of its cube of nodes).
    gap = np.abs(centres[:, None] + off[None] - x[:, None]) + e
    upper = np.sqrt(np.einsum("bki,bki->bk", gap, gap)) + _SLACK
    upper[~np.all(child * half < n, axis=-1)] = -np.inf                   # children beyond the grid: none
    # Lower bound: the tangent plane d_t + g_t . (p - c) at the child's lowest node, d_t + g_t . off
    # - e |g_t|_1. Where c is (numerically) on the triangle, the gradient is undefined or rounding
    # noise, and d_t - |p - c| is used.
    flat = d > _GRADIENT_MIN
    g = np.zeros_like(q)
    np.divide(q, d[:, None], out=g, where=flat[:, None])
    base = np.where(flat, d - e * np.abs(g).sum(1), -(np.linalg.norm(off, axis=1).max() + e * math.sqrt(3.0)))
    lower = g @ off.T + base[:, None]                                     # (P, 8^depth)
    keep = lower <= upper[pb]
    k_of, p_of = np.nonzero(keep.T)                                       # child-major: grouped by child
    cid = k_of * len(coords) + pb[p_of]
    used = np.zeros(len(octants) * len(coords), bool)
    used[cid] = True
    kk, bb = np.divmod(np.flatnonzero(used), len(coords))
    return child[bb, kk], (np.cumsum(used) - 1)[cid], pt[p_of], lower[p_of, k_of]


def ray_inside(va: np.ndarray, vb: np.ndarray, vc: np.ndarray, orientation: np.ndarray,
               face_comp: np.ndarray, lo: np.ndarray, n: np.ndarray, h: float, axis: int) -> np.ndarray:
    """(nx, ny, nz) inside flags from rays along `axis` through every grid column.

    Signed crossings: entering a shell (outward normal against the ray) counts +1, leaving -1,
    with each component's orientation made outward first (`orientation`, per component, from
    `shell_orientation`; `face_comp`: every face's component); a node is
    inside where the running sum is > 0, i.e. inside any shell (the nonzero rule), so
    overlapping shells, even inside one component, need no special care. Rays are offset by
    a tiny irrational fraction of the spacing so they never pass exactly through edges.
    """
    u, w = [k for k in range(3) if k != axis]
    jit = h * 1e-4 * np.array([math.sqrt(2.0), math.sqrt(3.0)])
    a, b, c = va, vb, vc
    # 2D edge vectors in the (u, w) plane; twice the signed projected area.
    area = (b[:, u] - a[:, u]) * (c[:, w] - a[:, w]) - (b[:, w] - a[:, w]) * (c[:, u] - a[:, u])
    tri = np.flatnonzero(np.abs(area) > 1e-15)
    pts = np.stack([a[tri], b[tri], c[tri]], 1)                      # (T, 3, 3)
    i0 = np.ceil((pts[:, :, u].min(1) - lo[u] - jit[0]) / h).astype(np.int64).clip(0, n[u])
    i1 = np.floor((pts[:, :, u].max(1) - lo[u] - jit[0]) / h).astype(np.int64).clip(-1, n[u] - 1)
    j0 = np.ceil((pts[:, :, w].min(1) - lo[w] - jit[1]) / h).astype(np.int64).clip(0, n[w])
    j1 = np.floor((pts[:, :, w].max(1) - lo[w] - jit[1]) / h).astype(np.int64).clip(-1, n[w] - 1)
    nu, nw = np.maximum(i1 - i0 + 1, 0), np.maximum(j1 - j0 + 1, 0)
    cnt = nu * nw
    diff = np.zeros((n[u], n[w], n[axis] + 1))
    if cnt.sum() > 0:
        ti = np.repeat(np.arange(len(tri)), cnt)
        k = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        iu = i0[ti] + k // nw[ti]
        iw = j0[ti] + k % nw[ti]
        pu, pw = lo[u] + iu * h + jit[0], lo[w] + iw * h + jit[1]
        A, B, C = pts[ti, 0], pts[ti, 1], pts[ti, 2]
        ar = area[tri][ti]
        # Barycentric coordinates of the ray in the projected triangle.
        l1 = ((pu - A[:, u]) * (C[:, w] - A[:, w]) - (pw - A[:, w]) * (C[:, u] - A[:, u])) / ar
        l2 = ((B[:, u] - A[:, u]) * (pw - A[:, w]) - (B[:, w] - A[:, w]) * (pu - A[:, u])) / ar
        hit = (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
        ti, iu, iw, l1, l2 = ti[hit], iu[hit], iw[hit], l1[hit], l2[hit]
        A, B, C = A[hit], B[hit], C[hit]
        x = A[:, axis] + l1 * (B[:, axis] - A[:, axis]) + l2 * (C[:, axis] - A[:, axis])
        # The normal's axis component has the sign of the projected area, with (u, w, axis)
        # right-handed; against the ray (negative) means entering.
        handed = 1.0 if (axis, u, w) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
        step = -np.sign(area[tri][ti]) * handed * orientation[face_comp[tri[ti]]]
        kk = np.clip(np.floor((x - lo[axis]) / h).astype(np.int64) + 1, 0, n[axis])
        np.add.at(diff, (iu, iw, kk), step)
    winding = np.cumsum(diff, axis=2)[:, :, :n[axis]]
    # Back to (x, y, z) index order.
    return np.moveaxis(winding > 0.5, (0, 1, 2), (u, w, axis))
