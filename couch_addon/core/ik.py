"""Analytic two-bone IK and bone-frame rotations, batched over frames.

Used by the capture synthesis (legs to planted feet, hands to contacts) and by the contact lock
that runs after the networks. A limb is a hinge chain (hip-knee-ankle, shoulder-elbow-wrist): in
the solved pose the upper and lower bones share one hinge axis, so the limb bends in one plane
and never twists through itself. The middle joint's local rotation is a flexion about the rest
hinge axis up to SMPL's rest pose, whose thigh and shin (upper and fore arm) are not exactly
perpendicular to that axis: the off-axis part is the rest misalignment (up to about 20 degrees at
the knee), not a twist of the limb.
"""

from __future__ import annotations

import numpy as np


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def frame(direction: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Orthonormal frame (..., 3, 3) with columns (direction, axis x direction, axis), axis made
    orthogonal to direction."""
    d = _unit(direction)
    a = _unit(axis - np.sum(axis * d, -1, keepdims=True) * d)
    return np.stack([d, np.cross(a, d), a], axis=-1)


def bone_rotation(rest_dir: np.ndarray, rest_axis: np.ndarray, cur_dir: np.ndarray,
                  cur_axis: np.ndarray) -> np.ndarray:
    """Global rotation taking a bone's rest (direction, hinge axis) onto its current ones."""
    return frame(cur_dir, cur_axis) @ np.swapaxes(frame(np.broadcast_to(rest_dir, cur_dir.shape),
                                                        np.broadcast_to(rest_axis, cur_dir.shape)), -1, -2)


def two_bone_ik(root: np.ndarray, target: np.ndarray, len_upper: float, len_lower: float,
                pole: np.ndarray, reach: float = 0.999, soft: float | None = None,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Place the middle joint of a two-bone chain so its end lands on `target`.

    root, target, pole: (..., 3); `pole` is the direction the middle joint should point to (the
    knee's forward, the elbow's outward-back). Targets out of reach are clamped to `reach` of the
    full length. With `soft` (a share of the length, e.g. 0.9), targets beyond that share are
    approached exponentially, so the limb eases towards straight instead of snapping straight.
    Returns (middle joint, end joint, hinge axis), each (..., 3).
    """
    d = target - root
    dist = np.linalg.norm(d, axis=-1, keepdims=True)
    direction = d / np.maximum(dist, 1e-12)
    longest = reach * (len_upper + len_lower)
    if soft is not None:
        d0 = soft * (len_upper + len_lower)
        span = longest - d0
        dist = np.where(dist > d0, d0 + span * (1 - np.exp(-(dist - d0) / span)), dist)
    dist = np.clip(dist, abs(len_upper - len_lower) + 1e-4, longest)
    along = (len_upper**2 - len_lower**2 + dist**2) / (2 * dist)
    height = np.sqrt(np.maximum(len_upper**2 - along**2, 0.0))
    bend = _unit(pole - np.sum(pole * direction, -1, keepdims=True) * direction)
    mid = root + along * direction + height * bend
    end = root + dist * direction
    axis = _unit(np.cross(bend, direction))
    return mid, end, axis


def limb_rotations(root: np.ndarray, mid: np.ndarray, end: np.ndarray, axis: np.ndarray,
                   rest_upper: np.ndarray, rest_lower: np.ndarray, rest_axis: np.ndarray,
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Global rotations of the upper and lower bone for joint positions from `two_bone_ik`."""
    upper = bone_rotation(rest_upper, rest_axis, mid - root, axis)
    lower = bone_rotation(rest_lower, rest_axis, end - mid, axis)
    return upper, lower
