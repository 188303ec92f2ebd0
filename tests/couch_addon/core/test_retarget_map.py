"""Automatic bone mapping by names and hierarchy, without bpy."""

from __future__ import annotations

import pytest

from couch_addon.core.retarget_map import check_hierarchy, map_bones, split_side
from couch_addon.core.skeleton import JOINT_INDEX, JOINT_NAMES


def humanoid(n: dict[str, str], extra: tuple[tuple[str, str | None], ...] = (), spine: tuple[str, ...] = ()
             ) -> list[tuple[str, str | None]]:
    """Bones (name, parent) of a humanoid named by `n` (role -> name) with a spine chain."""
    spine = spine or (n["spine1"], n["spine2"], n["spine3"])
    bones = [(n["pelvis"], n.get("root"))] + ([(n["root"], None)] if "root" in n else [])
    prev = n["pelvis"]
    for s in spine:
        bones.append((s, prev))
        prev = s
    bones += [(n["neck"], prev), (n["head"], n["neck"])]
    for side in "LR":
        g = {k[2:]: v for k, v in n.items() if k.startswith(side + "_")}
        bones += [(g["hip"], n["pelvis"]), (g["knee"], g["hip"]), (g["ankle"], g["knee"]), (g["toe"], g["ankle"]),
                  (g["collar"], prev), (g["arm"], g["collar"]), (g["elbow"], g["arm"]), (g["wrist"], g["elbow"]),
                  (g["palm"], g["wrist"])]
    return bones + list(extra)


def named(fmt: dict[str, str], side: dict[str, str], trunk: dict[str, str]) -> dict[str, str]:
    out = dict(trunk)
    for s, tag in side.items():
        for role, name in fmt.items():
            out[f"{s}_{role}"] = name.format(s=tag)
    return out


MIXAMO = named({"hip": "mixamorig:{s}UpLeg", "knee": "mixamorig:{s}Leg", "ankle": "mixamorig:{s}Foot",
                "toe": "mixamorig:{s}ToeBase", "collar": "mixamorig:{s}Shoulder", "arm": "mixamorig:{s}Arm",
                "elbow": "mixamorig:{s}ForeArm", "wrist": "mixamorig:{s}Hand", "palm": "mixamorig:{s}HandMiddle1"},
               {"L": "Left", "R": "Right"},
               {"pelvis": "mixamorig:Hips", "spine1": "mixamorig:Spine", "spine2": "mixamorig:Spine1",
                "spine3": "mixamorig:Spine2", "neck": "mixamorig:Neck", "head": "mixamorig:Head"})
UNREAL = named({"hip": "thigh_{s}", "knee": "calf_{s}", "ankle": "foot_{s}", "toe": "ball_{s}",
                "collar": "clavicle_{s}", "arm": "upperarm_{s}", "elbow": "lowerarm_{s}", "wrist": "hand_{s}",
                "palm": "middle_01_{s}"},
               {"L": "l", "R": "r"},
               {"root": "root", "pelvis": "pelvis", "spine1": "spine_01", "spine2": "spine_02", "spine3": "spine_03",
                "neck": "neck_01", "head": "head"})
DOT_LR = named({"hip": "thigh.{s}", "knee": "shin.{s}", "ankle": "foot.{s}", "toe": "toe.{s}", "collar": "shoulder.{s}",
                "arm": "upper_arm.{s}", "elbow": "forearm.{s}", "wrist": "hand.{s}", "palm": "f_middle.01.{s}"},
               {"L": "L", "R": "R"},
               {"pelvis": "hips", "spine1": "spine", "spine2": "spine.001", "spine3": "chest", "neck": "neck",
                "head": "head"})
LEFT_RIGHT = named({"hip": "{s}Thigh", "knee": "{s}Calf", "ankle": "{s}Foot", "toe": "{s}Toe", "collar": "{s}Clavicle",
                    "arm": "{s}UpperArm", "elbow": "{s}LowerArm", "wrist": "{s}Hand", "palm": "{s}MiddleFinger1"},
                   {"L": "Left", "R": "Right"},
                   {"pelvis": "Pelvis", "spine1": "Waist", "spine2": "Spine", "spine3": "Chest", "neck": "Neck",
                    "head": "Head"})
SMPL = named({"hip": "{s}_Hip", "knee": "{s}_Knee", "ankle": "{s}_Ankle", "toe": "{s}_Foot", "collar": "{s}_Collar",
              "arm": "{s}_Shoulder", "elbow": "{s}_Elbow", "wrist": "{s}_Wrist", "palm": "{s}_Hand"},
             {"L": "L", "R": "R"},
             {"pelvis": "Pelvis", "spine1": "Spine1", "spine2": "Spine2", "spine3": "Spine3", "neck": "Neck",
              "head": "Head"})
RIGIFY_DEF = named({"hip": "DEF-thigh.{s}", "knee": "DEF-shin.{s}", "ankle": "DEF-foot.{s}", "toe": "DEF-toe.{s}",
                    "collar": "DEF-shoulder.{s}", "arm": "DEF-upper_arm.{s}", "elbow": "DEF-forearm.{s}",
                    "wrist": "DEF-hand.{s}", "palm": "DEF-f_middle.01.{s}"},
                   {"L": "L", "R": "R"},
                   {"pelvis": "DEF-spine", "spine1": "DEF-spine.001", "spine2": "DEF-spine.002",
                    "spine3": "DEF-spine.003", "neck": "DEF-neck", "head": "DEF-head"})

ROLE_OF = {"Pelvis": "pelvis", "Spine1": "spine1", "Spine2": "spine2", "Spine3": "spine3", "Neck": "neck",
           "Head": "head",
           **{f"{s}_{j}": f"{s}_{r}" for s in "LR" for j, r in (("Hip", "hip"), ("Knee", "knee"), ("Ankle", "ankle"),
              ("Foot", "toe"), ("Collar", "collar"), ("Shoulder", "arm"), ("Elbow", "elbow"), ("Wrist", "wrist"))}}


@pytest.mark.parametrize(("names", "kind"), [(MIXAMO, "mixamo"), (UNREAL, "unreal"), (DOT_LR, "generic"),
                                             (LEFT_RIGHT, "generic"), (SMPL, "generic"), (RIGIFY_DEF, "rigify")])
def test_every_kind_maps_every_joint(names: dict[str, str], kind: str) -> None:
    twist = ((names["L_arm"] + ".001", names["L_arm"]), ("MCH-" + names["L_wrist"], None), ("IK_foot_target", None))
    bones = humanoid(names, extra=twist)
    m = map_bones(bones)
    assert m.kind == kind
    for j, joint in enumerate(JOINT_NAMES):
        want = None if joint.endswith("_Hand") else names[ROLE_OF[joint]]
        assert m.joints[j] == want, (joint, m.joints[j], want)
    assert m.palms == (names["L_palm"], names["R_palm"])
    assert m.missing() == []
    assert check_hierarchy(m.joints, dict(bones)) == []


def test_long_and_short_spines_are_mapped_by_the_hierarchy() -> None:
    ue5 = humanoid(UNREAL, spine=("spine_01", "spine_02", "spine_03", "spine_04", "spine_05"))
    m = map_bones(ue5)
    assert [m.joints[JOINT_INDEX[j]] for j in ("Spine1", "Spine2", "Spine3")] == ["spine_01", "spine_03", "spine_05"]
    assert check_hierarchy(m.joints, dict(ue5)) == []
    short = humanoid(DOT_LR, spine=("spine", "chest"))
    m = map_bones(short)
    assert [m.joints[JOINT_INDEX[j]] for j in ("Spine1", "Spine2", "Spine3")] == ["spine", None, "chest"]


def test_missing_bones_are_named_by_role_not_invented() -> None:
    bones = [(n, p) for n, p in humanoid(MIXAMO) if "Left" not in n or "Leg" not in n]   # no left thigh / shin
    m = map_bones(bones)
    missing = m.missing()
    assert missing == ["left thigh (L_Hip)", "left shin (L_Knee)"]
    assert not any("mixamorig:" in text for text in missing)


def test_side_parsing() -> None:
    assert split_side("LeftUpLeg") == ("L", "upleg")
    assert split_side("thigh_r") == ("R", "thigh")
    assert split_side("upper_arm.L") == ("L", "upperarm")
    assert split_side("R_Knee") == ("R", "knee")
    assert split_side("UpperArmRight") == ("R", "upperarm")
    assert split_side("spine_01") == (None, "spine01")
    assert split_side("Hips") == (None, "hips")
