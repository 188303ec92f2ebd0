"""The armature and the bake in the real bpy module: Blender's evaluated bones equal numpy FK."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from couch_addon.blender.bake import bake_action  # noqa: E402
from couch_addon.blender.rig import create_smpl_armature  # noqa: E402
from couch_addon.core.skeleton import JOINT_NAMES, make_body  # noqa: E402
from model_export.data.synth.sequence import generate  # noqa: E402


@pytest.fixture(autouse=True)
def empty_scene(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("BLENDER_USER_RESOURCES", str(tmp_path / "blender_user"))
    bpy.ops.wm.read_homefile(use_empty=True)


def _evaluated_heads(arm: bpy.types.Object, frame: int) -> np.ndarray:
    bpy.context.scene.frame_set(frame)
    return np.array([arm.matrix_world @ arm.pose.bones[n].head for n in JOINT_NAMES])


@pytest.mark.parametrize("placed", [False, True])
def test_baked_bones_follow_numpy_fk(placed: bool) -> None:
    seq = generate(5, 1)
    body = make_body(float(seq["subject_height"]))
    body = type(body)(seq["rest_offsets"].astype(np.float64), body.height)
    arm = create_smpl_armature(body)
    joints = seq["joints"].astype(np.float64)
    if placed:  # an armature object moved and turned in the scene: keys are in its space
        arm.location = (1.5, -2.0, 0.3)
        arm.rotation_euler = (0.0, 0.0, math.radians(40))
        bpy.context.view_layer.update()
    t0 = time.perf_counter()
    action = bake_action(arm, seq["local_rot"], seq["root_pos"], frame_start=10)
    assert time.perf_counter() - t0 < 5.0
    assert action.name.startswith("COUCH_bake")
    assert bpy.context.scene.frame_end >= 10 + len(joints) - 1
    for f in (0, len(joints) // 3, len(joints) // 2, len(joints) - 1):
        heads = _evaluated_heads(arm, 10 + f)
        err = np.linalg.norm(heads - joints[f], axis=-1)
        assert err.max() < 1e-3, (f, JOINT_NAMES[int(err.argmax())], err.max())


def test_rest_pose_matches_the_body_and_bake_never_overwrites() -> None:
    body = make_body(1.66)
    arm = create_smpl_armature(body)
    rest = np.array([arm.data.bones[n].head_local for n in JOINT_NAMES])
    np.testing.assert_allclose(rest, body.rest_joints, atol=1e-5)
    for n, bone in arm.data.bones.items():
        parent = JOINT_NAMES[int(__import__("couch_addon.core.skeleton", fromlist=["PARENTS"]).PARENTS[
            JOINT_NAMES.index(n)])] if n != "Pelvis" else None
        assert (bone.parent.name if bone.parent else None) == parent
    seq = generate(2, 1)
    first = bake_action(arm, seq["local_rot"], seq["root_pos"])
    keys_before = [tuple(k.co) for k in first.layers[0].strips[0].channelbags[0].fcurves[0].keyframe_points[:5]]
    second = bake_action(arm, seq["local_rot"][::-1].copy(), seq["root_pos"][::-1].copy())
    assert second != first and second.name != first.name
    keys_after = [tuple(k.co) for k in first.layers[0].strips[0].channelbags[0].fcurves[0].keyframe_points[:5]]
    assert keys_before == keys_after
    assert arm.animation_data.action == second
