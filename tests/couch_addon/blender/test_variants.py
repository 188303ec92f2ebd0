"""Bake variants in the real bpy module: one press makes N takes (named, kept, switchable) and a
contact sheet image to choose from, with a tiny model trained for this code's feature layout."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from tests.couch_addon.blender.test_studio import ready_scene  # noqa: E402


def _pose_at(arm: Any, frame: int, bones: tuple[str, ...]) -> np.ndarray:
    bpy.context.scene.frame_set(frame)
    return np.array([np.array(arm.matrix_world @ arm.pose.bones[b].head) for b in bones])


def test_bake_variants_makes_three_takes_and_a_contact_sheet(addon: Any, tiny_model_file: Path, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    from couch_addon.blender import models_cache
    from couch_addon.blender.bake import takes_for

    monkeypatch.setattr(models_cache, "DEFAULT_WEIGHTS", tiny_model_file)
    s = addon
    ready_scene(s, seconds=3.0)
    s.variant_spread = 0.4
    s.variant_sheet_path = str(tmp_path / "sheet.png")
    assert bpy.ops.couch.bake_variants(count=3) == {"FINISHED"}
    arm = s.armature
    names = [a.name for a in takes_for(arm)]
    assert names == ["COUCH_Chair_0_v0", "COUCH_Chair_0_v1", "COUCH_Chair_0_v2"]
    assert all(bpy.data.actions[n].use_fake_user for n in names)
    assert arm.animation_data.action.name == names[0]              # the first take plays
    assert "variant 1" in bpy.data.actions[names[1]]["couch_take_info"]
    poses = {}
    for n in names:
        assert bpy.ops.couch.use_take(action=n) == {"FINISHED"}
        assert arm.animation_data.action.name == n
        poses[n] = _pose_at(arm, 60, ("Pelvis", "L_Hand", "R_Hand"))
    for a, b in ((0, 1), (1, 2), (0, 2)):                          # three different motions
        assert np.abs(poses[names[a]] - poses[names[b]]).max() > 0.05, (a, b)
    image = bpy.data.images.get("COUCH_variants")
    assert image is not None and tuple(image.size) == (512, 512)   # 2 x 2 cells of 256 px
    sheet = tmp_path / "sheet.png"
    assert sheet.is_file() and sheet.stat().st_size > 2000
    assert bpy.data.actions[names[0]]["couch_sheet"] == image.name
    px = np.empty(512 * 512 * 4, np.float32)
    image.pixels.foreach_get(px)
    px = px.reshape(512, 512, 4)
    assert ((px[..., 2] > 0.5) & (px[..., 0] < 0.2)).sum() > 200   # stick figures drawn
    # Pressing again with 2 keeps the first three takes and adds two more; the sheet is replaced.
    s.seed = 1
    assert bpy.ops.couch.bake_variants(count=2) == {"FINISHED"}
    assert len(takes_for(arm)) == 5 and tuple(bpy.data.images["COUCH_variants"].size) == (512, 256)
