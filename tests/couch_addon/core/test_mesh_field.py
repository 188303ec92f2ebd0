"""MeshField, the chair SDF under the scene sensors: exact distances and inside flags, the grid
within its resolution, robust to overlapping, flipped and holed shells, and dense user meshes
clustered under the triangle budget. Pinned against the procedural chairs' exact box SDF."""

from __future__ import annotations

import numpy as np
import pytest

from couch_addon.core import sensors as S
from couch_addon.core.mesh_field import FIELD_MAX_TRIANGLES, MeshField
from couch_addon.core.procedural_chairs import Chair, catalogue, chair_by_id


def _nearest_box_distance(chair: Chair, p: np.ndarray) -> np.ndarray:
    """Distance to the nearest box surface, inside or out (= unsigned distance to the mesh)."""
    local = np.einsum("bji,nbj->nbi", chair.rots, p[:, None, :] - chair.centers[None])
    d = np.abs(local) - chair.halves[None]
    per_box = np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(d.max(-1), 0.0)
    return np.abs(per_box).min(1)


def _in_grid_points(field: MeshField, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(field.bounds[0] - field.pad, field.bounds[1] + field.pad, (n, 3))


def test_meshfield_distance_matches_box_sdf(fields: dict[str, tuple[Chair, MeshField]]) -> None:
    for cid, (chair, field) in fields.items():
        p = _in_grid_points(field, 3000, seed=1)
        sdf = chair.sdf(p)
        ref = _nearest_box_distance(chair, p)
        out = sdf > 0
        # Outside the chair the mesh distance is the box SDF itself.
        np.testing.assert_allclose(field.distance_exact(p)[out], sdf[out], atol=1e-9, err_msg=cid)
        np.testing.assert_allclose(field.distance_exact(p), ref, atol=1e-9, err_msg=cid)
        # The grid is within its resolution everywhere inside its box.
        assert np.abs(field.distance(p)[out] - sdf[out]).max() < field.spacing, cid
        assert np.abs(field.distance(p) - ref).max() < field.spacing, cid
        assert np.abs(field.signed_distance(p)[out] - sdf[out]).max() < field.spacing, cid


def test_meshfield_inside_matches_sdf_sign(fields: dict[str, tuple[Chair, MeshField]]) -> None:
    for cid, (chair, field) in fields.items():
        p = _in_grid_points(field, 3000, seed=2)
        # Oversample the chair's own volume so there are many inside points.
        boxes = chair.box_corners().reshape(-1, 3)
        p = np.concatenate([p, np.random.default_rng(3).uniform(boxes.min(0), boxes.max(0), (3000, 3))])
        sdf = chair.sdf(p)
        assert (sdf < 0).sum() > 200, cid
        np.testing.assert_array_equal(field.contains_exact(p), sdf < 0, err_msg=cid)
        clear = np.abs(sdf) > field.spacing
        np.testing.assert_array_equal(field.contains(p)[clear], (sdf < 0)[clear], err_msg=cid)


def test_meshfield_seat_centre_inside_and_far_away_empty(armchair: tuple[Chair, MeshField]) -> None:
    chair, field = armchair
    seat = chair.part_boxes("seat")[0]
    centre = chair.centers[seat]
    far = np.array([[3.0, -2.0, 0.5], [0.0, 0.0, 5.0]])
    for occ in (field.occupancy, field.occupancy_exact):
        assert occ(centre[None], 0.1)[0] == 1.0
        np.testing.assert_array_equal(occ(far, 0.2), 0.0)
    assert field.contains(centre[None])[0] and field.contains_exact(centre[None])[0]
    # Beyond the grid the distance is an upper bound, never below the padding.
    assert (field.distance(far) >= field.pad).all()
    assert (field.distance(far) >= field.distance_exact(far) - 1e-6).all()


def test_meshfield_overlapping_and_flipped_shells() -> None:
    """Inside ANY shell: two overlapping cubes, one with reversed winding, one duplicated vertex set."""
    chair = catalogue("train")[0]
    v, f, _ = chair.mesh()
    f = f.copy()
    f[:12] = f[:12, ::-1]                                        # flip the first box inside out
    field = MeshField(v, f, build_grid=False)
    p = np.random.default_rng(4).uniform(*chair.bounds(), (4000, 3))
    np.testing.assert_array_equal(field.contains_exact(p), chair.sdf(p) < 0)
    # Two overlapping unit cubes: the overlap is inside, the winding number of the union is 2 there.
    cube_v, cube_f = v[:8] - v[:8].mean(0), f[12:24] - f[12:24].min()
    cube_v = cube_v / np.abs(cube_v).max(0)                     # [-1, 1]^3
    v2 = np.concatenate([cube_v, cube_v + [1.0, 0.0, 0.0]])
    f2 = np.concatenate([cube_f, cube_f + 8])
    two = MeshField(v2, f2)
    assert two.n_components == 2
    q = np.array([[0.5, 0.0, 0.0], [-0.5, 0.2, 0.3], [1.8, 0.0, 0.0], [3.0, 0.0, 0.0], [0.5, 1.5, 0.0]])
    np.testing.assert_array_equal(two.contains_exact(q), [True, True, True, False, False])
    np.testing.assert_array_equal(two.contains(q), [True, True, True, False, False])


def test_every_ray_family_of_the_grid_sign_is_right(armchair: tuple[Chair, MeshField]) -> None:
    """The grid's inside flags vote over rays along x, y and z; each family must be right alone."""
    chair, field = armchair
    assert field.grid is not None and field.grid_origin is not None
    n = np.array(field.grid.shape)
    ijk = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1)
    nodes = field.grid_origin + ijk * field.spacing
    sdf = chair.sdf(nodes.reshape(-1, 3)).reshape(tuple(n))
    clear = np.abs(sdf) > 1e-4
    assert (sdf < -1e-4).sum() > 1000
    for axis in range(3):
        inside = field._ray_inside(field.grid_origin, n, axis)
        np.testing.assert_array_equal(inside[clear], (sdf < 0)[clear], err_msg=f"axis {axis}")


def test_grid_sign_survives_flipped_shells_and_holes() -> None:
    chair = chair_by_id("train_012")
    v, f, _ = chair.mesh()
    p = np.random.default_rng(8).uniform(*chair.bounds(), (6000, 3))
    sdf = chair.sdf(p)
    clear = np.abs(sdf) > 0.02
    seat, back = chair.part_boxes("seat")[0], chair.part_boxes("back")[0]
    flipped = f.copy()
    for box in (seat, back):                                     # two big boxes inside out
        flipped[12 * box:12 * box + 12] = flipped[12 * box:12 * box + 12, ::-1]
    # The seat loses its bottom face: rays along z through it now count the seat (and the
    # backrest above it) wrongly, the x and y rays outvote them.
    holed = np.delete(f, [12 * seat, 12 * seat + 1], axis=0)
    for faces in (flipped, holed):
        field = MeshField(v, faces)
        assert ((sdf < -0.02) & field.contains_exact(p)).sum() > 100
        np.testing.assert_array_equal(field.contains(p)[clear], (sdf < 0)[clear])
        np.testing.assert_array_equal(field.contains_exact(p)[clear], (sdf < 0)[clear])


def test_dense_user_meshes_are_clustered_before_the_field_is_built() -> None:
    """A 9k-triangle chair (an artist's mesh) would take ~10 s to build exactly; clustered it stays
    under the triangle budget and its occupancy (what the sensors read) matches the exact chair."""
    chair = catalogue("heldout")[3]
    v, f, _ = chair.mesh()
    vv, ff = _subdivide(v, f, 3)
    assert len(ff) > FIELD_MAX_TRIANGLES
    dense = MeshField.for_mesh(vv, ff)
    assert len(dense.faces) <= FIELD_MAX_TRIANGLES
    coarse = MeshField(v, f)
    p = np.random.default_rng(0).uniform(coarse.bounds[0] - 0.1, coarse.bounds[1] + 0.1, (4000, 3))
    err = np.abs(dense.signed_distance(p) - chair.sdf(p))
    assert np.median(err) < 0.01 and np.percentile(err, 95) < 0.03
    occ_dense, occ_exact = S.chair_occupancy(dense, coarse.bounds), S.chair_occupancy(coarse, coarse.bounds)
    assert np.abs(occ_dense - occ_exact).mean() < 0.03
    small = MeshField.for_mesh(v, f)          # under the budget: untouched
    assert len(small.faces) == len(coarse.faces)


def _subdivide(v: np.ndarray, f: np.ndarray, times: int) -> tuple[np.ndarray, np.ndarray]:
    """Split every triangle into four (midpoints), `times` times: the same surface, denser."""
    for _ in range(times):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mids = len(v) + inv.reshape(3, -1).T
        v = np.vstack([v, v[uniq].mean(1)])
        a, b, c = f.T
        ab, bc, ca = mids.T
        f = np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return v, f


def test_grid_distances_are_the_brute_force_minimum_bit_for_bit() -> None:
    """The culled grid build keeps every node's nearest triangle: its distances are the plain
    minimum over all triangles, the same floats (a box chair, whose nodes sit on face planes and
    tie between triangles, and a subdivided one, whose far nodes see many near-equidistant ones)."""
    from couch_addon.core.mesh_field_build import grid_distances, pair_distances

    chair = chair_by_id("train_012")
    v, f, _ = chair.mesh()
    for verts, faces, h in ((v, f, 0.02), (*_subdivide(v, f, 2), 0.045)):
        field = MeshField(verts, faces, build_grid=False)
        lo = field.bounds[0] - 0.1
        n = np.ceil((field.bounds[1] + 0.1 - lo) / h).astype(np.int64) + 1
        fast = grid_distances(field._tri, lo, n, h)
        nodes = lo + h * np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
        nt = len(field._tri)
        plain = np.concatenate([
            pair_distances(p, field._tri, np.repeat(np.arange(len(p)), nt), np.tile(np.arange(nt), len(p)))
            .reshape(len(p), nt).min(1) for p in np.array_split(nodes, max(1, len(nodes) * nt // 2_000_000))])
        assert np.array_equal(fast.reshape(-1), plain)


def test_grid_build_on_threads_is_the_one_thread_build(monkeypatch: pytest.MonkeyPatch) -> None:
    """The grid's top-level batches run on a thread pool: they write disjoint nodes, so the grid is the
    same floats with one worker as with four (a race or a shared buffer would show here)."""
    from couch_addon.core import mesh_field_build
    from couch_addon.core.mesh_field_build import grid_distances

    v, f, _ = chair_by_id("heldout_004").mesh()
    field = MeshField(*_subdivide(v, f, 1), build_grid=False)
    lo, h = field.bounds[0] - 0.1, 0.02
    n = np.ceil((field.bounds[1] + 0.1 - lo) / h).astype(np.int64) + 1
    monkeypatch.setattr(mesh_field_build.os, "cpu_count", lambda: 4)
    threaded = grid_distances(field._tri, lo, n, h)
    monkeypatch.setattr(mesh_field_build, "_MAX_WORKERS", 1)
    assert np.array_equal(threaded, grid_distances(field._tri, lo, n, h))
