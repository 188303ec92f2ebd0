"""Retargeting onto a user's humanoid rig in the real bpy module: Mixamo, the Unreal mannequin and
generic .L/.R / _l/_r / Left/Right rigs, built here (no downloads) in T- and A-poses, with bones
along their limbs (any roll) or all along +Y, in metres or centimetres under a 0.01 scale. Blender's
evaluated bones must be numpy FK of the motion on the rig's own body, and a full bake puts the palms
on their contacts, the pelvis on the seat and the feet still."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from couch_addon.blender.bake import bake_action  # noqa: E402
from couch_addon.blender.rig import RigError, find_rig  # noqa: E402
from couch_addon.core.skeleton import JOINT_INDEX, JOINT_NAMES, PARENTS, forward_kinematics, make_body  # noqa: E402
from tests.couch_addon.blender.test_smpl_rigs import _test_motion, _world_heads  # noqa: E402
from tests.couch_addon.core.test_retarget_map import (  # noqa: E402
    AUTO_RIG_PRO,
    DOT_LR,
    LEFT_RIGHT,
    MIXAMO,
    ROLE_OF,
    UNREAL,
)

pytestmark = pytest.mark.usefixtures("addon")


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def humanoid_rig(names: dict[str, str], *, height: float = 1.75, a_pose: bool = False, along_y: bool = False,
                 roll: float = 0.0, cm: bool = False, y_up: bool = False, face_plus_y: bool = False,
                 name: str = "Rig") -> bpy.types.Object:
    """A humanoid armature named by `names` (see test_retarget_map), the joints of make_body(height)
    (arms 45 degrees down when a_pose), bones towards their child (with `roll`) or all along data +Y,
    in centimetres under a 0.01 object scale (cm), Y-up data under a 90 degree X rotation (y_up)."""
    body = make_body(height)
    pos = body.rest_joints.copy()
    if a_pose:
        for side, sign in (("L", 1.0), ("R", -1.0)):
            pivot = pos[JOINT_INDEX[f"{side}_Shoulder"]].copy()
            turn = _rot_y(sign * math.radians(45.0))
            for j in ("Shoulder", "Elbow", "Wrist", "Hand"):
                pos[JOINT_INDEX[f"{side}_{j}"]] = pivot + turn @ (pos[JOINT_INDEX[f"{side}_{j}"]] - pivot)
    if face_plus_y:
        pos = pos * np.array([-1.0, -1.0, 1.0])
    to_data = np.eye(3)
    if y_up:
        to_data = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])   # world (x, y, z) -> (x, z, -y)
    k = 100.0 if cm else 1.0
    role = {j: names[ROLE_OF[j]] for j in JOINT_NAMES if not j.endswith("_Hand")}
    role["L_Hand"], role["R_Hand"] = names["L_palm"], names["R_palm"]
    data = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, data)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    made = {}
    if "root" in names:
        eb = data.edit_bones.new(names["root"])
        eb.head, eb.tail = (0.0, 0.0, 0.0), tuple(to_data @ np.array([0.0, 0.0, 0.1 * k]))
        made["root"] = eb
    children = {}
    for j in range(1, 24):
        children.setdefault(int(PARENTS[j]), j)
    children[JOINT_INDEX["Pelvis"]] = JOINT_INDEX["Spine1"]
    children[JOINT_INDEX["Spine3"]] = JOINT_INDEX["Neck"]
    for j, joint in enumerate(JOINT_NAMES):
        head = pos[j]
        if j in children:
            direction = pos[children[j]] - head
        else:
            direction = head - pos[PARENTS[j]]
        direction = direction / np.linalg.norm(direction)
        eb = data.edit_bones.new(role[joint])
        eb.head = tuple(to_data @ head * k)
        tail_dir = np.array([0.0, 1.0, 0.0]) if along_y else to_data @ direction
        eb.tail = tuple(to_data @ head * k + tail_dir * 0.08 * k)
        eb.roll = roll
        parent = None if j == 0 else role[JOINT_NAMES[PARENTS[j]]]
        if j == 0 and "root" in names:
            eb.parent = made["root"]
        elif parent is not None:
            eb.parent = made[parent]
        made[role[joint]] = eb
    bpy.ops.object.mode_set(mode="OBJECT")
    if y_up:
        obj.rotation_euler = (math.radians(90.0), 0.0, 0.0)
    if cm:
        obj.scale = (0.01, 0.01, 0.01)
    bpy.context.view_layer.update()
    return obj


KINDS = {
    "mixamo_a_pose_y_axis_cm": (MIXAMO, dict(a_pose=True, along_y=True, cm=True, y_up=True)),
    "unreal_a_pose_cm_facing_plus_y": (UNREAL, dict(a_pose=True, cm=True, roll=0.7, face_plus_y=True)),
    "dot_lr_t_pose_rolled": (DOT_LR, dict(roll=-1.1)),
    "left_right_a_pose": (LEFT_RIGHT, dict(a_pose=True, roll=0.3)),
    "auto_rig_pro_a_pose_rolled": (AUTO_RIG_PRO, dict(a_pose=True, roll=0.4)),
}


@pytest.mark.parametrize("kind", list(KINDS))
def test_evaluated_bones_are_fk_on_the_rigs_own_body(kind: str) -> None:
    names, opts = KINDS[kind]
    arm = humanoid_rig(names, **opts)
    arm.location = (0.4, -0.7, 0.0)
    bpy.context.view_layer.update()
    info = find_rig(arm)
    assert info.rest_fix is not None and abs(info.body.height - 1.75) < 0.02, info.body.height
    turn = math.degrees(math.acos((np.trace(info.rest_fix[JOINT_INDEX["L_Shoulder"]]) - 1) / 2))
    assert abs(turn - (45.0 if opts.get("a_pose") else 0.0)) < 1.0, turn   # the arm turned up into the T-pose
    # The T-posed body has the rig's own limb lengths.
    ref = make_body(1.75)
    for j in ("L_Elbow", "L_Wrist", "R_Knee", "L_Shoulder"):
        assert abs(info.body.bone_length(j) - ref.bone_length(j)) < 1e-4, j
    local, root = _test_motion()
    bake_action(arm, local, root, bone_names=info.bone_names, rest_fix=info.rest_fix)
    _, joints = forward_kinematics(local, root, info.body.offsets)
    mapped = {j: n for j, n in enumerate(info.bone_names) if n is not None}
    mapped[JOINT_INDEX["L_Hand"]], mapped[JOINT_INDEX["R_Hand"]] = info.palms
    idx = sorted(mapped)
    for f in range(len(local)):
        heads = _world_heads(arm, [mapped[j] for j in idx], 1 + f)
        err = np.linalg.norm(heads - joints[f, idx], axis=-1)
        assert err.max() < 1e-3, (kind, f, JOINT_NAMES[idx[int(err.argmax())]], float(err.max()))


def auto_rig_pro_with_fk_controls() -> bpy.types.Object:
    """An Auto-Rig Pro stand-in: its deform bones (`root.x`, `thigh.l`, `arm.l` ...) in an A-pose, each
    following its FK control (`c_root_master.x`, `c_thigh_fk.l`, `c_arm_fk.l` ...: the same rest,
    parented like the deform bones) by a Copy Transforms constraint, the IK/FK switches at IK."""
    from couch_addon.core.retarget_map import _ARP_CONTROLS

    arm = humanoid_rig(AUTO_RIG_PRO, a_pose=True, roll=0.4, name="ARP")
    deform = {j: AUTO_RIG_PRO[ROLE_OF[j]] for j in JOINT_NAMES if not j.endswith("_Hand")}
    control = {deform[j]: _ARP_CONTROLS[j] for j in deform}
    bpy.ops.object.mode_set(mode="EDIT")
    eb = arm.data.edit_bones
    for name in deform.values():           # parents first: deform follows SMPL order
        c = eb.new(control[name])
        c.head, c.tail, c.roll = eb[name].head, eb[name].tail, eb[name].roll
        parent = eb[name].parent
        c.parent = eb[control[parent.name]] if parent is not None and parent.name in control else None
    for side in "lr":
        for ik in ("c_hand_ik", "c_foot_ik"):
            b = eb.new(f"{ik}.{side}")
            b.head, b.tail = (0.0, 0.0, 0.0), (0.0, 0.0, 0.1)
    bpy.ops.object.mode_set(mode="OBJECT")
    for name in deform.values():
        con = arm.pose.bones[name].constraints.new("COPY_TRANSFORMS")
        con.target, con.subtarget = arm, control[name]
    for side in "lr":
        for ik in ("c_hand_ik", "c_foot_ik"):
            arm.pose.bones[f"{ik}.{side}"]["ik_fk_switch"] = 0.0
    bpy.context.view_layer.update()
    return arm


def test_auto_rig_pro_is_baked_onto_its_fk_controls() -> None:
    from couch_addon.blender.bake import action_fcurves

    arm = auto_rig_pro_with_fk_controls()
    arm.location = (-0.5, 0.3, 0.0)
    bpy.context.view_layer.update()
    info = find_rig(arm)
    assert info.convention == "autorigpro" and info.bone_names[JOINT_INDEX["L_Knee"]] == "leg.l"
    assert dict(zip(JOINT_NAMES, info.controls, strict=True))["L_Shoulder"] == "c_arm_fk.l"
    local, root = _test_motion()
    action = bake_action(arm, local, root, bone_names=info.bone_names, rest_fix=info.rest_fix,
                         controls=info.controls, switches=info.switches)
    keyed = {fc.data_path.split('"')[1] for fc in action_fcurves(action)}
    assert all(n.startswith("c_") for n in keyed) and "c_arm_fk.l" in keyed and "c_hand_ik.r" in keyed, keyed
    _, joints = forward_kinematics(local, root, info.body.offsets)
    mapped = {j: n for j, n in enumerate(info.bone_names) if n is not None}
    mapped[JOINT_INDEX["L_Hand"]], mapped[JOINT_INDEX["R_Hand"]] = info.palms
    idx = sorted(mapped)
    for f in range(len(local)):
        err = np.linalg.norm(_world_heads(arm, [mapped[j] for j in idx], 1 + f) - joints[f, idx], axis=-1)
        assert err.max() < 1e-3, (f, JOINT_NAMES[idx[int(err.argmax())]], float(err.max()))
    assert arm.pose.bones["c_foot_ik.l"]["ik_fk_switch"] == 1.0


def test_error_names_roles_not_invented_bones() -> None:
    names = dict(MIXAMO)
    arm = humanoid_rig(names)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    for n in ("mixamorig:LeftUpLeg",):
        arm.data.edit_bones[n].name = "thing_001"
    bpy.ops.object.mode_set(mode="OBJECT")
    with pytest.raises(RigError) as e:
        find_rig(arm)
    text = str(e.value)
    assert "missing bones for the left thigh (L_Hip)" in text
    assert "mixamorig:pelvis" not in text and "left_hip" not in text
    mapping = {"L_Hip": "thing_001"}
    info = find_rig(arm, mapping)                       # the mapping list fixes it
    assert info.bone_names[JOINT_INDEX["L_Hip"]] == "thing_001"


def _palm_pelvis_feet(s: Any, arm: bpy.types.Object, palms: tuple[str, str], feet: tuple[str, str],
                      pelvis: str) -> dict[str, float]:
    from couch_addon.blender import operators as ops
    from couch_addon.core.chair import sit_target

    scene = bpy.context.scene
    first, last = (int(x) for x in arm.animation_data.action.frame_range)
    frames = range(first, last + 1)
    pos = np.array([_world_heads(arm, [pelvis, *palms, *feet], f) for f in frames])
    _, est = ops.read_chair(bpy.context)
    goal = sit_target(est, ops.chair_field(est), find_rig(arm).body)
    fps = scene.render.fps / scene.render.fps_base
    out = {"palm_L": float(np.linalg.norm(pos[:, 1] - np.array(s.left_contact.location), axis=1).min()),
           "palm_R": float(np.linalg.norm(pos[:, 2] - np.array(s.right_contact.location), axis=1).min()),
           "pelvis_height": float(abs(pos[-1, 0, 2] - goal[2]))}
    end = est.to_canonical(pos[-1, 0])
    (x0, y0), (x1, y1) = est.seat_extent
    out["on_seat"] = float(x0 < end[0] < x1 and y0 < end[1] < y1)
    seated = pos[-int(fps):, 3:5]                         # the last second, seated: feet planted
    speed = np.linalg.norm(np.diff(seated, axis=0), axis=-1) * fps
    out["feet_speed"] = float(np.median(speed))
    return out
