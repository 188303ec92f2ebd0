"""Contact labels detected from geometry, the same way for synthetic and real captures.

A foot is in contact when the ball of the foot is near the floor and nearly still; a palm when it
is on the chair's surface and nearly still; the pelvis when it rides on the seat (at the seated
clearance above the chair) and nearly still. Thresholds scale with body height where the body sets
them. `distance_fn` maps world points (..., 3) to signed distances to the chair (negative inside).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from couch_addon.core.skeleton import FOOT_JOINT_HEIGHT_FRACTION, JOINT_INDEX, PELVIS_SEAT_CLEARANCE_FRACTION

LABEL_JOINTS = ("Pelvis", "L_Hand", "R_Hand", "L_Foot", "R_Foot")
FOOT_HEIGHT_MARGIN = 0.025   # m above the foot joint's standing height
FOOT_SPEED = 0.15            # m/s
HAND_SURFACE_DISTANCE = 0.02  # m
HAND_SPEED = 0.15
PELVIS_MARGIN = 0.05
PELVIS_SPEED = 0.25


def joint_speed(positions: np.ndarray, fps: float) -> np.ndarray:
    """Speed (T, ...) by central differences (one-sided at the ends)."""
    vel = np.gradient(positions, 1.0 / fps, axis=0)
    return np.linalg.norm(vel, axis=-1)


def contact_labels(joints: np.ndarray, distance_fn: Callable[[np.ndarray], np.ndarray] | None,
                   height: float, fps: float, floor_z: float = 0.0) -> np.ndarray:
    """(T, 5) booleans for Pelvis, L_Hand, R_Hand, L_Foot, R_Foot from joint positions (T, 24|22, 3)."""
    idx = [JOINT_INDEX[n] for n in LABEL_JOINTS]
    pts = joints[:, idx]
    speed = joint_speed(pts, fps)
    out = np.zeros(pts.shape[:2], bool)
    foot_h = FOOT_JOINT_HEIGHT_FRACTION * height
    for k in (3, 4):
        out[:, k] = (pts[:, k, 2] - floor_z < foot_h + FOOT_HEIGHT_MARGIN) & (speed[:, k] < FOOT_SPEED)
    if distance_fn is not None:
        dist = distance_fn(pts[:, :3])
        for k in (1, 2):
            out[:, k] = (np.abs(dist[:, k]) < HAND_SURFACE_DISTANCE) & (speed[:, k] < HAND_SPEED)
        clearance = PELVIS_SEAT_CLEARANCE_FRACTION * height
        out[:, 0] = (dist[:, 0] < clearance + PELVIS_MARGIN) & (speed[:, 0] < PELVIS_SPEED)
    return out
