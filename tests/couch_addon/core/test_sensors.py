"""Scene sensors I (chair-centric cuboid) and E (ego-centric cylinder); the MeshField under them is
tested in test_mesh_field.py.

PoseNet sees the chair only through these two vectors, so their sizes, layouts, frames and the
geometry they sample are pinned down here against the procedural chairs' exact box SDF.
"""

from __future__ import annotations

import ast
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from couch_addon.core import mesh_field, mesh_field_build
from couch_addon.core import sensors as S
from couch_addon.core.mesh_field import GRID_PAD, MeshField
from couch_addon.core.procedural_chairs import Chair, chair_to_world, world_to_chair
from couch_addon.core.skeleton import facing_direction


def _in_grid_points(field: MeshField, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(field.bounds[0] - field.pad, field.bounds[1] + field.pad, (n, 3))


# ---------------------------------------------------------------- sizes and layout

def test_sizes_and_ring_counts() -> None:
    assert S.CUBOID_SIZE == 2048 and S.CUBOID_SHAPE == (8, 8, 8, 4)
    assert S.RING_CELLS == (0, 6, 13, 19, 25, 31, 38, 44)
    assert S.CELLS_PER_LAYER == 176 and S.CYLINDER_SIZE == 1408
    assert S.RING_OFFSETS == (0, 0, 6, 19, 38, 63, 94, 132)
    assert GRID_PAD >= S.CYLINDER_STEP


def test_sensor_output_shapes(armchair: tuple[Chair, MeshField]) -> None:
    chair, field = armchair
    pose = np.array([0.2, 0.1, 0.0, 0.4])
    assert S.chair_cuboid_sensor(field, pose, chair.bounds(), np.zeros(3), 0.0).shape == (2048,)
    assert S.ego_cylinder_sensor(field, pose, np.zeros(3), 0.0).shape == (1408,)
    assert S.chair_cuboid_sensor(field, pose, None, np.zeros((5, 3)), np.zeros(5)).shape == (5, 2048)
    assert S.ego_cylinder_sensor(field, pose, np.zeros((5, 3)), np.zeros(5)).shape == (5, 1408)
    i, e = S.sense(field, chair.bounds(), pose, np.zeros((3, 3)), np.zeros(3))
    assert i.shape == (3, 2048) and e.shape == (3, 1408)
    assert S.chair_occupancy(field, chair.bounds()).shape == (512,)


def test_cylinder_cell_table_matches_layout() -> None:
    idx = S.cylinder_cell_index()
    cells = S.cylinder_cells()
    assert idx.shape == cells.shape == (1408, 3)
    for layer, ring, k in ((0, 1, 0), (3, 4, 7), (7, 7, 43)):
        flat = layer * S.CELLS_PER_LAYER + S.RING_OFFSETS[ring] + k
        assert tuple(idx[flat]) == (layer, ring, k)
        theta = 2 * np.pi * k / S.RING_CELLS[ring]
        rho = ring * S.CYLINDER_RADIUS / 7
        z = (layer + 0.5) * S.CYLINDER_HEIGHT / 8
        expect = np.r_[rho * facing_direction(theta), z]       # CCW from the facing direction (-Y)
        np.testing.assert_allclose(cells[flat], expect, atol=1e-12)
    # Cell 0 of every ring is straight ahead (-Y in the root frame).
    ahead = cells[idx[:, 2] == 0]
    np.testing.assert_allclose(ahead[:, 0], 0.0, atol=1e-12)
    assert (ahead[:, 1] < 0).all()


@pytest.mark.parametrize("module", [S, mesh_field, mesh_field_build], ids=lambda m: m.__name__.rsplit(".", 1)[1])
def test_sensors_module_is_numpy_only(module: ModuleType) -> None:
    tree = ast.parse(Path(module.__file__).read_text())
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module.split(".")[0] for n in ast.walk(tree)
              if isinstance(n, ast.ImportFrom) and n.module and n.level == 0}
    assert not names & {"bpy", "mathutils", "torch", "trimesh", "scipy"}, names
    assert names <= {"__future__", "math", "time", "collections", "os", "concurrent", "numpy"}, names


def test_posed_sdf_is_world_space(armchair: tuple[Chair, MeshField]) -> None:
    chair, field = armchair
    pose = np.array([1.0, -0.5, 0.0, 2.0])
    p_chair = _in_grid_points(field, 500, seed=5)
    sdf = S.posed_sdf(field, pose)(chair_to_world(p_chair, pose))
    np.testing.assert_allclose(sdf, field.signed_distance(p_chair), atol=1e-6)


# ---------------------------------------------------------------- I: the chair-centric cuboid

def test_cuboid_voxels_tile_the_bbox_and_move_with_the_chair(armchair: tuple[Chair, MeshField]) -> None:
    chair, field = armchair
    box = chair.bounds()
    size = (box[1] - box[0]) / 8
    at_origin = S.chair_cuboid_sensor(field, np.zeros(4), box, np.zeros(3), 0.0).reshape(512, 4)
    np.testing.assert_allclose(at_origin[:, :3].min(0), box[0] + size / 2, atol=1e-12)
    np.testing.assert_allclose(at_origin[:, :3].max(0), box[1] - size / 2, atol=1e-12)
    # C order over (ix, iy, iz): iz fastest.
    grid = at_origin.reshape(S.CUBOID_SHAPE)
    np.testing.assert_allclose(grid[0, 0, 1, :3] - grid[0, 0, 0, :3], [0, 0, size[2]], atol=1e-12)
    np.testing.assert_allclose(grid[1, 0, 0, :3] - grid[0, 0, 0, :3], [size[0], 0, 0], atol=1e-12)
    # With the root at the world origin facing -Y, the positions are the posed voxel centres.
    pose = np.array([0.7, -1.2, 0.0, 0.9])
    posed = S.chair_cuboid_sensor(field, pose, box, np.zeros(3), 0.0).reshape(512, 4)
    np.testing.assert_allclose(posed[:, :3], chair_to_world(at_origin[:, :3], pose), atol=1e-12)
    np.testing.assert_array_equal(posed[:, 3], at_origin[:, 3])
    # Occupancy: voxels whose centre is inside the chair read 1, and the rule is 1 - d / step.
    centres = S.cuboid_centres(box)
    sdf = chair.sdf(centres)
    step = S.cuboid_step(box)
    np.testing.assert_allclose(posed[:, 3], np.clip(1 - np.maximum(sdf, 0) / step, 0, 1), atol=1e-9)
    assert (posed[sdf < 0, 3] == 1).all() and (posed[:, 3] == 0).any()


def test_cuboid_root_frame(armchair: tuple[Chair, MeshField]) -> None:
    chair, field = armchair
    box = chair.bounds()
    # A character 2 m in front of the chair (chair front is -Y), facing it (+Y, yaw pi): the chair's
    # voxels are ahead of it, i.e. along the character's local -Y, about 2 m away.
    root = np.array([0.0, -2.0, 0.0])
    i = S.chair_cuboid_sensor(field, np.zeros(4), box, root, np.pi).reshape(512, 4)
    centre = i[:, :3].mean(0)
    mid = box.mean(0)
    np.testing.assert_allclose(centre[:2], [-mid[0], -(2.0 + mid[1])], atol=1e-9)
    # Turning the character 90 degrees counter-clockwise puts the chair on its right (-X local).
    j = S.chair_cuboid_sensor(field, np.zeros(4), box, root, np.pi + np.pi / 2).reshape(512, 4)
    assert j[:, 0].mean() < -1.5 and abs(j[:, 1].mean()) < 0.2


def _random_rigid(rng: np.random.Generator) -> tuple[float, np.ndarray]:
    return float(rng.uniform(-np.pi, np.pi)), np.r_[rng.uniform(-3, 3, 2), 0.0]


def test_sensors_invariant_to_moving_chair_and_character_together(
        fields: dict[str, tuple[Chair, MeshField]]) -> None:
    rng = np.random.default_rng(6)
    for cid, (chair, field) in fields.items():
        pose = np.array([0.3, -0.4, 0.0, 0.5])
        roots = np.c_[rng.uniform(-1.2, 1.2, (20, 2)), np.zeros(20)]
        yaws = rng.uniform(-np.pi, np.pi, 20)
        i0, e0 = S.sense(field, chair.bounds(), pose, roots, yaws)
        assert e0.max() > 0, cid
        for _ in range(3):
            a, shift = _random_rigid(rng)
            c, s = np.cos(a), np.sin(a)
            rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
            pose2 = np.r_[rot @ pose[:3] + shift, pose[3] + a]
            roots2 = roots @ rot.T + shift
            i1, e1 = S.sense(field, chair.bounds(), pose2, roots2, yaws + a)
            np.testing.assert_allclose(i1, i0, atol=1e-9, err_msg=cid)
            np.testing.assert_allclose(e1, e0, atol=1e-5, err_msg=cid)
            # The same pose given as a (4, 4) matrix.
            m = np.eye(4)
            c2, s2 = np.cos(pose2[3]), np.sin(pose2[3])
            m[:3, :3] = np.array([[c2, -s2, 0], [s2, c2, 0], [0, 0, 1]])
            m[:3, 3] = pose2[:3]
            i2, e2 = S.sense(field, chair.bounds(), m, roots2, yaws + a)
            np.testing.assert_allclose(i2, i1, atol=1e-12)
            np.testing.assert_allclose(e2, e1, atol=1e-6)


def test_contactnet_cuboid_is_chair_frame(armchair: tuple[Chair, MeshField]) -> None:
    chair, field = armchair
    c = S.contactnet_cuboid_sensor(field, chair.bounds()).reshape(512, 4)
    np.testing.assert_allclose(c[:, :3], S.cuboid_centres(chair.bounds()), atol=1e-12)
    np.testing.assert_array_equal(c[:, 3], S.chair_occupancy(field, chair.bounds()))


# ---------------------------------------------------------------- E: the ego-centric cylinder

def _angle_mass(e: np.ndarray, centre: float, half_width: float = np.pi / 4) -> float:
    """Total occupancy of E's cells within half_width of an angle (CCW from facing)."""
    idx = S.cylinder_cell_index()
    n = np.array(S.RING_CELLS)[idx[:, 1]]
    theta = 2 * np.pi * idx[:, 2] / n
    diff = np.angle(np.exp(1j * (theta - centre)))
    return float(e[np.abs(diff) < half_width].sum())


def test_cylinder_sees_the_chair_ahead_then_behind(armchair: tuple[Chair, MeshField]) -> None:
    chair, field = armchair
    pose = np.array([0.5, 0.5, 0.0, 0.0])
    root = chair_to_world(np.array([0.0, -0.75, 0.0]), pose)  # in front of the seat
    facing_chair = np.pi                                        # the chair's front faces -Y: look +Y
    e = S.ego_cylinder_sensor(field, pose, root, facing_chair)
    ahead, behind = _angle_mass(e, 0.0), _angle_mass(e, np.pi)
    assert ahead > 5.0 and behind == 0.0
    turned = S.ego_cylinder_sensor(field, pose, root, facing_chair + np.pi)
    assert _angle_mass(turned, np.pi) == pytest.approx(ahead, rel=0.05)
    assert _angle_mass(turned, 0.0) == 0.0
    # A quarter turn counter-clockwise (to the left) puts the chair on the right: angle -pi/2.
    left = S.ego_cylinder_sensor(field, pose, root, facing_chair + np.pi / 2)
    assert _angle_mass(left, -np.pi / 2) > 5.0 and _angle_mass(left, np.pi / 2) == 0.0
    # Occupancy climbs to 1 inside the chair and the layers above the chair stay empty.
    assert e.max() == 1.0
    idx = S.cylinder_cell_index()
    top = (idx[:, 0] + 0.5) * S.CYLINDER_HEIGHT / 8 > chair.bounds()[1, 2] + S.CYLINDER_STEP
    assert e[top].max() == 0.0


def test_cylinder_matches_exact_occupancy_and_far_is_empty(armchair: tuple[Chair, MeshField]) -> None:
    chair, field = armchair
    pose = np.array([-0.3, 0.2, 0.0, 1.1])
    root, yaw = np.array([0.1, -0.4, 0.0]), 0.7
    e = S.ego_cylinder_sensor(field, pose, root, yaw)
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    cells_world = S.cylinder_cells() @ rz.T + root
    exact = np.clip(1 - np.maximum(chair.sdf(world_to_chair(cells_world, pose)), 0) / S.CYLINDER_STEP, 0, 1)
    assert np.abs(e - exact).max() < field.spacing / S.CYLINDER_STEP
    far = S.ego_cylinder_sensor(field, pose, np.array([5.0, 5.0, 0.0]), 0.3)
    np.testing.assert_array_equal(far, 0.0)


def test_batched_equals_per_frame(fields: dict[str, tuple[Chair, MeshField]]) -> None:
    rng = np.random.default_rng(7)
    chair, field = fields["train_024"]
    pose = np.array([0.1, 0.2, 0.0, -0.6])
    roots = np.c_[rng.uniform(-2.5, 2.5, (300, 2)), np.zeros(300)]
    yaws = rng.uniform(-np.pi, np.pi, 300)
    i_b = S.chair_cuboid_sensor(field, pose, chair.bounds(), roots, yaws)
    e_b = S.ego_cylinder_sensor(field, pose, roots, yaws, chunk=64)   # several chunks, some frames far
    assert (e_b.max(1) == 0).any() and (e_b.max(1) > 0).any()
    for k in range(0, 300, 7):
        i_k = S.chair_cuboid_sensor(field, pose, chair.bounds(), roots[k], yaws[k])
        np.testing.assert_allclose(i_k, i_b[k], atol=1e-12)
        np.testing.assert_allclose(S.ego_cylinder_sensor(field, pose, roots[k], yaws[k]), e_b[k], atol=1e-6)
