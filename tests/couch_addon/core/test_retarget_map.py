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


# The bones of Rigify's basic human metarig (Blender 5.0), as (name, parent).
METARIG = [("spine", None)] + [(f"spine.{k:03d}", "spine" if k == 1 else f"spine.{k - 1:03d}") for k in range(1, 7)] + [
    b for s in "LR" for b in (
        (f"shoulder.{s}", "spine.003"), (f"upper_arm.{s}", f"shoulder.{s}"), (f"forearm.{s}", f"upper_arm.{s}"),
        (f"hand.{s}", f"forearm.{s}"), (f"f_middle.01.{s}", f"hand.{s}"), (f"breast.{s}", "spine.003"),
        (f"pelvis.{s}", "spine"), (f"thigh.{s}", "spine"), (f"shin.{s}", f"thigh.{s}"), (f"foot.{s}", f"shin.{s}"),
        (f"toe.{s}", f"foot.{s}"), (f"heel.02.{s}", f"foot.{s}"))]
METARIG_WANT = {"Pelvis": "spine", "Spine1": "spine.001", "Spine2": "spine.002", "Spine3": "spine.003",
                "Neck": "spine.004", "Head": "spine.006",
                **{f"{s}_{j}": f"{b}.{s}" for s in "LR" for j, b in (
                    ("Hip", "thigh"), ("Knee", "shin"), ("Ankle", "foot"), ("Foot", "toe"), ("Collar", "shoulder"),
                    ("Shoulder", "upper_arm"), ("Elbow", "forearm"), ("Wrist", "hand"))}}


def _joints(m: object) -> dict[str, str | None]:
    return {j: n for j, n in zip(JOINT_NAMES, m.joints, strict=True) if not j.endswith("_Hand")}  # type: ignore[attr-defined]


def test_rigify_metarig_maps_its_numbered_spine_to_neck_and_head() -> None:
    m = map_bones(METARIG)
    assert m.kind == "rigify_metarig"
    assert _joints(m) == METARIG_WANT
    assert m.palms == ("f_middle.01.L", "f_middle.01.R") and m.controls == []
    assert check_hierarchy(m.joints, dict(METARIG)) == []


def _generated_rigify() -> list[tuple[str, str | None]]:
    """A generated Rigify rig's bones as Rigify 5.0 parents them: the spine's ORG bones hang off tweak
    controls, the limbs' off each other, DEF bones off ORG ones, and the FK controls."""
    bones: list[tuple[str, str | None]] = [("root", None), ("MCH-torso.parent", None), ("torso", "MCH-torso.parent"),
                                           ("hips", "torso"), ("chest", "torso"), ("MCH-spine.001", "torso"),
                                           ("spine_fk.001", "MCH-spine.001"), ("MCH-spine", "spine_fk.001"),
                                           ("spine_fk", "MCH-spine"), ("tweak_spine", "spine_fk"),
                                           ("ORG-spine", "tweak_spine"), ("tweak_spine.001", "spine_fk"),
                                           ("ORG-spine.001", "tweak_spine.001"), ("MCH-pivot", "torso"),
                                           ("tweak_spine.002", "MCH-pivot"), ("ORG-spine.002", "tweak_spine.002"),
                                           ("spine_fk.003", "torso"), ("tweak_spine.003", "spine_fk.003"),
                                           ("ORG-spine.003", "tweak_spine.003"), ("ORG-spine.004", "spine_fk.003"),
                                           ("ORG-spine.005", "ORG-spine.004"), ("ORG-spine.006", "ORG-spine.005"),
                                           ("neck", "spine_fk.003"), ("head", "neck")]
    bones += [("DEF-" + n, "root" if p is None else "DEF-" + p) for n, p in METARIG[:4]]
    for s in "LR":
        org = [(n, p) for n, p in METARIG[7:] if n.endswith(s)]
        bones += [("ORG-" + n, ("DEF-" if n.startswith("f_middle") else "ORG-") + p) for n, p in org]
        bones += [("DEF-" + n, "ORG-" + p) for n, p in org]
        bones += [(f"DEF-thigh.{s}.001", f"DEF-thigh.{s}"), (f"shoulder.{s}", "ORG-spine.003"),
                  (f"upper_arm_parent.{s}", f"ORG-shoulder.{s}"), (f"MCH-upper_arm_parent.{s}", f"ORG-shoulder.{s}"),
                  (f"upper_arm_fk.{s}", f"MCH-upper_arm_parent.{s}"), (f"forearm_fk.{s}", f"upper_arm_fk.{s}"),
                  (f"MCH-hand_fk.{s}", f"forearm_fk.{s}"), (f"hand_fk.{s}", f"MCH-hand_fk.{s}"),
                  (f"thigh_parent.{s}", "ORG-spine"), (f"MCH-thigh_parent.{s}", "ORG-spine"),
                  (f"thigh_fk.{s}", f"MCH-thigh_parent.{s}"), (f"shin_fk.{s}", f"thigh_fk.{s}"),
                  (f"MCH-foot_fk.{s}", f"shin_fk.{s}"), (f"foot_fk.{s}", f"MCH-foot_fk.{s}"),
                  (f"MCH-toe_fk.{s}", f"foot_fk.{s}"), (f"toe_fk.{s}", f"MCH-toe_fk.{s}"),
                  (f"MCH-hand_ik.parent.{s}", "root"), (f"hand_ik.{s}", f"MCH-hand_ik.parent.{s}"),
                  (f"MCH-foot_ik.parent.{s}", "root"), (f"foot_ik.{s}", f"MCH-foot_ik.parent.{s}"),
                  (f"toe_ik.{s}", f"foot_ik.{s}"), (f"upper_arm_ik_target.{s}", "root"),
                  (f"thigh_ik_target.{s}", "root")]
    return bones


def test_generated_rigify_rig_maps_org_bones_and_names_its_fk_controls() -> None:
    from couch_addon.core.retarget_map import is_rigify_rig

    bones = _generated_rigify()
    assert is_rigify_rig([n for n, _ in bones]) and not is_rigify_rig([n for n, _ in METARIG])
    m = map_bones(bones)
    assert m.kind == "rigify"
    assert _joints(m) == {j: "ORG-" + n for j, n in METARIG_WANT.items()}
    assert m.palms == ("ORG-f_middle.01.L", "ORG-f_middle.01.R")
    controls = dict(zip(JOINT_NAMES, m.controls, strict=True))
    assert controls["Pelvis"] == "spine_fk" and controls["Spine2"] == "torso" and controls["Spine1"] == "spine_fk.001"
    assert controls["L_Shoulder"] == "upper_arm_fk.L" and controls["R_Knee"] == "shin_fk.R"
    assert controls["L_Collar"] == "shoulder.L" and controls["Neck"] == "neck" and controls["Head"] == "head"
    assert controls["L_Hand"] is None
    assert sorted(m.switches) == sorted((f"{b}.{s}", p, 1.0) for s in "LR" for b in ("upper_arm_parent", "thigh_parent")
                                        for p in ("IK_FK", "pole_vector"))
    ik = {j: c for j, c in zip(JOINT_NAMES, m.ik_controls, strict=True) if c}
    assert ik == {f"{s}_{j}": f"{c}.{s}" for s in "LR" for j, c in (("Wrist", "hand_ik"), ("Ankle", "foot_ik"),
                                                                      ("Foot", "toe_ik"))}
    poles = {j: c for j, c in zip(JOINT_NAMES, m.poles, strict=True) if c}
    assert poles == {"L_Elbow": "upper_arm_ik_target.L", "R_Elbow": "upper_arm_ik_target.R",
                     "L_Knee": "thigh_ik_target.L", "R_Knee": "thigh_ik_target.R"}


AUTO_RIG_PRO = named({"hip": "thigh.{s}", "knee": "leg.{s}", "ankle": "foot.{s}", "toe": "toes_01.{s}",
                      "collar": "shoulder.{s}", "arm": "arm.{s}", "elbow": "forearm.{s}", "wrist": "hand.{s}",
                      "palm": "middle1.{s}"},
                     {"L": "l", "R": "r"},
                     {"pelvis": "root.x", "spine1": "spine_01.x", "spine2": "spine_02.x", "spine3": "spine_03.x",
                      "neck": "neck.x", "head": "head.x"})


def test_auto_rig_pro_names_and_fk_controls() -> None:
    controls = tuple((c, None) for c in ("c_root_master.x", "c_spine_01.x", "c_neck.x", "c_head.x")) + tuple(
        (f"{c}.{s}", None) for s in "lr" for c in ("c_arm_fk", "c_forearm_fk", "c_hand_fk", "c_thigh_fk", "c_leg_fk",
                                                    "c_foot_fk", "c_hand_ik", "c_foot_ik", "c_shoulder"))
    bones = humanoid(AUTO_RIG_PRO, extra=controls)
    m = map_bones(bones)
    assert m.kind == "autorigpro"
    for j, joint in enumerate(JOINT_NAMES):
        want = None if joint.endswith("_Hand") else AUTO_RIG_PRO[ROLE_OF[joint]]
        assert m.joints[j] == want, (joint, m.joints[j], want)
    assert m.palms == ("middle1.l", "middle1.r")
    c = dict(zip(JOINT_NAMES, m.controls, strict=True))
    assert (c["Pelvis"], c["L_Shoulder"], c["R_Knee"], c["L_Collar"], c["Spine2"]) == (
        "c_root_master.x", "c_arm_fk.l", "c_leg_fk.r", "c_shoulder.l", None)   # no c_spine_02.x in this rig
    assert ("c_hand_ik.l", "ik_fk_switch", 1.0) in m.switches and len(m.switches) == 4
    plain = map_bones(humanoid(AUTO_RIG_PRO))          # deform bones only (an export): mapped, no controls
    assert plain.kind == "autorigpro" and plain.controls == [] and plain.joints == m.joints
