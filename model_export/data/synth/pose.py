"""Turn per-frame controls (pelvis, trunk lean, foot plants, hand targets) into SMPL local rotations.

The trunk is driven directly by rotations; legs and arms are solved with two-bone IK so planted
feet stay exactly where they were planted and hands land exactly on their contacts. Arms can also
be driven by forward kinematics (walking arm swing) and blended towards IK per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from couch_addon.core.ik import bone_rotation, limb_rotations, two_bone_ik
from couch_addon.core.skeleton import (
    JOINT_INDEX,
    Body,
    forward_kinematics,
    rot_x,
    rot_y,
    rot_z,
    slerp_matrices,
)

J = JOINT_INDEX
LEGS = (("L_Hip", "L_Knee", "L_Ankle", "L_Foot"), ("R_Hip", "R_Knee", "R_Ankle", "R_Foot"))
ARMS = (("L_Shoulder", "L_Elbow", "L_Wrist", "L_Hand", "L_Collar"),
        ("R_Shoulder", "R_Elbow", "R_Wrist", "R_Hand", "R_Collar"))
ELBOW_REST_AXIS = (np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0]))
KNEE_REST_AXIS = np.array([1.0, 0.0, 0.0])


@dataclass
class Controls:
    """Everything that drives one sequence, per frame (T), in one frame of reference."""

    pelvis_pos: np.ndarray      # (T, 3)
    yaw: np.ndarray             # (T,) heading
    pelvis_pitch: np.ndarray    # (T,) radians, forward positive
    pelvis_roll: np.ndarray     # (T,) radians
    pelvis_twist: np.ndarray    # (T,) radians about Z on top of the heading
    spine_pitch: np.ndarray     # (T, 3) Spine1..3 forward bend, radians
    spine_roll: np.ndarray      # (T, 3)
    spine_twist: np.ndarray     # (T, 3)
    neck_pitch: np.ndarray      # (T,)
    head_pitch: np.ndarray      # (T,)
    head_yaw: np.ndarray        # (T,)
    ankle_target: np.ndarray    # (T, 2, 3)
    foot_rot: np.ndarray        # (T, 2, 3, 3) global orientation of the feet
    knee_pole: np.ndarray       # (T, 2, 3)
    arm_swing: np.ndarray       # (T, 2) shoulder swing (forward positive), radians
    elbow_flex: np.ndarray      # (T, 2) radians
    hand_target: np.ndarray     # (T, 2, 3) palm target for IK
    hand_dir: np.ndarray        # (T, 2, 3) direction wrist -> palm at the target
    elbow_pole: np.ndarray      # (T, 2, 3)
    ik_weight: np.ndarray       # (T, 2) 0 = FK arm swing, 1 = IK to hand_target
    foot_relax: np.ndarray      # (T, 2) 1 = foot hangs relaxed from the shin instead of foot_rot


def pelvis_rotation(c: Controls) -> np.ndarray:
    return rot_z(c.yaw + c.pelvis_twist) @ rot_x(c.pelvis_pitch) @ rot_y(c.pelvis_roll)


def trunk_locals(c: Controls) -> np.ndarray:
    """Local rotations with the trunk posed and limbs at rest: (T, 24, 3, 3)."""
    t = len(c.yaw)
    local = np.tile(np.eye(3), (t, 24, 1, 1))
    local[:, 0] = pelvis_rotation(c)
    for k, name in enumerate(("Spine1", "Spine2", "Spine3")):
        local[:, J[name]] = rot_z(c.spine_twist[:, k]) @ rot_x(c.spine_pitch[:, k]) @ rot_y(c.spine_roll[:, k])
    local[:, J["Neck"]] = rot_x(c.neck_pitch)
    local[:, J["Head"]] = rot_z(c.head_yaw) @ rot_x(c.head_pitch)
    return local


def fk_arm_locals(c: Controls, side: int) -> tuple[np.ndarray, np.ndarray]:
    """Hanging, swinging arm: shoulder and elbow local rotations (T, 3, 3) each."""
    sign = 1.0 if side == 0 else -1.0
    hang = rot_y(sign * np.radians(87.0))  # T-pose arm down to the side, a little abducted
    shoulder = rot_x(-c.arm_swing[:, side]) @ hang
    elbow = rot_z(-sign * c.elbow_flex[:, side])
    return shoulder, elbow


def limit_angle(v: np.ndarray, ref: np.ndarray, max_angle: float) -> np.ndarray:
    """Unit vectors v turned towards ref where they are more than max_angle away from it."""
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    r = ref / np.maximum(np.linalg.norm(ref, axis=-1, keepdims=True), 1e-9)
    cos = np.clip(np.sum(v * r, -1, keepdims=True), -1.0, 1.0)
    ang = np.arccos(cos)
    perp = v - cos * r
    perp /= np.maximum(np.linalg.norm(perp, axis=-1, keepdims=True), 1e-9)
    clamped = r * np.cos(max_angle) + perp * np.sin(max_angle)
    return np.where(ang > max_angle, clamped, v)


def solve(body: Body, c: Controls) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (T, 24, 3, 3) and joint positions (T, 24, 3) for the controls."""
    off = body.offsets
    local = trunk_locals(c)
    glob_r, glob_p = forward_kinematics(local, c.pelvis_pos, off)

    for side, (hip, knee, ankle, _foot) in enumerate(LEGS):
        root = glob_p[:, J[hip]]
        target = c.ankle_target[:, side]
        mid, end, axis = two_bone_ik(root, target, np.linalg.norm(off[J[knee]]), np.linalg.norm(off[J[ankle]]),
                                     c.knee_pole[:, side])
        up, low = limb_rotations(root, mid, end, axis, off[J[knee]], off[J[ankle]], KNEE_REST_AXIS)
        parent = glob_r[:, 0]
        local[:, J[hip]] = np.swapaxes(parent, -1, -2) @ up
        local[:, J[knee]] = np.swapaxes(up, -1, -2) @ low
        local[:, J[ankle]] = np.swapaxes(low, -1, -2) @ c.foot_rot[:, side]
        if np.any(c.foot_relax[:, side] > 0):
            relaxed = np.broadcast_to(rot_x(np.radians(20.0)), local[:, J[ankle]].shape)
            local[:, J[ankle]] = slerp_matrices(local[:, J[ankle]], relaxed, c.foot_relax[:, side])

    for side, (sh, el, wr, hand, collar) in enumerate(ARMS):
        fk_sh, fk_el = fk_arm_locals(c, side)
        w = c.ik_weight[:, side]
        if np.any(w > 0):
            root = glob_p[:, J[sh]]
            hand_len = np.linalg.norm(off[J[hand]])
            hand_dir = c.hand_dir[:, side]
            for _ in range(2):  # second pass: keep the hand within 50 deg of the forearm
                wrist_target = c.hand_target[:, side] - hand_dir * hand_len
                mid, end, axis = two_bone_ik(root, wrist_target, np.linalg.norm(off[J[el]]),
                                             np.linalg.norm(off[J[wr]]), c.elbow_pole[:, side], soft=0.93)
                hand_dir = limit_angle(hand_dir, end - mid, np.radians(50.0))
            up, low = limb_rotations(root, mid, end, axis, off[J[el]], off[J[wr]], ELBOW_REST_AXIS[side])
            palm = bone_rotation(off[J[hand]], ELBOW_REST_AXIS[side], hand_dir, axis)
            parent = glob_r[:, J[collar]]
            ik_sh = np.swapaxes(parent, -1, -2) @ up
            ik_el = np.swapaxes(up, -1, -2) @ low
            ik_wr = np.swapaxes(low, -1, -2) @ palm
            local[:, J[sh]] = slerp_matrices(fk_sh, ik_sh, w)
            local[:, J[el]] = slerp_matrices(fk_el, ik_el, w)
            local[:, J[wr]] = slerp_matrices(np.broadcast_to(np.eye(3), ik_wr.shape), ik_wr, w)
        else:
            local[:, J[sh]] = fk_sh
            local[:, J[el]] = fk_el
    _, joints = forward_kinematics(local, c.pelvis_pos, off)
    return local, joints
