"""Studio pipeline features in the real bpy module: the scene's frame rate, takes that survive a save,
existing animation left as it was."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from tests.couch_addon.blender.test_addon import chair_object  # noqa: E402

pytestmark = pytest.mark.usefixtures("addon")


def ready_scene(s: Any, seconds: float = 4.0) -> None:
    s.chair = chair_object(4)
    assert bpy.ops.couch.add_start() == {"FINISHED"}
    assert bpy.ops.couch.add_contacts() == {"FINISHED"}
    s.seconds, s.frame_start = seconds, 1


def heads(arm: bpy.types.Object, frame: float, bones: tuple[str, ...]) -> np.ndarray:
    scene = bpy.context.scene
    scene.frame_set(int(frame), subframe=float(frame - int(frame)))
    return np.array([np.array(arm.matrix_world @ arm.pose.bones[b].head) for b in bones])


def keyed_range(action: bpy.types.Action) -> tuple[float, float]:
    return tuple(action.frame_range)


def test_bakes_keep_their_seconds_at_the_scene_frame_rate(addon: Any) -> None:
    s = addon
    ready_scene(s, seconds=4.0)
    scene = bpy.context.scene
    bones = ("Pelvis", "L_Hand", "R_Hand", "L_Foot")
    times = np.arange(0.0, 4.0, 0.5)
    results = {}
    for fps, base in ((30, 1.0), (24, 1.0), (60, 1.0), (25, 1.0), (50, 1.0), (30, 1.001)):
        scene.render.fps, scene.render.fps_base = fps, base
        assert bpy.ops.couch.bake() == {"FINISHED"}
        arm = s.armature
        action = arm.animation_data.action
        first, last = keyed_range(action)
        rate = fps / base
        results[(fps, base)] = ((last - first) / rate, np.array([heads(arm, first + t * rate, bones) for t in times]))
    seconds30, pose30 = results[(30, 1.0)]
    assert abs(seconds30 - (4.0 - 1 / 30)) < 1e-6
    for (fps, base), (seconds, pose) in results.items():
        assert abs(seconds - seconds30) <= base / fps + 1e-6, (fps, seconds, seconds30)   # within a frame
        err = np.linalg.norm(pose - pose30, axis=-1).max(-1)
        on_key = np.abs(times * fps / base - np.round(times * fps / base)) < 1e-9
        # Where the time is a key at both rates the pose is the 30 fps one; between keys (25 fps at
        # 0.5 s, 29.97 fps) Blender interpolates the keys linearly, a few millimetres off.
        assert err[on_key].max(initial=0.0) < 1e-4, (fps, base, err)
        assert err.max() < 0.02, (fps, base, err)


def _pose_at(arm: bpy.types.Object, frame: int, bones: tuple[str, ...]) -> np.ndarray:
    bpy.context.scene.frame_set(frame)
    return np.array([np.array(arm.pose.bones[b].matrix) for b in bones])


def test_three_takes_survive_save_and_reopen_and_switch(addon: Any, tmp_path: Path) -> None:
    from couch_addon.blender.bake import takes_for
    from tests.couch_addon.blender.test_addon import _draw_all

    s = addon
    ready_scene(s, seconds=2.0)
    for seed in range(3):
        s.seed = seed
        s.start.location.x += 0.3                                        # a different walk each take
        assert bpy.ops.couch.bake() == {"FINISHED"}
    arm = s.armature
    names = [a.name for a in takes_for(arm)]
    assert names == ["COUCH_Chair_0", "COUCH_Chair_1", "COUCH_Chair_2"]
    assert "COUCH_UL_takes" in _draw_all()["lists"]
    before = {n: (bpy.ops.couch.use_take(action=n), _pose_at(arm, 40, ("Pelvis", "L_Hand")))[1] for n in names}
    assert np.abs(before[names[0]] - before[names[1]]).max() > 1e-3      # the takes differ
    path = tmp_path / "takes.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    s = bpy.context.scene.couch
    arm = s.armature
    assert [a.name for a in takes_for(arm)] == names
    assert all(bpy.data.actions[n].use_fake_user for n in names)
    for n in names:
        assert bpy.ops.couch.use_take(action=n) == {"FINISHED"}
        assert arm.animation_data.action.name == n
        np.testing.assert_allclose(_pose_at(arm, 40, ("Pelvis", "L_Hand")), before[n], atol=1e-6)
    s.take_index = bpy.data.actions.find(names[1])                       # clicking the list plays it too
    assert arm.animation_data.action.name == names[1]
    with pytest.raises(RuntimeError, match="is not a take of"):
        bpy.ops.couch.use_take(action="Nope")


def test_an_euler_action_keyed_before_plays_as_before(addon: Any) -> None:
    from bpy_extras.anim_utils import action_ensure_channelbag_for_slot

    from couch_addon.blender.bake import takes_for

    s = addon
    ready_scene(s, seconds=2.0)
    assert bpy.ops.couch.create_body() == {"FINISHED"}
    arm = s.armature
    pb = arm.pose.bones["L_Shoulder"]
    pb.rotation_mode = "XYZ"
    arm.pose.bones["R_Elbow"].rotation_mode = "AXIS_ANGLE"
    prior = bpy.data.actions.new("Animator_wave")
    slot = prior.slots.new(id_type="OBJECT", name=arm.name)
    arm.animation_data_create()
    arm.animation_data.action, arm.animation_data.action_slot = prior, slot
    fc = action_ensure_channelbag_for_slot(prior, slot).fcurves.new('pose.bones["L_Shoulder"].rotation_euler', index=2)
    fc.keyframe_points.insert(1, 0.0)
    fc.keyframe_points.insert(20, -0.5)
    bones = ("L_Shoulder", "L_Elbow", "L_Hand")
    before = _pose_at(arm, 20, bones)
    assert abs(pb.rotation_euler.z + 0.5) < 1e-6

    assert bpy.ops.couch.bake() == {"FINISHED"}
    take = arm.animation_data.action
    assert pb.rotation_mode == "XYZ" and arm.pose.bones["R_Elbow"].rotation_mode == "AXIS_ANGLE"
    paths = {f.data_path for f in take.layers[0].strips[0].channelbags[0].fcurves}
    assert 'pose.bones["L_Shoulder"].rotation_euler' in paths
    assert 'pose.bones["R_Elbow"].rotation_axis_angle' in paths
    assert 'pose.bones["L_Elbow"].rotation_quaternion' in paths
    assert prior in takes_for(arm) and prior.use_fake_user

    assert bpy.ops.couch.use_take(action=prior.name) == {"FINISHED"}
    np.testing.assert_allclose(_pose_at(arm, 20, bones), before, atol=1e-6)
    assert abs(pb.rotation_euler.z + 0.5) < 1e-6


def test_mapping_list_collection_poll_and_short_bake_warning(addon: Any) -> None:
    from couch_addon.blender import operators as ops
    from tests.couch_addon.blender.test_addon import _draw_all
    from tests.couch_addon.blender.test_addon_errors import _call
    from tests.couch_addon.blender.test_humanoid_rigs import humanoid_rig
    from tests.couch_addon.core.test_retarget_map import MIXAMO

    s = addon
    ready_scene(s, seconds=1.5)
    arm = humanoid_rig(MIXAMO, a_pose=True, name="Studio")
    s.armature = arm
    assert bpy.ops.couch.auto_map() == {"FINISHED"}
    rows = {it.joint: it.bone for it in s.bone_map}
    assert len(rows) == 24 and rows["L_Hip"] == "mixamorig:LeftUpLeg" and rows["L_Hand"] == "mixamorig:LeftHandMiddle1"
    assert s.bone_map_rig == "Studio" and "bone" in _draw_all()["props"]
    next(it for it in s.bone_map if it.joint == "L_Knee").bone = "mixamorig:Nope"
    with pytest.raises(RuntimeError, match=r"no bones mixamorig:Nope \(for L_Knee\)"):
        bpy.ops.couch.bake()
    next(it for it in s.bone_map if it.joint == "L_Knee").bone = "mixamorig:LeftLeg"
    result, reports = _call(ops.COUCH_OT_bake)
    assert result == {"FINISHED"}
    warnings = [text for kind, text in reports if kind == {"WARNING"}]
    assert len(warnings) == 1 and "too short to sit down" in warnings[0], reports
    need = int(warnings[0].split("set Duration to ")[1].split(" s")[0])
    assert 3 <= need <= 20, warnings
    coll = bpy.data.collections["COUCH"]
    assert {"COUCH_start", "COUCH_contact_L", "COUCH_contact_R"} <= {o.name for o in coll.objects}
    assert "COUCH_start" not in bpy.context.scene.collection.objects      # not in the scene root
    s.seconds = float(need)
    result, reports = _call(ops.COUCH_OT_bake)
    assert result == {"FINISHED"} and not [t for k, t in reports if k == {"WARNING"}], reports

    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        for op in ops.classes:
            module, name = op.bl_idname.split(".")
            assert not getattr(getattr(bpy.ops, module), name).poll(), op.bl_idname
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    assert all(getattr(bpy.ops.couch, op.bl_idname.split(".")[1]).poll() for op in ops.classes)
