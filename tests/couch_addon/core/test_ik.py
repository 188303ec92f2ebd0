"""Two-bone IK: planted feet and hand contacts in the capture synthesis rely on these guarantees."""

from __future__ import annotations

import numpy as np
import pytest

from couch_addon.core.ik import bone_rotation, frame, limb_rotations, two_bone_ik
from couch_addon.core.skeleton import JOINT_INDEX, make_body, matrix_to_axis_angle

J = JOINT_INDEX
UPPER, LOWER = 0.42, 0.40


def _reachable_targets(rng: np.random.Generator, n: int, lu: float = UPPER, ll: float = LOWER) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    r = rng.uniform(abs(lu - ll) + 0.02, 0.99 * (lu + ll), size=(n, 1))
    return d * r


def test_end_lands_on_reachable_targets_with_bones_at_length() -> None:
    """Planted feet and hand contacts are exact only if the end lands on the target with rigid bones."""
    rng = np.random.default_rng(0)
    root = rng.normal(size=(400, 3))
    target = root + _reachable_targets(rng, 400)
    pole = rng.normal(size=(400, 3))
    mid, end, axis = two_bone_ik(root, target, UPPER, LOWER, pole)
    assert mid.shape == end.shape == axis.shape == (400, 3)
    np.testing.assert_allclose(end, target, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(mid - root, axis=-1), UPPER, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(end - mid, axis=-1), LOWER, atol=1e-9)
    # The hinge axis is a unit vector perpendicular to both bones.
    np.testing.assert_allclose(np.linalg.norm(axis, axis=-1), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.sum(axis * (mid - root), -1), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.sum(axis * (end - mid), -1), 0.0, atol=1e-9)


def test_middle_joint_bends_towards_the_pole() -> None:
    """A knee with a forward pole bends forward; flipping the pole flips the bend."""
    root = np.array([0.0, 0.0, 0.9])
    target = np.array([0.0, -0.1, 0.2])
    for pole in (np.array([0.0, -1.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.3])):
        mid, end, _ = two_bone_ik(root, target, UPPER, LOWER, pole)
        line = (end - root) / np.linalg.norm(end - root)
        foot_of = root + line * np.dot(mid - root, line)
        bend = mid - foot_of
        pole_perp = pole - np.dot(pole, line) * line
        # The bend points exactly along the pole's component perpendicular to the root-target line.
        cos = bend @ pole_perp / (np.linalg.norm(bend) * np.linalg.norm(pole_perp))
        assert cos == pytest.approx(1.0, abs=1e-9)
        assert np.linalg.norm(bend) > 0.1  # a real bend, not a straight limb


def test_known_geometry() -> None:
    """Equal bones of 0.5 m to a target 0.6 m straight down: the knee is 0.4 m in front at half height."""
    mid, end, axis = two_bone_ik(np.zeros(3), np.array([0.0, 0.0, -0.6]), 0.5, 0.5, np.array([0.0, -1.0, 0.0]))
    np.testing.assert_allclose(mid, [0.0, -0.4, -0.3], atol=1e-12)
    np.testing.assert_allclose(end, [0.0, 0.0, -0.6], atol=1e-12)
    np.testing.assert_allclose(np.abs(axis), [1.0, 0.0, 0.0], atol=1e-12)


def test_unreachable_targets_are_clamped_along_the_target_direction() -> None:
    """Out-of-reach targets must give a straight-ish limb pointing at the target, never NaNs or stretched bones."""
    root = np.zeros((3, 3))
    target = np.array([[0.0, 0.0, -3.0], [2.0, 0.0, 0.0], [0.0, 0.0, 0.01]])  # too far x2, too close x1
    mid, end, _ = two_bone_ik(root, target, UPPER, 0.30, np.array([0.0, -1.0, 0.0]), reach=0.98)
    dist = np.linalg.norm(end, axis=-1)
    np.testing.assert_allclose(dist[:2], 0.98 * (UPPER + 0.30), atol=1e-12)
    assert dist[2] >= abs(UPPER - 0.30) - 1e-12  # the closest a folded limb can get
    # Still on the root->target ray, and bones keep their lengths.
    direction = target / np.linalg.norm(target, axis=-1, keepdims=True)
    np.testing.assert_allclose(end / dist[:, None], direction, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(mid, axis=-1), UPPER, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(end - mid, axis=-1), 0.30, atol=1e-9)
    assert np.all(np.isfinite(mid))


def test_frame_is_orthonormal_with_the_direction_first() -> None:
    """bone_rotation is built from these frames; a non-orthonormal frame would shear the skeleton."""
    rng = np.random.default_rng(1)
    d, a = rng.normal(size=(100, 3)), rng.normal(size=(100, 3))
    f = frame(d, a)
    np.testing.assert_allclose(np.swapaxes(f, -1, -2) @ f, np.broadcast_to(np.eye(3), f.shape), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(f), 1.0, atol=1e-10)
    np.testing.assert_allclose(f[..., 0], d / np.linalg.norm(d, axis=-1, keepdims=True), atol=1e-12)
    r = bone_rotation(d[0], a[0], d, a)
    np.testing.assert_allclose(r @ (d[0] / np.linalg.norm(d[0])), f[..., 0], atol=1e-10)


def _solve_limb(rng: np.random.Generator, rest_upper: np.ndarray, rest_lower: np.ndarray, rest_axis: np.ndarray,
                n: int = 200) -> tuple[np.ndarray, ...]:
    lu, ll = np.linalg.norm(rest_upper), np.linalg.norm(rest_lower)
    root = rng.normal(size=(n, 3))
    target = root + _reachable_targets(rng, n, lu, ll)
    mid, end, axis = two_bone_ik(root, target, lu, ll, rng.normal(size=(n, 3)))
    upper, lower = limb_rotations(root, mid, end, axis, rest_upper, rest_lower, rest_axis)
    return root, mid, end, axis, upper, lower


def _check_limb_rotations(rest_upper: np.ndarray, rest_lower: np.ndarray, rest_axis: np.ndarray) -> None:
    rng = np.random.default_rng(2)
    root, mid, end, axis, upper, lower = _solve_limb(rng, rest_upper, rest_lower, rest_axis)
    for r in (upper, lower):
        np.testing.assert_allclose(np.swapaxes(r, -1, -2) @ r, np.broadcast_to(np.eye(3), r.shape), atol=1e-10)
        np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-10)
    # FK with these rotations rebuilds the solved joints: rest offsets map onto the solved bones.
    np.testing.assert_allclose(root + upper @ rest_upper, mid, atol=1e-9)
    np.testing.assert_allclose(mid + lower @ rest_lower, end, atol=1e-9)


def test_limb_rotations_map_rest_bones_onto_solved_bones() -> None:
    """The solver stores rotations, not positions: FK of those rotations must rebuild the IK joints."""
    off = make_body(1.74).offsets
    _check_limb_rotations(off[J["L_Knee"]], off[J["L_Ankle"]], np.array([1.0, 0.0, 0.0]))
    _check_limb_rotations(off[J["L_Elbow"]], off[J["L_Wrist"]], np.array([0.0, 0.0, -1.0]))
    _check_limb_rotations(np.array([0.0, 0.0, -0.45]), np.array([0.0, 0.0, -0.41]), np.array([1.0, 0.0, 0.0]))


def _hinge_deviation_deg(rest_upper: np.ndarray, rest_lower: np.ndarray, rest_axis: np.ndarray) -> np.ndarray:
    """Angle between the middle joint's local rotation axis and the rest hinge axis, per solve."""
    rng = np.random.default_rng(3)
    *_, upper, lower = _solve_limb(rng, rest_upper, rest_lower, rest_axis)
    local = np.swapaxes(upper, -1, -2) @ lower
    aa = matrix_to_axis_angle(local)
    angle = np.linalg.norm(aa, axis=-1)
    keep = angle > np.radians(10)  # a well defined axis
    k = rest_axis / np.linalg.norm(rest_axis)
    cos = np.abs(aa[keep] @ k) / angle[keep]
    assert keep.sum() > 50  # enough bent solves to judge
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def test_lower_bone_local_rotation_is_pure_hinge_for_planar_rest_limb() -> None:
    """With the rest bones perpendicular to the hinge axis, the knee's local rotation is pure flexion."""
    dev = _hinge_deviation_deg(np.array([0.0, 0.01, -0.45]), np.array([0.0, 0.03, -0.41]),
                               np.array([1.0, 0.0, 0.0]))
    assert dev.max() < 1e-5
    dev = _hinge_deviation_deg(np.array([0.26, 0.02, 0.0]), np.array([0.25, -0.01, 0.0]), np.array([0.0, 0.0, -1.0]))
    assert dev.max() < 1e-5


def test_lower_bone_local_rotation_stays_near_hinge_for_smpl_offsets() -> None:
    """For SMPL's rest offsets (bones not quite perpendicular to the hinge) the knee/elbow local
    rotation stays within the rest misalignment of the hinge axis: no twist beyond it."""
    off = make_body(1.74).offsets
    knee = _hinge_deviation_deg(off[J["L_Knee"]], off[J["L_Ankle"]], np.array([1.0, 0.0, 0.0]))
    elbow = _hinge_deviation_deg(off[J["L_Elbow"]], off[J["L_Wrist"]], np.array([0.0, 0.0, -1.0]))
    assert knee.max() < 25.0
    assert elbow.max() < 15.0


def test_soft_reach_eases_towards_straight() -> None:
    """Soft IK: exact below the soft share, then the reached distance keeps growing smoothly, never past reach."""
    total = UPPER + LOWER
    r = np.linspace(0.3, 1.6, 400) * total
    target = np.stack([np.zeros_like(r), np.zeros_like(r), -r], -1)
    pole = np.array([0.0, -1.0, 0.0])
    _, end, _ = two_bone_ik(np.zeros((len(r), 3)), target, UPPER, LOWER, pole, reach=0.999, soft=0.9)
    reached = np.linalg.norm(end, axis=-1)
    below = r <= 0.9 * total
    np.testing.assert_allclose(reached[below], r[below], atol=1e-12)
    assert np.all(np.diff(reached) > 0)  # strictly increasing: no snap, no plateau
    assert reached.max() < 0.999 * total
    # Continuous slope at the soft threshold: just above it the end still follows the target.
    eps = 1e-5 * total
    _, just, _ = two_bone_ik(np.zeros(3), np.array([0.0, 0.0, -(0.9 * total + eps)]), UPPER, LOWER, pole, soft=0.9)
    assert np.linalg.norm(just) == pytest.approx(0.9 * total + eps, abs=1e-3 * eps)
    # Without `soft` the old hard clamp holds.
    _, hard, _ = two_bone_ik(np.zeros((len(r), 3)), target, UPPER, LOWER, pole, reach=0.999)
    np.testing.assert_allclose(np.linalg.norm(hard, axis=-1), np.minimum(r, 0.999 * total), atol=1e-12)
