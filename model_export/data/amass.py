"""AMASS-style ``.npz`` takes (SMPL / SMPL-H axis-angle ``poses``, ``trans``, ``mocap_framerate``)
played on the project's own skeleton, without the SMPL model files.

The first 22 joints of SMPL and SMPL-H share names and order with ours, so their rotations apply
as they are once the axes agree: SMPL's body frame is Y up, ours Z up (x, y, z) -> (x, -z, y), so
local rotations are conjugated by that turn. AMASS worlds are already Z up (the root orientation
stands the body up), so the world is left alone unless `world_up="y"`. The rest skeleton is the
project's template at the given height (the shape `betas` need the SMPL model to mean anything).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from couch_addon.core.skeleton import (
    FOOT_JOINT_HEIGHT_FRACTION,
    JOINT_INDEX,
    NUM_JOINTS,
    NUM_NET_JOINTS,
    axis_angle_to_matrix,
    forward_kinematics,
    make_body,
    matrix_to_quat,
)
from model_export.data.bvh import YUP_TO_ZUP
from model_export.data.capture_format import FPS
from model_export.data.retarget import FLOOR_TOLERANCE, Retargeted, resample

# SMPL's pelvis joint sits this far from the model origin in its rest frame (neutral body, metres);
# `trans` moves the model origin, so the pelvis is at trans + this (not rotated by the root).
SMPL_PELVIS_REST = np.array([0.0019, -0.2233, 0.0282])
FPS_KEYS = ("mocap_framerate", "mocap_frame_rate", "fps", "frame_rate")


class AmassError(ValueError):
    """An npz that is not an AMASS-style take, with the reason."""


def load_amass(path: str | Path, height: float = 1.70, world_up: str = "z", floor: bool = True) -> Retargeted:
    """An AMASS-style npz as a 30 fps take on a `height` m body (Z up, feet on z = 0)."""
    with np.load(path, allow_pickle=False) as data:
        keys = set(data.files)
        if "poses" not in keys or "trans" not in keys:
            raise AmassError(f"{path}: an AMASS take needs 'poses' and 'trans' (has {sorted(keys)})")
        poses = np.asarray(data["poses"], dtype=np.float64)
        trans = np.asarray(data["trans"], dtype=np.float64)
        fps_key = next((k for k in FPS_KEYS if k in keys), None)
        fps = float(data[fps_key]) if fps_key else float(FPS)
    return smpl_take(poses, trans, fps, height, world_up, floor, str(path))


def smpl_take(poses: np.ndarray, trans: np.ndarray, fps: float, height: float = 1.70, world_up: str = "z",
              floor: bool = True, path: str = "<arrays>") -> Retargeted:
    """SMPL / SMPL-H axis-angle poses (T, 3k) and translations (T, 3) as a 30 fps take on the
    project's skeleton; `world_up` says which axis of the source world points up ("z", "y", "-y")."""
    if poses.ndim != 2 or poses.shape[1] < 3 * NUM_NET_JOINTS or poses.shape[1] % 3:
        raise AmassError(f"{path}: poses must be (T, 3k) with k >= 22 joints, got {poses.shape}")
    if trans.shape != (len(poses), 3):
        raise AmassError(f"{path}: trans must be ({len(poses)}, 3), got {trans.shape}")
    t = len(poses)
    aa = poses.reshape(t, -1, 3)
    rot = np.broadcast_to(np.eye(3), (t, NUM_JOINTS, 3, 3)).copy()
    rot[:, :NUM_NET_JOINTS] = axis_angle_to_matrix(aa[:, :NUM_NET_JOINTS])
    if aa.shape[1] == 24:  # plain SMPL: joints 22, 23 are the hands; SMPL-H's are finger joints
        rot[:, 22:24] = axis_angle_to_matrix(aa[:, 22:24])
    a = YUP_TO_ZUP
    local = a @ rot @ a.T
    pelvis = trans + SMPL_PELVIS_REST
    if world_up == "z":  # AMASS: the root orientation maps the Y-up body into a Z-up world
        local[:, 0] = rot[:, 0] @ a.T
    elif world_up in ("y", "-y"):  # a Y-up (or camera-style Y-down) world turned Z up
        w = a if world_up == "y" else a @ np.diag([1.0, -1.0, -1.0])
        pelvis = pelvis @ w.T
        local[:, 0] = w @ rot[:, 0] @ a.T
    else:
        raise AmassError(f"world_up must be 'z', 'y' or '-y', got {world_up!r}")
    pelvis, local = resample(pelvis, local, fps)
    body = make_body(height)
    _, joints = forward_kinematics(local, pelvis, body.offsets)
    shift = 0.0
    if floor:
        feet = np.minimum(joints[:, JOINT_INDEX["L_Foot"], 2], joints[:, JOINT_INDEX["R_Foot"], 2])
        shift = FOOT_JOINT_HEIGHT_FRACTION * height - float(np.percentile(feet, 2))
        shift = 0.0 if abs(shift) < FLOOR_TOLERANCE else shift
    pelvis = pelvis + np.array([0.0, 0.0, shift])
    joints = joints + np.array([0.0, 0.0, shift])
    info = {"format": "amass", "source_fps": round(fps, 3), "source_frames": t, "pose_joints": aa.shape[1],
            "world_up": world_up, "floor_shift_m": round(shift, 4), "height_m": height}
    return Retargeted(matrix_to_quat(local), pelvis, body.offsets.copy(), joints, height, FPS, info)


def to_amass_arrays(local_rot_quat: np.ndarray, root_pos: np.ndarray, fps: float = FPS) -> dict[str, np.ndarray]:
    """The inverse of `load_amass` for the rotations (tests and export): SMPL axis-angle `poses`
    (T, 72), `trans` and `mocap_framerate` from our local quaternions and pelvis positions."""
    from couch_addon.core.skeleton import matrix_to_axis_angle, quat_to_matrix

    a = YUP_TO_ZUP
    local = quat_to_matrix(np.asarray(local_rot_quat, dtype=np.float64))
    rot = a.T @ local @ a
    rot[:, 0] = local[:, 0] @ a
    return {"poses": matrix_to_axis_angle(rot).reshape(len(local), -1), "trans": root_pos - SMPL_PELVIS_REST,
            "mocap_framerate": np.float64(fps)}
