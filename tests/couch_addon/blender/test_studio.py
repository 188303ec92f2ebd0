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
