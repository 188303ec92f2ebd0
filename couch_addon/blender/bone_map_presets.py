"""Bone mapping presets: a studio maps its rig's bones once and reuses the mapping on every
character built on that rig, and shares it as a file.

A preset is a JSON file `<name>.json` in Blender's user preset folder, `presets/couch/bone_maps`
under the user scripts folder (`bpy.utils.user_resource("SCRIPTS")`, which follows
`BLENDER_USER_RESOURCES` / `BLENDER_USER_SCRIPTS`), holding {"format": "couch-bone-map",
"version": 1, "joints": {SMPL joint: bone name}}. Loading a preset onto a rig keeps the preset's
bone for each joint the rig has, and the automatic guess for the others (reported), so a preset
made on one character still helps on a variant whose bones differ a little. Delete preset removes
the file (not undoable: from the panel it asks first).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import bpy

from ..core.skeleton import JOINT_NAMES

PRESET_SUBDIR = "presets/couch/bone_maps"
FORMAT = "couch-bone-map"


class PresetError(ValueError):
    """A preset that cannot be saved or read; the message says why."""


def preset_dir(create: bool = False) -> Path:
    """The folder bone mapping presets live in (made when `create`)."""
    return Path(bpy.utils.user_resource("SCRIPTS", path=PRESET_SUBDIR, create=create))


def clean_name(name: str) -> str:
    """A preset name fit for a file name: letters, digits, spaces, `-`, `_`, `.`; raises on an empty one."""
    cleaned = re.sub(r"[^\w\-. ]", "_", name).strip(" .")
    if not cleaned:
        raise PresetError("A preset needs a name: type one next to Save preset.")
    return cleaned


def preset_names() -> list[str]:
    """The saved presets' names, sorted."""
    folder = preset_dir()
    return sorted(p.stem for p in folder.glob("*.json")) if folder.is_dir() else []


def save_preset(name: str, mapping: dict[str, str]) -> Path:
    """Write `mapping` (SMPL joint -> bone, "" for none) as preset `name`; returns its path."""
    path = preset_dir(create=True) / f"{clean_name(name)}.json"
    joints = {j: str(mapping.get(j, "")) for j in JOINT_NAMES}
    path.write_text(json.dumps({"format": FORMAT, "version": 1, "joints": joints}, indent=1), encoding="utf-8")
    return path


def load_preset(name: str) -> dict[str, str]:
    """The mapping (SMPL joint -> bone) of preset `name`; raises PresetError when missing or malformed."""
    path = preset_dir() / f"{clean_name(name)}.json"
    if not path.is_file():
        have = ", ".join(preset_names()) or "none saved yet"
        raise PresetError(f"No bone mapping preset '{name}' in {path.parent} (presets: {have}).")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise PresetError(f"Bone mapping preset {path} cannot be read: {e}") from e
    joints = data.get("joints") if isinstance(data, dict) and data.get("format") == FORMAT else None
    if not isinstance(joints, dict):
        raise PresetError(f"{path} is not a COUCH bone mapping preset.")
    return {j: str(joints.get(j, "") or "") for j in JOINT_NAMES}


def delete_preset(name: str) -> Path:
    """Remove preset `name`'s file; returns its path. Raises PresetError when there is no such preset."""
    path = preset_dir() / f"{clean_name(name)}.json"
    if not path.is_file():
        have = ", ".join(preset_names()) or "none saved yet"
        raise PresetError(f"No bone mapping preset '{name}' to delete in {path.parent} (presets: {have}).")
    try:
        path.unlink()
    except OSError as e:
        raise PresetError(f"Bone mapping preset {path} cannot be deleted: {e}") from e
    return path


def apply_preset(preset: dict[str, str], bones: set[str], auto: dict[str, str]) -> tuple[dict[str, str], list[str]]:
    """The preset's mapping on a rig with `bones`: its bone where the rig has it, else the automatic
    guess `auto`; with the joints whose preset bone the rig lacks."""
    out, absent = {}, []
    for j in JOINT_NAMES:
        bone = preset.get(j, "")
        if bone and bone not in bones:
            absent.append(j)
            bone = auto.get(j, "")
        out[j] = bone
    return out, absent
