"""A procedural chair for a take that comes without one, fitted to the seated pose.

The seat goes under the pelvis at the seated clearance (`PELVIS_SEAT_CLEARANCE_FRACTION` of the
body height), the chair faces where the hips face, and the backrest goes behind the lower back
with the gap the synthetic sitter keeps. The rest of the shape is the family's mid-range spec, so
a take gets a plausible chair of the catalogue's kind rather than a made-up one.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from couch_addon.core.mesh_field import MeshField
from couch_addon.core.procedural_chairs import Chair, ChairSpec, build_chair, chair_to_world, world_to_chair
from couch_addon.core.sensors import posed_sdf
from couch_addon.core.skeleton import JOINT_INDEX, PELVIS_SEAT_CLEARANCE_FRACTION, yaw_of_direction

J = JOINT_INDEX
BACK_GAP_FRACTION = 0.095  # of height: pelvis joint to the backrest's front (the lower back is 0.085 h behind)
# Mid-range specs of the procedural families (see procedural_chairs.sample_spec).
FAMILY_SPECS: dict[str, ChairSpec] = {
    "straight": ChairSpec("straight", seat_height=0.46, seat_width=0.46, seat_depth=0.44, seat_thickness=0.045,
                          back_height=0.45, back_angle=9.0, back_thickness=0.045, leg_style="four",
                          leg_thickness=0.04),
    "armchair": ChairSpec("armchair", seat_height=0.445, seat_width=0.54, seat_depth=0.48, seat_thickness=0.075,
                          back_height=0.50, back_angle=11.0, back_thickness=0.075, arm_height=0.22,
                          arm_width=0.075, arm_length=0.43, leg_style="four", leg_thickness=0.05),
    "stool": ChairSpec("stool", seat_height=0.48, seat_width=0.38, seat_depth=0.36, seat_thickness=0.045,
                       leg_style="four", leg_thickness=0.04),
}
SEAT_HEIGHT_RANGE = (0.30, 0.75)  # a fitted seat outside this is not a chair (kneeling, bar stool)


def seated_frames(sits: list[dict[str, int]], t: int) -> np.ndarray:
    """Frames while seated (from `seated` to `stand_start`, or the end) of every sit."""
    mask = np.zeros(t, bool)
    for s in sits:
        end = s["stand_start"] if s["stood"] >= 0 else t
        mask[s["seated"]:max(end, s["seated"] + 1)] = True
    return mask


def fit_chair(joints: np.ndarray, height: float, sits: list[dict[str, int]], family: str = "straight",
              chair_id: str = "fitted") -> tuple[Chair, np.ndarray, np.ndarray]:
    """(chair, pose (x, y, z, yaw), seated pelvis (3,)) for the take's first sit.

    Raises ValueError when there is no sit or the implied seat height is not a chair's.
    """
    if not sits:
        raise ValueError("no sit to fit a chair to")
    if family not in FAMILY_SPECS:
        raise ValueError(f"family must be one of {sorted(FAMILY_SPECS)}, got {family!r}")
    s = sits[0]
    end = s["stand_start"] if s["stood"] >= 0 else len(joints)
    seg = joints[s["seated"]:max(end, s["seated"] + 1)]
    pelvis = np.median(seg[:, J["Pelvis"]], axis=0)
    seat_h = float(pelvis[2] - PELVIS_SEAT_CLEARANCE_FRACTION * height)
    if not SEAT_HEIGHT_RANGE[0] <= seat_h <= SEAT_HEIGHT_RANGE[1]:
        raise ValueError(f"the seated pelvis implies a seat {seat_h:.2f} m high, outside {SEAT_HEIGHT_RANGE}")
    lat = np.median(seg[:, J["L_Hip"], :2] - seg[:, J["R_Hip"], :2], axis=0)
    facing = np.array([lat[1], -lat[0]]) / max(np.linalg.norm(lat), 1e-9)  # left is +X, facing -Y
    yaw = float(yaw_of_direction(facing))
    spec = replace(FAMILY_SPECS[family], seat_height=seat_h)
    chair = build_chair(chair_id, spec)
    # Pelvis in the chair frame: centred across, the back gap in front of the backrest (or, on a
    # stool, the seat centre); the chair origin then follows from the seated pelvis.
    y_c = spec.seat_depth / 2 - spec.back_thickness - BACK_GAP_FRACTION * height if spec.back_height > 0 else 0.0
    y_c = float(np.clip(y_c, -spec.seat_depth / 2 + 0.1, spec.seat_depth / 2 - 0.05))
    origin = pelvis - chair_to_world(np.array([0.0, y_c, 0.0]), np.array([0.0, 0.0, 0.0, yaw]))
    pose = np.array([origin[0], origin[1], 0.0, yaw])
    return chair, pose, pelvis


def chair_distance_fn(chair: Chair, pose: np.ndarray):
    """World points (..., 3) -> signed distance to a posed procedural chair."""
    return lambda p: chair.sdf(world_to_chair(p, pose))


def mesh_distance_fn(vertices: np.ndarray, faces: np.ndarray, pose: np.ndarray):
    """World points -> signed distance to a posed triangle mesh (a user's or a scanned chair), by
    the same `MeshField` the sensors use, so real and synthetic chairs are measured alike."""
    return posed_sdf(MeshField(np.asarray(vertices, np.float64), np.asarray(faces, np.int64)), pose)
