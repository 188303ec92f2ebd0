"""`MeshField`: distance and inside/outside queries on one chair mesh, built once, queried every frame.

The scene sensors (`sensors.py`) sample the chair's occupancy at thousands of cells per frame, so
the field stores the signed distance on a regular grid (2 cm over the mesh's bounding box padded by
25 cm), exact at the nodes, and answers by trilinear look-up (~45 us for the 1408 cells of E on one
core). How the grid values are computed is in `mesh_field_build.py`. numpy only.
"""

from __future__ import annotations

import time

import numpy as np

from . import mesh_field_build as B
from .threads import blas_limit

GRID_SPACING = 0.02   # m between MeshField grid nodes
GRID_PAD = 0.25       # m of grid around the mesh's bounds; must be >= sensors.CYLINDER_STEP (see occupancy)
FIELD_MAX_TRIANGLES = 3000   # a user chair denser than this is clustered first (`MeshField.for_mesh`)


class MeshField:
    """Distance and inside/outside queries on one chair mesh, built once, queried every frame.

    Everything is in the mesh's own frame (for chairs: the canonical chair frame).

    Inside: a point is inside when it is inside ANY closed shell of the mesh, so unions of
    overlapping shells (our box chairs) work. Coincident vertices are welded, the mesh is split
    into edge-connected components and each component is oriented outward by its signed volume.
    - exact (`contains_exact`): generalised winding number per component (sum of solid angles
      / 4 pi), inside when |w| > 0.5 for some component. Robust to flipped shells, overlaps and
      small holes (a hole only blurs w near it). Cost O(points x triangles).
    - grid (`contains`): signed ray crossings along grid columns (entering +1, leaving -1, nonzero
      rule), once along each of x, y and z, majority of the three per node: a hole corrupts one
      family near it and is outvoted. Cost O(nodes + crossings), independent of point count.

    Distance: unsigned distance to the nearest triangle. Inside overlapping shells the nearest
    triangle may be an internal face (e.g. an armrest face buried in a sofa's base), so the signed
    distance inside is -(distance to the nearest triangle), which can be less deep than the union's
    true depth; outside it is exact. Sensors only need occupancy, where inside is 1 anyway.

    Grid: signed distance at nodes `spacing` apart over the mesh bounds padded by `pad`, exact at
    the nodes (octree culling, `mesh_field_build.grid_distances`). Queries (`signed_distance`, `distance`,
    `contains`, `occupancy`) interpolate trilinearly (measured error <= spacing / 2 in the grid);
    beyond the grid they return the value at the clamped point plus the distance to it, an upper
    bound that is always >= pad (so any occupancy with step <= pad is exactly 0 there). Build time
    (one core, busy machine): 0.3-0.8 s for the procedural chairs (<= 144 triangles), about 1.5 s
    at 2.4k triangles; user meshes go through `MeshField.for_mesh`, which vertex-clusters them
    under FIELD_MAX_TRIANGLES first (a 123k-triangle chair: 1.6 s in all).
    `*_exact` methods skip the grid (brute force over all triangles).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, spacing: float = GRID_SPACING,
                 pad: float = GRID_PAD, build_grid: bool = True) -> None:
        verts = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        tris = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        if len(tris) == 0:
            raise ValueError("MeshField needs at least one triangle")
        verts, tris = B.merge_vertices(verts, tris)
        if len(tris) == 0:
            raise ValueError("MeshField: every triangle is degenerate")
        comp = B.components(tris, len(verts))
        order = np.argsort(comp, kind="stable")
        tris, comp = tris[order], comp[order]
        self.vertices, self.faces = verts, tris
        self.n_components = int(comp.max()) + 1
        self._face_comp = comp
        self._comp_starts = np.flatnonzero(np.r_[True, comp[1:] != comp[:-1]])
        a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
        self._va, self._vb, self._vc = a, b, c
        ab, ac = b - a, c - a
        self._tri = np.concatenate([a, ab, ac, np.stack([np.sum(ab * ab, 1), np.sum(ac * ac, 1),
                                                         np.sum(ab * ac, 1)], 1)], 1)
        self._orientation = B.shell_orientation(a, b, c, comp, self._comp_starts)
        used = verts[np.unique(tris)]
        self.bounds = np.stack([used.min(0), used.max(0)])   # (2, 3) of the mesh, in its own frame
        self.spacing, self.pad = float(spacing), float(pad)
        # Values derived from this field once and kept with it (sensors.chair_occupancy's voxels).
        self.cached: dict[object, object] = {}
        self.build_seconds = 0.0
        self.grid: np.ndarray | None = None          # float32 (nx, ny, nz) once built
        self.grid_origin: np.ndarray | None = None
        if build_grid:
            t0 = time.perf_counter()
            with blas_limit():
                self._build_grid()
            self.build_seconds = time.perf_counter() - t0

    @classmethod
    def for_mesh(cls, vertices: np.ndarray, faces: np.ndarray, max_triangles: int = FIELD_MAX_TRIANGLES,
                 ) -> MeshField:
        """A MeshField of any user mesh: meshes denser than `max_triangles` are vertex-clustered
        first (cells from 1 cm, doubling up to 8 cm), because the exact grid build grows with the
        triangles (a 123k-triangle chair clusters to 2.4k and builds in about 1.5 s)."""
        v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        cell = 0.01
        while len(f) > max_triangles and cell <= 0.08:
            cv, cf = B.cluster_mesh(vertices, faces, cell)
            if len(cf):
                v, f = cv, cf
            cell *= 2
        return cls(v, f)

    # ------------------------------------------------------------ exact queries
    def distance_exact(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (...,) from points (..., 3) to the nearest triangle, brute force."""
        pts = np.asarray(points, dtype=np.float64)
        flat = pts.reshape(-1, 3)
        nf = len(self._tri)
        out = np.empty(len(flat))
        chunk = max(1, 32768 // nf)
        tri_ids = np.arange(nf)
        for s in range(0, len(flat), chunk):
            p = flat[s:s + chunk]
            d = B.pair_distances(p, self._tri, np.repeat(np.arange(len(p)), nf), np.tile(tri_ids, len(p)))
            out[s:s + chunk] = d.reshape(len(p), nf).min(1)
        return out.reshape(pts.shape[:-1])

    def winding_numbers(self, points: np.ndarray) -> np.ndarray:
        """(..., n_components) generalised winding number of every connected component."""
        pts = np.asarray(points, dtype=np.float64)
        flat = pts.reshape(-1, 3)
        out = np.empty((len(flat), self.n_components))
        chunk = max(1, 16384 // len(self._va))
        for s in range(0, len(flat), chunk):
            om = B.solid_angles(flat[s:s + chunk], self._va, self._vb, self._vc)
            out[s:s + chunk] = np.add.reduceat(om, self._comp_starts, axis=1) / (4 * np.pi)
        return out.reshape(pts.shape[:-1] + (self.n_components,))

    def contains_exact(self, points: np.ndarray) -> np.ndarray:
        """Inside ANY closed shell (|winding| > 0.5 for some component), no grid."""
        return (np.abs(self.winding_numbers(points)) > 0.5).any(-1)

    def signed_distance_exact(self, points: np.ndarray) -> np.ndarray:
        """Exact signed distance (negative inside), no grid."""
        d = self.distance_exact(points)
        return np.where(self.contains_exact(points), -d, d)

    # ------------------------------------------------------------ grid queries
    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (...,) from points (..., 3) in the mesh's frame, trilinear on the grid."""
        if self.grid is None:
            return self.signed_distance_exact(points)
        pts = np.asarray(points, dtype=np.float64)
        sd = self.lookup(np.ascontiguousarray(pts.reshape(-1, 3).T))
        return sd.astype(np.float64).reshape(pts.shape[:-1])

    def lookup(self, pt: np.ndarray) -> np.ndarray:
        """Grid signed distance (N,) float32 at points given as rows (3, N).

        Coordinate-major rows and float32 make this ~3x faster than (N, 3) float64 (~45 us for
        1408 points here); float32 costs < 1e-6 m at chair scale.
        """
        g = pt.astype(np.float32) * self._inv_h - self._o    # grid coordinates
        gc = np.minimum(np.maximum(g, np.float32(0.0)), self._gmax)  # clamped into the grid
        fl = np.minimum(np.floor(gc), self._fmax)             # lower corner of the cell
        vv = self._flat.take((self._stride_f @ fl).astype(np.intp) + self._corner_offsets)  # (8, N)
        fr = gc - fl
        d = vv[4:] - vv[:4]                                   # corners are z-major: lerp z, y, x
        d *= fr[2]
        d += vv[:4]
        e = d[2:] - d[:2]
        e *= fr[1]
        e += d[:2]
        sd = e[1] - e[0]
        sd *= fr[0]
        sd += e[0]
        g -= gc                                               # beyond the grid: add the way back to it
        g *= g
        sd += np.sqrt(g.sum(0)) * np.float32(self.spacing)
        return sd

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (|signed_distance|), from the grid."""
        return np.abs(self.signed_distance(points))

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Inside the chair (signed distance <= 0), from the grid; exact to about the grid spacing."""
        return self.signed_distance(points) <= 0.0

    def occupancy(self, points: np.ndarray, step: float) -> np.ndarray:
        """Soft occupancy clip(1 - d / step, 0, 1), 1 inside; exact beyond the grid when step <= pad."""
        return np.clip(1.0 - np.maximum(self.signed_distance(points), 0.0) / step, 0.0, 1.0)

    def occupancy_exact(self, points: np.ndarray, step: float) -> np.ndarray:
        """`occupancy` without the grid."""
        return np.clip(1.0 - np.maximum(self.signed_distance_exact(points), 0.0) / step, 0.0, 1.0)

    # ------------------------------------------------------------ grid building
    def _build_grid(self) -> None:
        h = self.spacing
        lo = self.bounds[0] - self.pad
        n = np.ceil((self.bounds[1] + self.pad - lo) / h).astype(np.int64) + 1
        self._origin, self._shape = lo, n
        dist = B.grid_distances(self._tri, lo, n, h)
        # Majority of three axis-aligned ray families: one broken column (a hole) cannot flip a node.
        votes = sum(self._ray_inside(lo, n, axis).astype(np.int8) for axis in range(3))
        inside = (votes >= 2) | (dist <= 0.0)
        f32 = np.float32
        grid = np.empty(tuple(n), f32)
        grid[...] = np.where(inside, -dist, dist)
        self.grid = grid                                      # (nx, ny, nz) signed distances at nodes
        self.grid_origin = lo                                 # position of node (0, 0, 0)
        self._flat = grid.reshape(-1)
        self._inv_h = f32(1.0 / h)
        self._o = (lo / h).astype(f32)[:, None]
        self._gmax = (n - 1.0).astype(f32)[:, None]
        self._fmax = (n - 2.0).astype(f32)[:, None]
        self._stride_f = np.array([n[1] * n[2], n[2], 1], dtype=f32)
        corners = np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)], dtype=np.float64)
        self._corner_offsets = (corners @ self._stride_f.astype(np.float64)).astype(np.intp)[:, None]

    def _ray_inside(self, lo: np.ndarray, n: np.ndarray, axis: int) -> np.ndarray:
        """(nx, ny, nz) inside flags of one ray family (`mesh_field_build.ray_inside`) on a grid."""
        return B.ray_inside(self._va, self._vb, self._vc, self._orientation, self._face_comp, lo, n, self.spacing, axis)
