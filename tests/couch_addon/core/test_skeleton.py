"""SMPL tree, body proportions, FK and rotation conversions: the ground every other module stands on."""

from __future__ import annotations

import numpy as np
import pytest

from couch_addon.core.skeleton import (
    FOOT_JOINT_HEIGHT_FRACTION,
    HEAD_TOP_FRACTION,
    JOINT_INDEX,
    JOINT_NAMES,
    MIRROR_INDEX,
    NUM_JOINTS,
    PARENTS,
    axis_angle_to_matrix,
    axis_angle_to_quat,
    facing_direction,
    forward_kinematics,
    global_to_local,
    heading_of,
    make_body,
    matrix_to_6d,
    matrix_to_axis_angle,
    matrix_to_quat,
    quat_to_axis_angle,
    quat_to_matrix,
    rest_positions,
    rot_x,
    rot_y,
    rot_z,
    sixd_to_matrix,
    slerp_matrices,
)

J = JOINT_INDEX


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform random rotations plus the hard cases: tiny angles and angles at or near pi."""
    q = rng.normal(size=(n, 4))
    uniform = quat_to_matrix(q)
    axes = rng.normal(size=(12, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = np.array([0.0, 1e-9, 1e-6, 1e-3, 0.1, np.pi / 2, np.pi - 1e-3, np.pi - 1e-6, np.pi,
                       np.pi, np.pi - 1e-9, 3.0])
    special = axis_angle_to_matrix(axes * angles[:, None])
    # Rotations by pi about the coordinate axes (all-diagonal matrices) are a classic failure case.
    flips = np.stack([rot_x(np.pi), rot_y(np.pi), rot_z(np.pi)])
    return np.concatenate([uniform, special, flips])


def angle_between(r0: np.ndarray, r1: np.ndarray) -> np.ndarray:
    """Geodesic angle (radians) between rotation matrices."""
    rel = np.swapaxes(r0, -1, -2) @ r1
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1) / 2
    return np.arccos(np.clip(cos, -1.0, 1.0))


def random_locals(rng: np.random.Generator, shape: tuple[int, ...], max_angle: float = 1.5) -> np.ndarray:
    axes = rng.normal(size=shape + (NUM_JOINTS, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    return axis_angle_to_matrix(axes * rng.uniform(0, max_angle, size=shape + (NUM_JOINTS, 1)))


# ---------------------------------------------------------------- tree


def test_tree_is_24_joints_with_parents_before_children() -> None:
    """FK and global_to_local loop in index order, so every parent must come before its child."""
    assert len(JOINT_NAMES) == NUM_JOINTS == 24 == len(PARENTS)
    assert len(set(JOINT_NAMES)) == 24
    assert PARENTS[0] == -1
    assert all(0 <= PARENTS[j] < j for j in range(1, 24))
    assert JOINT_INDEX == {n: i for i, n in enumerate(JOINT_NAMES)}
    # Spot checks of the SMPL chain: hand -> wrist -> elbow -> shoulder -> collar -> spine3.
    chain = ["L_Hand", "L_Wrist", "L_Elbow", "L_Shoulder", "L_Collar", "Spine3", "Spine2", "Spine1", "Pelvis"]
    for child, parent in zip(chain, chain[1:], strict=False):
        assert PARENTS[J[child]] == J[parent]


def test_mirror_index_is_an_involution_swapping_sides() -> None:
    """Mirror augmentation must map L_x to R_x, keep centre joints, and undo itself."""
    assert sorted(MIRROR_INDEX.tolist()) == list(range(24))
    np.testing.assert_array_equal(MIRROR_INDEX[MIRROR_INDEX], np.arange(24))
    for i, name in enumerate(JOINT_NAMES):
        other = JOINT_NAMES[MIRROR_INDEX[i]]
        if name.startswith("L_"):
            assert other == "R_" + name[2:]
        elif name.startswith("R_"):
            assert other == "L_" + name[2:]
        else:
            assert other == name
    # The mirror respects the tree: a mirrored joint's parent is the mirrored parent.
    for j in range(1, 24):
        assert PARENTS[MIRROR_INDEX[j]] == MIRROR_INDEX[PARENTS[j]]


# ---------------------------------------------------------------- bodies


@pytest.mark.parametrize("height", [1.55, 1.62, 1.70, 1.81, 1.95])
@pytest.mark.parametrize("leg_ratio", [0.95, 1.0, 1.05])
@pytest.mark.parametrize("build", [0.9, 1.1])
def test_make_body_reaches_requested_height(height: float, leg_ratio: float, build: float) -> None:
    """Subjects are specified by height; the trunk must absorb leg changes so the head top is exact."""
    body = make_body(height, build=build, leg_ratio=leg_ratio, arm_ratio=1.02)
    rest = body.rest_joints
    head_top = rest[J["Head"], 2] + HEAD_TOP_FRACTION * height
    assert abs(head_top - height) < 1e-3
    # Feet on the floor: the lowest joint (a foot ball) sits at the foot joint height above z = 0.
    assert rest[:, 2].min() == pytest.approx(FOOT_JOINT_HEIGHT_FRACTION * height, abs=1e-9)
    assert min(rest[J["L_Foot"], 2], rest[J["R_Foot"], 2]) == pytest.approx(body.foot_joint_height, abs=1e-9)
    assert body.standing_pelvis_height == pytest.approx(rest[0, 2])
    # Longer legs (same height) put the pelvis higher.
    if leg_ratio != 1.0:
        ref = make_body(height, build=build, leg_ratio=1.0, arm_ratio=1.02)
        assert np.sign(body.standing_pelvis_height - ref.standing_pelvis_height) == np.sign(leg_ratio - 1.0)


def test_body_faces_minus_y_with_left_at_plus_x() -> None:
    """The world convention (faces -Y, left +X) is what chairs, headings and the add-on assume."""
    rest = make_body(1.75).rest_joints
    for side in "LR":
        assert rest[J[f"{side}_Foot"], 1] < rest[J[f"{side}_Ankle"], 1] - 0.05  # toes point to -Y
    for name in ("Hip", "Shoulder", "Elbow", "Hand", "Knee"):
        assert rest[J[f"L_{name}"], 0] > 0.05 > -0.05 > rest[J[f"R_{name}"], 0]
    # Symmetric: mirroring x maps the body onto itself with sides swapped.
    mirrored = rest[MIRROR_INDEX] * np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(mirrored, rest, atol=1e-9)
    # Head is the top joint, the pelvis is around the middle.
    assert rest[:, 2].argmax() == J["Head"]
    assert 0.45 < rest[0, 2] / 1.75 < 0.6


def test_body_scales_with_height_and_limb_ratios() -> None:
    """Arm and leg ratios scale the limbs; a taller body has proportionally longer bones."""
    base = make_body(1.70)
    tall = make_body(1.87)
    assert tall.bone_length("L_Knee") / base.bone_length("L_Knee") == pytest.approx(1.1)
    long_arms = make_body(1.70, arm_ratio=1.05)
    assert long_arms.bone_length("L_Elbow") == pytest.approx(1.05 * base.bone_length("L_Elbow"))
    assert long_arms.bone_length("L_Knee") == pytest.approx(base.bone_length("L_Knee"))
    wide = make_body(1.70, build=1.1)
    assert wide.offsets[J["L_Hip"], 0] == pytest.approx(1.1 * base.offsets[J["L_Hip"], 0])


# ---------------------------------------------------------------- FK


def test_fk_at_identity_is_rest_pose_plus_root() -> None:
    """At rest every local rotation is the identity, so FK must return the rest skeleton at the root."""
    body = make_body(1.66, leg_ratio=1.03)
    root = np.array([0.3, -1.2, 0.9])
    glob_r, glob_p = forward_kinematics(np.tile(np.eye(3), (24, 1, 1)), root, body.offsets)
    np.testing.assert_allclose(glob_p, rest_positions(body.offsets) + root, atol=1e-12)
    np.testing.assert_allclose(glob_r, np.tile(np.eye(3), (24, 1, 1)), atol=1e-12)
    # rest_positions is the sum of offsets along the chain to the root.
    chain, j = [], J["L_Hand"]
    while j > 0:
        chain.append(j)
        j = PARENTS[j]
    np.testing.assert_allclose(rest_positions(body.offsets)[J["L_Hand"]], body.offsets[chain].sum(0), atol=1e-12)


def test_fk_rotating_the_pelvis_rotates_the_whole_body() -> None:
    """A 90 deg yaw of the root turns every joint about the pelvis: +X (left) goes to +Y."""
    body = make_body(1.70)
    root = np.array([1.0, 2.0, 0.95])
    local = np.tile(np.eye(3), (24, 1, 1))
    local[0] = rot_z(np.pi / 2)
    glob_r, glob_p = forward_kinematics(local, root, body.offsets)
    rest = rest_positions(body.offsets)
    expected = root + rest @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]).T
    np.testing.assert_allclose(glob_p, expected, atol=1e-12)
    # After turning left by 90 deg the body faces +X.
    assert heading_of(glob_r[0]) == pytest.approx(np.pi / 2)
    np.testing.assert_allclose(facing_direction(heading_of(glob_r[0])), [1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(glob_r, np.broadcast_to(rot_z(np.pi / 2), (24, 3, 3)), atol=1e-12)


def test_fk_local_rotation_only_moves_descendants() -> None:
    """Bending the left elbow moves the left wrist and hand only, and keeps bone lengths."""
    body = make_body(1.70)
    local = np.tile(np.eye(3), (24, 1, 1))
    local[J["L_Elbow"]] = rot_z(np.radians(70))
    _, p = forward_kinematics(local, np.zeros(3), body.offsets)
    rest = rest_positions(body.offsets)
    moved = np.flatnonzero(np.linalg.norm(p - rest, axis=-1) > 1e-9)
    assert set(moved.tolist()) == {J["L_Wrist"], J["L_Hand"]}
    for j in range(1, 24):
        assert np.linalg.norm(p[j] - p[PARENTS[j]]) == pytest.approx(np.linalg.norm(body.offsets[j]))
    # The forearm rotated by exactly 70 deg about the elbow.
    fore_rest = rest[J["L_Wrist"]] - rest[J["L_Elbow"]]
    fore = p[J["L_Wrist"]] - p[J["L_Elbow"]]
    cos = fore_rest @ fore / np.linalg.norm(fore) ** 2
    assert np.degrees(np.arccos(cos)) == pytest.approx(70.0, abs=0.5)  # offset is nearly along x


def test_batched_fk_equals_per_frame_fk() -> None:
    """Training runs FK on (batch, time) arrays; broadcasting must not mix frames or bodies."""
    rng = np.random.default_rng(1)
    body = make_body(1.8)
    local = random_locals(rng, (3, 5))
    root = rng.normal(size=(3, 5, 3))
    glob_r, glob_p = forward_kinematics(local, root, body.offsets)
    assert glob_r.shape == (3, 5, 24, 3, 3) and glob_p.shape == (3, 5, 24, 3)
    for a in range(3):
        for b in range(5):
            r1, p1 = forward_kinematics(local[a, b], root[a, b], body.offsets)
            np.testing.assert_allclose(glob_r[a, b], r1, atol=1e-12)
            np.testing.assert_allclose(glob_p[a, b], p1, atol=1e-12)
    # Per-frame offsets (different bodies per frame) broadcast too.
    offs = np.stack([make_body(h).offsets for h in (1.6, 1.7, 1.8, 1.9, 2.0)])
    _, p_var = forward_kinematics(local[0], root[0], offs)
    for b in range(5):
        np.testing.assert_allclose(p_var[b], forward_kinematics(local[0, b], root[0, b], offs[b])[1], atol=1e-12)


def test_global_to_local_inverts_fk() -> None:
    """Retargeting converts global rotations back to local ones; it must be the exact inverse of FK."""
    rng = np.random.default_rng(2)
    local = random_locals(rng, (7,), max_angle=np.pi)
    glob_r, _ = forward_kinematics(local, np.zeros((7, 3)), make_body().offsets)
    np.testing.assert_allclose(global_to_local(glob_r), local, atol=1e-10)


# ---------------------------------------------------------------- rotation conversions


def test_rot_xyz_are_right_handed() -> None:
    """rot_z(90) takes +X to +Y, rot_x(90) +Y to +Z, rot_y(90) +Z to +X."""
    np.testing.assert_allclose(rot_z(np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rot_x(np.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(rot_y(np.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    a = np.array([0.1, 0.7, -2.0])
    assert rot_z(a).shape == (3, 3, 3)
    for axis, fn in zip(np.eye(3), (rot_x, rot_y, rot_z), strict=True):
        np.testing.assert_allclose(fn(a), axis_angle_to_matrix(axis * a[:, None]), atol=1e-12)


def test_quaternion_matrix_round_trip() -> None:
    """Capture files store quaternions; conversion must be lossless, including near-pi rotations."""
    rng = np.random.default_rng(3)
    mats = random_rotations(rng, 500)
    q = matrix_to_quat(mats)
    assert q.shape == (len(mats), 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(quat_to_matrix(q), mats, atol=1e-9)
    # From quaternions: q and -q are the same rotation; matrix_to_quat returns the w >= 0 one.
    qr = rng.normal(size=(200, 4))
    qr /= np.linalg.norm(qr, axis=-1, keepdims=True)
    back = matrix_to_quat(quat_to_matrix(qr))
    np.testing.assert_allclose(back, np.where(qr[:, :1] < 0, -qr, qr), atol=1e-9)
    # quat_to_matrix normalises its input.
    np.testing.assert_allclose(quat_to_matrix(3.0 * qr), quat_to_matrix(qr), atol=1e-12)


def test_quaternion_convention_is_wxyz() -> None:
    """(cos(a/2), sin(a/2) * axis): a quarter turn about Z is (sqrt(.5), 0, 0, sqrt(.5))."""
    h = np.sqrt(0.5)
    np.testing.assert_allclose(quat_to_matrix(np.array([h, 0, 0, h])), rot_z(np.pi / 2), atol=1e-12)
    np.testing.assert_allclose(matrix_to_quat(rot_x(np.pi / 2)), [h, h, 0, 0], atol=1e-12)


def test_axis_angle_round_trip_including_near_zero_and_pi() -> None:
    """Axis-angle is the SMPL format; tiny and half-turn rotations are where conversions usually break."""
    rng = np.random.default_rng(4)
    mats = random_rotations(rng, 500)
    aa = matrix_to_axis_angle(mats)
    angle = np.linalg.norm(aa, axis=-1)
    assert np.all(angle <= np.pi + 1e-9)
    np.testing.assert_allclose(axis_angle_to_matrix(aa), mats, atol=1e-8)
    np.testing.assert_allclose(angle, angle_between(np.eye(3), mats), atol=1e-6)
    # From axis-angle with |angle| < pi the round trip is exact (no sign ambiguity).
    axes = rng.normal(size=(300, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    small = axes * np.concatenate([rng.uniform(0, np.pi - 1e-3, 290), [0, 1e-10, 1e-7, 1e-5, 1e-4, 1e-3,
                                                                        1e-2, np.pi - 1e-4, np.pi - 1e-5, 2]])[:, None]
    np.testing.assert_allclose(matrix_to_axis_angle(axis_angle_to_matrix(small)), small, atol=1e-8)
    np.testing.assert_allclose(quat_to_axis_angle(axis_angle_to_quat(small)), small, atol=1e-10)
    np.testing.assert_allclose(quat_to_matrix(axis_angle_to_quat(small)), axis_angle_to_matrix(small),
                               atol=1e-10)
    # The zero rotation is the zero vector, not NaN.
    np.testing.assert_array_equal(matrix_to_axis_angle(np.eye(3)), np.zeros(3))
    np.testing.assert_array_equal(axis_angle_to_matrix(np.zeros(3)), np.eye(3))


def test_axis_angle_beyond_pi_wraps_to_the_short_way() -> None:
    """An angle of 3pi/2 about an axis is pi/2 about the opposite axis."""
    aa = np.array([0.0, 0.0, 1.5 * np.pi])
    np.testing.assert_allclose(matrix_to_axis_angle(axis_angle_to_matrix(aa)), [0, 0, -np.pi / 2], atol=1e-9)
    np.testing.assert_allclose(quat_to_axis_angle(axis_angle_to_quat(aa)), [0, 0, -np.pi / 2], atol=1e-9)


def test_sixd_round_trip_and_any_six_numbers_give_a_rotation() -> None:
    """Networks predict 6D rotations; any output must decode to a proper rotation."""
    rng = np.random.default_rng(5)
    mats = random_rotations(rng, 300)
    d6 = matrix_to_6d(mats)
    assert d6.shape == (len(mats), 6)
    np.testing.assert_array_equal(d6[:, :3], mats[:, :, 0])
    np.testing.assert_array_equal(d6[:, 3:], mats[:, :, 1])
    np.testing.assert_allclose(sixd_to_matrix(d6), mats, atol=1e-10)
    # Network outputs are arbitrary 6-vectors: scaled, skewed, tiny or huge.
    raw = rng.normal(size=(2000, 6)) * rng.choice([1e-3, 1.0, 50.0], size=(2000, 1))
    m = sixd_to_matrix(raw)
    np.testing.assert_allclose(np.swapaxes(m, -1, -2) @ m, np.broadcast_to(np.eye(3), m.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-9)
    # Gram-Schmidt keeps the first column's direction and the plane of the first two.
    a = raw[:, :3] / np.linalg.norm(raw[:, :3], axis=-1, keepdims=True)
    np.testing.assert_allclose(m[:, :, 0], a, atol=1e-9)
    normal = np.cross(raw[:, :3], raw[:, 3:])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    np.testing.assert_allclose(m[:, :, 2], normal, atol=1e-6)


def test_heading_and_facing_direction() -> None:
    """Yaw 0 faces -Y; heading_of reads back the yaw of rot_z, tilted bodies included."""
    yaws = np.linspace(-np.pi + 1e-3, np.pi - 1e-3, 41)
    np.testing.assert_allclose(heading_of(rot_z(yaws)), yaws, atol=1e-12)
    np.testing.assert_allclose(facing_direction(0.0), [0.0, -1.0], atol=1e-15)
    np.testing.assert_allclose(facing_direction(np.pi / 2), [1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(facing_direction(yaws), axis=-1), 1.0)
    # Forward lean (pitch about X) does not change the heading.
    np.testing.assert_allclose(heading_of(rot_z(yaws) @ rot_x(0.4)), yaws, atol=1e-12)
    # The facing direction is where the rotated body's -Y axis points on the ground.
    fwd = -(rot_z(yaws) @ np.array([0.0, 1.0, 0.0]))[:, :2]
    np.testing.assert_allclose(facing_direction(yaws), fwd, atol=1e-12)


def test_slerp_endpoints_and_midpoint() -> None:
    """Blending FK and IK arms uses slerp: it must hit both ends and move at constant angular speed."""
    rng = np.random.default_rng(6)
    r0 = random_rotations(rng, 50)
    r1 = random_rotations(rng, 50)[::-1]
    n = len(r0)
    np.testing.assert_allclose(slerp_matrices(r0, r1, np.zeros(n)), r0, atol=1e-9)
    np.testing.assert_allclose(slerp_matrices(r0, r1, np.ones(n)), r1, atol=1e-9)
    total = angle_between(r0, r1)
    for t in (0.25, 0.5, 0.8):
        mid = slerp_matrices(r0, r1, np.full(n, t))
        np.testing.assert_allclose(angle_between(r0, mid), t * total, atol=1e-7)
        np.testing.assert_allclose(angle_between(mid, r1), (1 - t) * total, atol=1e-7)
    # A concrete case: halfway from identity to 100 deg about X is 50 deg about X.
    np.testing.assert_allclose(slerp_matrices(np.eye(3), rot_x(np.radians(100)), 0.5), rot_x(np.radians(50)),
                               atol=1e-12)
    # Equal (and nearly equal) inputs do not blow up.
    np.testing.assert_allclose(slerp_matrices(r0, r0, np.full(n, 0.3)), r0, atol=1e-9)
    # The short way round: from +170 to -170 deg about Z passes through 180, not 0.
    np.testing.assert_allclose(slerp_matrices(rot_z(np.radians(170)), rot_z(np.radians(-170)), 0.5),
                               rot_z(np.pi), atol=1e-9)


def test_sixd_degenerate_inputs_still_give_rotations() -> None:
    """Even a zero or collinear 6D output should decode to a rotation, as the docstring promises."""
    degenerate = np.array([[1.0, 0.0, 0.0, 2.0, 0.0, 0.0], [0.0] * 6, [0.0, 0.0, 1.0, 0.0, 0.0, -3.0]])
    m = sixd_to_matrix(degenerate)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-9)
