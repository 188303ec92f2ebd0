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


def _pole_angle(base: Any, ik: Any, pole: Any) -> float:
    """The IK constraint's pole angle that keeps the chain base -> ik (edit bones) as at rest with its
    pole at `pole`. Blender turns the chain until the base bone's X cos a + Z sin a points, across the
    base-to-tip line, at the pole: a is that axis's angle (about Y, X towards Z) from X, where the
    plane of the line and the pole crosses the plane normal to the base bone."""
    from mathutils import Vector

    axis = ik.tail - base.head
    across = axis.cross(Vector(pole) - base.head).cross(base.tail - base.head)   # on the pole's side
    return math.atan2(across.dot(base.z_axis), across.dot(base.x_axis))


def auto_rig_pro_with_fk_controls(pole_turn: float = 0.0) -> bpy.types.Object:
    """An Auto-Rig Pro stand-in: its deform bones (`root.x`, `thigh.l`, `arm.l` ...) in an A-pose, each
    following its FK control (`c_root_master.x`, `c_thigh_fk.l`, `c_arm_fk.l` ...: the same rest,
    parented like the deform bones) by a Copy Transforms constraint. The limbs also have ARP's IK: the
    chains `arm_ik` -> `forearm_ik` and `thigh_ik` -> `leg_ik` (an IK constraint, no stretch) reaching for
    `c_hand_ik` / `c_foot_ik` (at the wrist / ankle, turned unlike the hand and foot) with the poles
    `c_arms_pole` behind the elbow and `c_leg_pole` before the knee, at the pole angles that keep the
    rest pose (as ARP sets them; `pole_turn` radians added: a chain that turns at rest), the hand and
    foot following their IK control, the toes `c_toes_ik`; each limb bone copies its IK bone, then its
    FK control with the influence of `ik_fk_switch` on `c_hand_ik` / `c_foot_ik` (1 FK, 0 IK),
    generated at IK."""
    from mathutils import Vector

    from couch_addon.core.retarget_map import _ARP_CONTROLS

    arm = humanoid_rig(AUTO_RIG_PRO, a_pose=True, roll=0.4, name="ARP")
    deform = {j: AUTO_RIG_PRO[ROLE_OF[j]] for j in JOINT_NAMES if not j.endswith("_Hand")}
    control = {deform[j]: _ARP_CONTROLS[j] for j in deform}
    ik_source: dict[str, str] = {}        # limb deform bone -> the bone it copies in IK
    switch_of: dict[str, str] = {}        # limb deform bone -> the bone with its ik_fk_switch
    bpy.ops.object.mode_set(mode="EDIT")
    eb = arm.data.edit_bones
    for name in deform.values():           # parents first: deform follows SMPL order
        c = eb.new(control[name])
        c.head, c.tail, c.roll = eb[name].head, eb[name].tail, eb[name].roll
        parent = eb[name].parent
        c.parent = eb[control[parent.name]] if parent is not None and parent.name in control else None

    def copy(name: str, like: str, parent: Any, tail: Any = None) -> Any:
        b = eb.new(name)
        b.head, b.tail, b.roll = eb[like].head, eb[like].tail if tail is None else tail, eb[like].roll
        b.parent = parent
        return b

    poles = {}
    for s in "lr":
        for upper, lower, end, control_ik, pole, distance in (
                ("arm", "forearm", "hand", "c_hand_ik", "c_arms_pole", 0.35),
                ("thigh", "leg", "foot", "c_foot_ik", "c_leg_pole", -0.45)):
            up, lo, en = f"{upper}.{s}", f"{lower}.{s}", f"{end}.{s}"
            a = copy(f"{upper}_ik.{s}", up, eb[up].parent and eb[control[eb[up].parent.name]], eb[lo].head)
            b = copy(f"{lower}_ik.{s}", lo, a, eb[en].head)
            ctrl = eb.new(f"{control_ik}.{s}")
            ctrl.head, ctrl.tail = eb[en].head, eb[en].head + Vector((0.0, -0.12, 0.0))   # flat, facing forward
            copy(f"{end}_ik.{s}", en, ctrl)
            p = eb.new(f"{pole}.{s}")
            p.head = eb[lo].head + Vector((0.0, distance, 0.0))
            p.tail = p.head + Vector((0.0, 0.0, 0.05))
            poles[f"{lower}_ik.{s}"] = (f"{pole}.{s}", _pole_angle(a, b, p.head))
            for bone, source in ((up, a.name), (lo, b.name), (en, f"{end}_ik.{s}")):
                ik_source[bone], switch_of[bone] = source, f"{control_ik}.{s}"
        toes = f"toes_01.{s}"
        copy(f"c_toes_ik.{s}", toes, eb[f"foot_ik.{s}"])
        ik_source[toes], switch_of[toes] = f"c_toes_ik.{s}", f"c_foot_ik.{s}"
    bpy.ops.object.mode_set(mode="OBJECT")
    for s in "lr":
        for ik in ("c_hand_ik", "c_foot_ik"):
            arm.pose.bones[f"{ik}.{s}"]["ik_fk_switch"] = 0.0
    for bone, (pole, angle) in poles.items():
        con = arm.pose.bones[bone].constraints.new("IK")
        con.target, con.subtarget = arm, f"c_{'hand' if bone.startswith('forearm') else 'foot'}_ik.{bone[-1]}"
        con.pole_target, con.pole_subtarget, con.pole_angle = arm, pole, angle + pole_turn
        con.chain_count = 2
    for name in deform.values():
        if name in ik_source:
            con = arm.pose.bones[name].constraints.new("COPY_TRANSFORMS")
            con.target, con.subtarget = arm, ik_source[name]
        con = arm.pose.bones[name].constraints.new("COPY_TRANSFORMS")
        con.target, con.subtarget = arm, control[name]
        if name in ik_source:              # FK over IK by the switch
            driver = con.driver_add("influence").driver
            driver.type = "AVERAGE"
            var = driver.variables.new()
            var.type = "SINGLE_PROP"
            var.targets[0].id = arm
            var.targets[0].data_path = f'pose.bones["{switch_of[name]}"]["ik_fk_switch"]'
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


def test_auto_rig_pro_stand_in_keeps_its_rest_pose_in_ik() -> None:
    """The stand-in's pole angles are Blender's: generated at IK, every limb is at rest."""
    arm = auto_rig_pro_with_fk_controls()
    bones = [b for s in "lr" for b in (f"arm.{s}", f"forearm.{s}", f"hand.{s}", f"thigh.{s}", f"leg.{s}")]
    err = [np.linalg.norm(np.array(arm.pose.bones[b].tail) - np.array(arm.data.bones[b].tail_local)) for b in bones]
    assert max(err) < 1e-5, dict(zip(bones, err, strict=True))
    turned = auto_rig_pro_with_fk_controls(pole_turn=0.7)      # the other pole angles do turn the limbs
    assert np.linalg.norm(np.array(turned.pose.bones["leg.l"].head) - np.array(turned.data.bones["leg.l"].head_local)
                          ) > 0.02


@pytest.mark.parametrize("variant", ["plain", "turned_scaled", "pole_angles_off_rest"])
def test_auto_rig_pro_ik_controls_snap_to_the_fk_bake(variant: str) -> None:
    """After a bake onto the FK controls, switching Auto-Rig Pro's limbs to IK (`ik_fk_switch` 0) shows
    the same pose: wrists, ankles, toes and palms within a millimetre of FK on every frame, elbows and
    knees too (the stand-in's IK does not stretch; Rigify's does, and its are within 2.4 cm), also where
    the pole angles turn the limbs at rest; with the IK controls' keys muted it is elsewhere."""
    from couch_addon.blender.bake import action_fcurves

    arm = auto_rig_pro_with_fk_controls(pole_turn=0.7 if variant == "pole_angles_off_rest" else 0.0)
    arm.location = (-0.5, 0.3, 0.0)
    if variant != "plain":
        arm.rotation_euler = (0.0, 0.0, math.radians(50.0))
        arm.scale = (0.7, 0.7, 0.7)
    bpy.context.view_layer.update()
    info = find_rig(arm)
    ik = dict(zip(JOINT_NAMES, info.ik_controls, strict=True))
    poles = dict(zip(JOINT_NAMES, info.poles, strict=True))
    assert (ik["L_Wrist"], ik["R_Ankle"], ik["L_Foot"], poles["L_Elbow"], poles["R_Knee"]) == (
        "c_hand_ik.l", "c_foot_ik.r", "c_toes_ik.l", "c_arms_pole.l", "c_leg_pole.r")
    local, root = _test_motion(frames=12)
    action = bake_action(arm, local, root, bone_names=info.bone_names, rest_fix=info.rest_fix,
                         **info.control_options())
    ends = ["hand.l", "hand.r", "foot.l", "foot.r", "toes_01.l", "toes_01.r", *info.palms,
            "forearm.l", "forearm.r", "leg.l", "leg.r"]
    frames = range(1, len(local) + 1)

    def heads() -> np.ndarray:
        return np.array([_world_heads(arm, ends, f) for f in frames])

    fk = heads()
    switches = [fc for fc in action_fcurves(action) if fc.data_path.endswith('["ik_fk_switch"]')]
    assert len(switches) == 4 and all(fc.evaluate(1) == 1.0 for fc in switches)
    for fc in switches:                      # the animator's switch: every limb to IK
        fc.keyframe_points[0].co.y = 0.0
        fc.update()
    err = np.linalg.norm(heads() - fk, axis=-1)
    assert arm.pose.bones["c_hand_ik.l"]["ik_fk_switch"] == 0.0
    print(f"auto-rig pro IK snap ({variant}): wrists/ankles/toes/palms IK vs FK worst "
          f"{err[:, :8].max() * 1000:.3f} mm; elbows {err[:, 8:10].max() * 1000:.3f} mm, "
          f"knees {err[:, 10:].max() * 1000:.3f} mm")
    assert err[:, :8].max() < 1e-3, (ends[int(err[:, :8].max(0).argmax())], float(err.max()))
    assert err[:, 8:].max() < 1e-3, (ends[8 + int(err[:, 8:].max(0).argmax())], float(err[:, 8:].max()))
    for c in {c for c in info.ik_controls + info.poles if c}:
        for fc in [fc for fc in action_fcurves(action) if fc.data_path.startswith(f'pose.bones["{c}"]')]:
            fc.mute = True
    assert np.linalg.norm(heads() - fk, axis=-1).max() > 0.1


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
