"""Bone mapping presets in the real bpy module: saved as JSON in the user presets folder (under
BLENDER_USER_RESOURCES), loaded back onto the same rig and onto a variant whose bones differ."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

bpy = pytest.importorskip("bpy")

from couch_addon.blender import operators as ops  # noqa: E402
from tests.couch_addon.blender.test_addon import _draw_all, _Layout  # noqa: E402
from tests.couch_addon.blender.test_addon_errors import _call  # noqa: E402
from tests.couch_addon.blender.test_humanoid_rigs import humanoid_rig  # noqa: E402
from tests.couch_addon.core.test_retarget_map import MIXAMO  # noqa: E402


def _rows(s: Any) -> dict[str, str]:
    return {it.joint: it.bone for it in s.bone_map}


def test_preset_round_trip(addon: Any, tmp_path: Path) -> None:
    from couch_addon.blender.bone_map_presets import preset_dir, preset_names
    from couch_addon.blender.panels import COUCH_MT_bone_map_presets

    s = addon
    assert str(preset_dir()).startswith(str(tmp_path / "blender_user"))     # BLENDER_USER_RESOURCES is honoured
    arm = humanoid_rig(MIXAMO, name="Studio")
    s.armature = arm
    assert bpy.ops.couch.auto_map() == {"FINISHED"}
    next(it for it in s.bone_map if it.joint == "L_Hand").bone = "mixamorig:LeftHand"   # an edit the preset keeps
    next(it for it in s.bone_map if it.joint == "Spine2").bone = ""
    saved = _rows(s)
    s.bone_map_preset = "studio rig/v2"                # a slash is no path: cleaned to a file name
    result, reports = _call(ops.COUCH_OT_save_bone_map_preset, name="")
    assert result == {"FINISHED"}, reports
    assert preset_names() == ["studio rig_v2"] and s.bone_map_preset == "studio rig_v2"
    data = json.loads((preset_dir() / "studio rig_v2.json").read_text())
    assert data["format"] == "couch-bone-map" and data["joints"] == saved

    s.bone_map.clear()
    assert bpy.ops.couch.load_bone_map_preset(name="studio rig_v2") == {"FINISHED"}
    assert _rows(s) == saved and s.bone_map_rig == "Studio"

    # A variant of the rig with one bone renamed: the preset's other bones, the automatic guess there.
    other = humanoid_rig(MIXAMO, name="Variant")
    bpy.context.view_layer.objects.active = other
    bpy.ops.object.mode_set(mode="EDIT")
    other.data.edit_bones["mixamorig:LeftHand"].name = "mixamorig:Left_Hand"
    bpy.ops.object.mode_set(mode="OBJECT")
    s.armature = other
    result, reports = _call(ops.COUCH_OT_load_bone_map_preset, name="studio rig_v2")
    assert result == {"FINISHED"}
    assert [k for k, _ in reports] == [{"WARNING"}] and "L_Wrist, L_Hand" in reports[0][1], reports
    rows = _rows(s)
    assert s.bone_map_rig == "Variant" and rows["L_Wrist"] == "mixamorig:Left_Hand" and rows["Spine2"] == ""
    assert rows["L_Hand"] == "mixamorig:LeftHandMiddle1"      # the automatic palm
    assert {j: b for j, b in rows.items() if j not in ("L_Wrist", "L_Hand")} == {
        j: b for j, b in saved.items() if j not in ("L_Wrist", "L_Hand")}

    # The panel offers the presets; a missing one is an error that names the saved ones.
    log = _draw_all()
    assert "COUCH_MT_bone_map_presets" in log["menus"] and "couch.save_bone_map_preset" in log["ops"]
    menu_log: dict[str, list[str]] = {"props": [], "ops": [], "labels": [], "lists": []}
    COUCH_MT_bone_map_presets.draw(type("M", (), {"layout": _Layout(menu_log)})(), bpy.context)
    assert menu_log["ops"] == ["couch.load_bone_map_preset"]
    result, reports = _call(ops.COUCH_OT_load_bone_map_preset, name="nope")
    assert result == {"CANCELLED"} and "studio rig_v2" in reports[0][1], reports


def test_preset_delete(addon: Any) -> None:
    """Delete preset removes the file from the presets folder and the menu, clears the name field
    when it named that preset, and refuses a preset that is not there (naming the saved ones)."""
    from couch_addon.blender.bone_map_presets import preset_dir, preset_names, save_preset

    s = addon
    s.armature = humanoid_rig(MIXAMO, name="Studio")
    save_preset("keep me", {"Pelvis": "mixamorig:Hips"})
    save_preset("old rig", {"Pelvis": "mixamorig:Hips"})
    s.bone_map_preset = "old rig"
    log = _draw_all()
    assert "couch.delete_bone_map_preset" in log["ops"]
    result, reports = _call(ops.COUCH_OT_delete_bone_map_preset, name="")     # the name field's preset
    assert result == {"FINISHED"} and "Deleted bone mapping preset 'old rig'" in reports[0][1], reports
    assert preset_names() == ["keep me"] and not (preset_dir() / "old rig.json").exists()
    assert s.bone_map_preset == ""
    s.bone_map_preset = "keep me"
    result, reports = _call(ops.COUCH_OT_delete_bone_map_preset, name="old rig")
    assert result == {"CANCELLED"} and [k for k, _ in reports] == [{"ERROR"}], reports
    assert "No bone mapping preset 'old rig' to delete" in reports[0][1] and "keep me" in reports[0][1]
    assert bpy.ops.couch.delete_bone_map_preset("INVOKE_DEFAULT") == {"FINISHED"}    # no window: no question
    assert preset_names() == [] and s.bone_map_preset == ""
    result, reports = _call(ops.COUCH_OT_delete_bone_map_preset, name="")
    assert result == {"CANCELLED"} and "none saved yet" in reports[0][1], reports
