"""Blender's own BVH importer opens our export as it is, and its bones follow our FK."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from model_export.data.synth.sequence import generate
from model_export.data.to_bvh import sequence_to_bvh


def test_blender_imports_exported_bvh(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("BLENDER_USER_RESOURCES", str(tmp_path / "blender_user"))
    bpy = pytest.importorskip("bpy")
    from model_export.data.capture_format import save_sequence

    seq = generate(3, 7)
    save_sequence(tmp_path / "seq.npz", seq)
    bvh = tmp_path / "seq.bvh"
    sequence_to_bvh(tmp_path / "seq.npz", bvh)
    bpy.ops.wm.read_homefile(use_empty=True)
    # Default importer settings: Y up in the file becomes Blender's Z up, 1 unit = 1 m.
    assert bpy.ops.import_anim.bvh(filepath=str(bvh)) == {"FINISHED"}
    arm = next(o for o in bpy.context.scene.objects if o.type == "ARMATURE")
    scene = bpy.context.scene
    joints = seq["joints"]
    frames = [0, len(joints) // 3, len(joints) // 2, len(joints) - 1]
    names = ["Pelvis", "L_Knee", "R_Ankle", "Head", "L_Wrist", "R_Hand"]
    from couch_addon.core.skeleton import JOINT_INDEX

    for f in frames:
        scene.frame_set(scene.frame_start + f)
        for name in names:
            head = np.array(arm.matrix_world @ arm.pose.bones[name].head)
            np.testing.assert_allclose(head, joints[f, JOINT_INDEX[name]], atol=2e-3, err_msg=f"{name} frame {f}")
    assert os.path.exists(bvh)
