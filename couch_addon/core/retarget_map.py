"""Which bone of a user's humanoid rig plays which SMPL joint, from bone names and the hierarchy.

Pure Python (no bpy, no numpy), so the name logic is tested on its own. Input: the rig's bones as
(name, parent name) pairs. Output: a `BoneMap` with a bone per SMPL joint (None where the rig has
none) and the bones whose heads are the palms (the middle finger's first bone; SMPL's `L_Hand` /
`R_Hand` joints are positions only on these rigs, never keyed).

Limbs are found by name. A name is split into a side and a base: the side from `Left`/`Right`
(`LeftUpLeg`), `L_`/`R_`, `left_`/`right_` prefixes or `.L`/`.R`, `_l`/`_r`, `-L`, ` L` suffixes;
a namespace (`mixamorig:`) and Rigify's `DEF-` are dropped (other Rigify prefixes, `ORG-`/`MCH-`/
`VIS-`, are helper bones and skipped). The base, lower case without separators, is looked up in a
synonym table (`upleg`/`thigh`/`upperleg`/`hip` -> hip, `leg`/`calf`/`shin`/`lowerleg` -> knee, ...).
Auto-Rig Pro's centre suffix `.x` (`spine_01.x`, `neck.x`) is dropped, and its controls (`c_` prefix)
are skipped like Rigify's helpers. Three words mean different joints in different conventions and are
settled by what else the rig has: `foot` is the ankle unless the side has an `ankle` bone (then it is
SMPL's toe joint), `hand` is the wrist unless there is a `wrist` bone (then it is the palm),
`shoulder` is the collar when the side has an upper-arm bone (`arm`, `upperarm`) and no `collar`/`clavicle`.

The trunk is found by the hierarchy, because spines are numbered every which way (Mixamo `Spine,
Spine1, Spine2`, Unreal `spine_01 .. spine_03` or `.. spine_05`, Rigify `spine.001 ..`): the pelvis
is the bone named hips/pelvis or else the nearest common ancestor of the two thighs, Spine3 the
common ancestor of the two collars (or upper arms), the neck the bone named neck or else the head's
parent, and Spine1 / Spine2 the first and middle bones of the chain between pelvis and Spine3. A
spine numbered on past the chest (a Rigify metarig's `spine.004 .. spine.006`) is the neck and the
head: the first and last bone of the chest's chain of children of the same name.

Rigs whose deform bones are driven by controls. A generated Rigify rig is mapped on its `ORG-` bones
(the metarig's bones, a clean chain; the `DEF-` bones follow them and have the same heads), their
hierarchy read as the metarig's (a numbered bone's parent is its predecessor). An animator keys its
FK controls, not these bones: `BoneMap.controls` names the control that carries each joint (the pelvis
`spine_fk`, the trunk `torso` at the Spine2 pivot, `spine_fk.001`, `spine_fk.003`, `neck`, `head`,
`shoulder.L`, `upper_arm_fk.L` ...) and `BoneMap.switches` the IK/FK properties to set to FK
(`IK_FK` = 1 on `upper_arm_parent.L` / `thigh_parent.L`). Auto-Rig Pro likewise: its FK controls
(`c_arm_fk.l`, `c_thigh_fk.l`, `c_root_master.x` ...) and `ik_fk_switch` = 1 on `c_hand_ik.l` /
`c_foot_ik.l`, where the rig has them; its IK controls (`c_hand_ik`, `c_foot_ik`, `c_toes_ik`) and
poles (`c_arms_pole`, `c_leg_pole`) get the IK snap as Rigify's do.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field

from .skeleton import JOINT_NAMES, NUM_NET_JOINTS, PARENTS

_SIDE_JOINTS = ("Hip", "Knee", "Ankle", "Foot", "Collar", "Shoulder", "Elbow", "Wrist")
_SYNONYMS: dict[str, tuple[str, ...]] = {
    "Hip": ("upleg", "thigh", "upperleg", "hip", "legupper", "femur"),
    "Knee": ("leg", "calf", "shin", "lowerleg", "knee", "leglower", "tibia"),
    "Ankle": ("ankle",),            # + "foot" when the side has no ankle bone
    "Foot": ("toebase", "toe", "toes", "ball", "toe01", "toes01"),   # + "foot" when it does
    "Collar": ("collar", "clavicle", "clav"),               # + "shoulder" when there is an upper arm
    "Shoulder": ("arm", "upperarm", "uparm", "armupper", "humerus"),   # + "shoulder" (SMPL-like names)
    "Elbow": ("forearm", "lowerarm", "elbow", "armlower"),
    "Wrist": ("wrist",),            # + "hand" when the side has no wrist bone
}
_PALM = ("handmiddle1", "middle01", "middle1", "fmiddle01", "middlefinger1", "middleproximal", "middle")
_PELVIS = ("hips", "pelvis", "hip", "root_hips")
_NECK = ("neck", "neck01", "neck1")
_HEAD = ("head",)
_SKIP_PREFIXES = ("ORG-", "MCH-", "VIS-", "WGT-", "CTRL-", "IK-", "ik_", "IK_", "c_")

# The FK control that carries each joint, by rig kind ({s}: the side as the rig writes it).
_RIGIFY_CONTROLS = {
    "Pelvis": "spine_fk", "Spine1": "spine_fk.001", "Spine2": "torso", "Spine3": "spine_fk.003", "Neck": "neck",
    "Head": "head", **{f"{s}_{j}": f"{c}.{s}" for s in "LR" for j, c in (
        ("Collar", "shoulder"), ("Shoulder", "upper_arm_fk"), ("Elbow", "forearm_fk"), ("Wrist", "hand_fk"),
        ("Hip", "thigh_fk"), ("Knee", "shin_fk"), ("Ankle", "foot_fk"), ("Foot", "toe_fk"))},
}
_RIGIFY_SWITCHES = tuple((f"{b}.{s}", "IK_FK", 1.0) for s in "LR" for b in ("upper_arm_parent", "thigh_parent"))
# The IK controls placed like the FK ones (an IK/FK switch then shows the same pose), the pole per
# limb's middle joint, and the switch that makes the IK chains follow their poles.
_RIGIFY_IK = {f"{s}_{j}": f"{c}.{s}" for s in "LR" for j, c in (("Wrist", "hand_ik"), ("Ankle", "foot_ik"),
                                                                   ("Foot", "toe_ik"))}
_RIGIFY_POLES = {f"{s}_{j}": f"{c}.{s}" for s in "LR" for j, c in (("Elbow", "upper_arm_ik_target"),
                                                                      ("Knee", "thigh_ik_target"))}
_RIGIFY_POLE_SWITCHES = tuple((f"{b}.{s}", "pole_vector", 1.0) for s in "LR" for b in ("upper_arm_parent",
                                                                                      "thigh_parent"))
_ARP_CONTROLS = {
    "Pelvis": "c_root_master.x", "Spine1": "c_spine_01.x", "Spine2": "c_spine_02.x", "Spine3": "c_spine_03.x",
    "Neck": "c_neck.x", "Head": "c_head.x", **{f"{s.upper()}_{j}": f"{c}.{s}" for s in "lr" for j, c in (
        ("Collar", "c_shoulder"), ("Shoulder", "c_arm_fk"), ("Elbow", "c_forearm_fk"), ("Wrist", "c_hand_fk"),
        ("Hip", "c_thigh_fk"), ("Knee", "c_leg_fk"), ("Ankle", "c_foot_fk"), ("Foot", "c_toes_fk"))},
}
_ARP_SWITCHES = tuple((f"{b}.{s}", "ik_fk_switch", 1.0) for s in "lr" for b in ("c_hand_ik", "c_foot_ik"))
# Auto-Rig Pro's IK controls and poles (`ik_fk_switch` 0 on `c_hand_ik` / `c_foot_ik` is IK).
_ARP_IK = {f"{s.upper()}_{j}": f"{c}.{s}" for s in "lr" for j, c in (("Wrist", "c_hand_ik"), ("Ankle", "c_foot_ik"),
                                                                      ("Foot", "c_toes_ik"))}
_ARP_POLES = {f"{s.upper()}_{j}": f"{c}.{s}" for s in "lr" for j, c in (("Elbow", "c_arms_pole"),
                                                                         ("Knee", "c_leg_pole"))}

# The user-facing name of each SMPL joint, for messages that never invent bone names.
JOINT_ROLES = {
    "Pelvis": "pelvis / hips", "L_Hip": "left thigh", "R_Hip": "right thigh", "Spine1": "lower spine",
    "L_Knee": "left shin", "R_Knee": "right shin", "Spine2": "middle spine", "L_Ankle": "left foot",
    "R_Ankle": "right foot", "Spine3": "chest", "L_Foot": "left toes", "R_Foot": "right toes",
    "Neck": "neck", "L_Collar": "left collar / clavicle", "R_Collar": "right collar / clavicle", "Head": "head",
    "L_Shoulder": "left upper arm", "R_Shoulder": "right upper arm", "L_Elbow": "left forearm",
    "R_Elbow": "right forearm", "L_Wrist": "left hand / wrist", "R_Wrist": "right hand / wrist",
    "L_Hand": "left palm", "R_Hand": "right palm",
}


@dataclass
class BoneMap:
    """A bone per SMPL joint (24, None where the rig has none; the hands always None: palms are
    positions), the palm bones (left, right) and a guess at the rig's kind."""

    joints: list[str | None]
    palms: tuple[str | None, str | None] = (None, None)
    kind: str = "generic"
    notes: list[str] = field(default_factory=list)
    controls: list[str | None] = field(default_factory=list)   # the FK control per joint (24) or empty
    switches: list[tuple[str, str, float]] = field(default_factory=list)   # (bone, property, FK value)
    ik_controls: list[str | None] = field(default_factory=list)   # the IK control per joint (24) or empty
    poles: list[str | None] = field(default_factory=list)         # the IK pole per middle joint (24) or empty

    def missing(self, required: Sequence[int] = tuple(range(NUM_NET_JOINTS))) -> list[str]:
        """The SMPL joints in `required` with no bone, described by role ("left thigh (L_Hip)")."""
        return [f"{JOINT_ROLES[JOINT_NAMES[j]]} ({JOINT_NAMES[j]})" for j in required if self.joints[j] is None]


_SIDE_RE = [
    (re.compile(r"^(left|right)[_.\- ]?(.+)$", re.I), 1, 2),
    (re.compile(r"^([lr])[_.\-](.+)$", re.I), 1, 2),
    (re.compile(r"^(.+?)[_.\- ]?(left|right)$", re.I), 2, 1),
    (re.compile(r"^(.+?)[_.\- ]([lr])$", re.I), 2, 1),
    (re.compile(r"^([LR])([A-Z].*)$"), 1, 2),                      # LUpperArm
]


def strip_name(name: str) -> str | None:
    """The name without a namespace (`mixamorig:`) or Rigify's `DEF-`; None for helper bones."""
    n = name.rsplit(":", 1)[-1].rsplit("|", 1)[-1]
    if n.startswith(_SKIP_PREFIXES) or name.startswith(_SKIP_PREFIXES):
        return None
    if n.startswith("DEF-"):
        n = n[4:]
    if n.endswith(".x"):          # Auto-Rig Pro's centre bones
        n = n[:-2]
    return n


def _squash(s: str) -> str:
    return re.sub(r"[_.\- ]", "", s).lower()


def split_side(name: str) -> tuple[str | None, str]:
    """('L' / 'R' / None, the base name squashed: lower case, no separators)."""
    for pattern, side_group, base_group in _SIDE_RE:
        m = pattern.match(name)
        if m:
            side = m.group(side_group)[0].upper()
            return side, _squash(m.group(base_group))
    return None, _squash(name)


def is_rigify_rig(names: Sequence[str]) -> bool:
    """A rig generated by Rigify: `ORG-` bones and its FK / torso controls."""
    have = set(names)
    return any(n.startswith("ORG-") for n in names) and ("torso" in have or "upper_arm_fk.L" in have)


def _rigify_org_bones(bones: Sequence[tuple[str, str | None]]) -> list[tuple[str, str | None]]:
    """A generated Rigify rig's `ORG-` bones, unprefixed, with the metarig's hierarchy: a numbered
    bone's parent is its predecessor (`spine.002` -> `spine.001`, `spine.001` -> `spine`), any other
    bone's its nearest `ORG-` ancestor (the spine's ORG bones hang off tweak controls; a `DEF-` bone on
    the way stands for its ORG bone: the palm's ORG bones hang off `DEF-hand`)."""
    parent = dict(bones)
    org = {n[4:] for n, _ in bones if n.startswith("ORG-")}
    out = []
    for n, _ in bones:
        if not n.startswith("ORG-"):
            continue
        base = n[4:]
        m = re.match(r"^(.*)\.(\d{3})((?:\.[LR])?)$", base)
        if m:
            k = int(m.group(2))
            prev = f"{m.group(1)}{m.group(3)}" if k == 1 else f"{m.group(1)}.{k - 1:03d}{m.group(3)}"
            if prev in org:
                out.append((base, prev))
                continue
        p = parent.get(n)
        while p is not None and not p.startswith("ORG-"):
            if p.startswith("DEF-") and p[4:] in org:     # a deform bone stands for its ORG bone
                p = "ORG-" + p[4:]
                break
            p = parent.get(p)
        out.append((base, p[4:] if p else None))
    return out


def mapping_hierarchy(bones: Sequence[tuple[str, str | None]]) -> dict[str, str | None]:
    """Each bone's parent as the mapping reads it: the rig's own, except on a generated Rigify rig,
    whose `ORG-` bones get the metarig's hierarchy (see `_rigify_org_bones`)."""
    parent = dict(bones)
    if is_rigify_rig(list(parent)):
        parent.update({f"ORG-{n}": (f"ORG-{p}" if p else None) for n, p in _rigify_org_bones(bones)})
    return parent


def _controls(table: dict[str, str], have: set[str]) -> list[str | None]:
    return [table.get(j) if table.get(j) in have else None for j in JOINT_NAMES]


def map_bones(bones: Sequence[tuple[str, str | None]]) -> BoneMap:
    """The automatic mapping of a humanoid rig's bones (see the module docstring)."""
    names = [n for n, _ in bones]
    have = set(names)
    if is_rigify_rig(names):
        m = _map_plain(_rigify_org_bones(bones))
        prefix = lambda n: None if n is None else f"ORG-{n}"   # noqa: E731
        return BoneMap([prefix(n) for n in m.joints], (prefix(m.palms[0]), prefix(m.palms[1])), "rigify",
                       controls=_controls(_RIGIFY_CONTROLS, have),
                       switches=[sw for sw in _RIGIFY_SWITCHES + _RIGIFY_POLE_SWITCHES if sw[0] in have],
                       ik_controls=_controls(_RIGIFY_IK, have), poles=_controls(_RIGIFY_POLES, have))
    m = _map_plain(bones)
    if any(n.endswith(".x") for n in names):
        m.kind = "autorigpro"
        if "c_root_master.x" in have or "c_arm_fk.l" in have:
            m.controls = _controls(_ARP_CONTROLS, have)
            m.switches = [sw for sw in _ARP_SWITCHES if sw[0] in have]
            m.ik_controls, m.poles = _controls(_ARP_IK, have), _controls(_ARP_POLES, have)
    return m


def _map_plain(bones: Sequence[tuple[str, str | None]]) -> BoneMap:
    """The mapping of a rig's own bones by names and hierarchy (see the module docstring)."""
    parent = dict(bones)
    order = [n for n, _ in bones]
    parsed: dict[str, tuple[str | None, str]] = {}
    for n in order:
        stripped = strip_name(n)
        if stripped is not None and not re.search(r"[._]\d{3}$", stripped):   # Blender duplicates (.001)
            parsed[n] = split_side(stripped)
    if any(n.startswith("DEF-") for n in order):
        kind = "rigify"
    elif any(n.lower().startswith("mixamorig") for n in order):
        kind = "mixamo"
    elif any(b == "spine01" for _, b in parsed.values()) and any(b == "thigh" for _, b in parsed.values()):
        kind = "unreal"
    elif "spine.003" in parent and "upper_arm.L" in parent:
        kind = "rigify_metarig"
    else:
        kind = "generic"

    def depth(n: str) -> int:
        d = 0
        while parent.get(n) is not None:
            n, d = parent[n], d + 1
        return d

    def find(side: str | None, words: Sequence[str]) -> str | None:
        hits = [n for n, (s, b) in parsed.items() if s == side and b in words]
        if not hits:
            return None
        return min(hits, key=lambda n: (words.index(parsed[n][1]), depth(n)))

    joints: dict[str, str | None] = {}
    palms: list[str | None] = []
    for side in ("L", "R"):
        has = {w: find(side, (w,)) is not None for w in ("ankle", "wrist", "collar", "clavicle", "arm", "upperarm")}
        syn = {k: list(v) for k, v in _SYNONYMS.items()}
        (syn["Foot"] if has["ankle"] else syn["Ankle"]).append("foot")
        if not has["wrist"]:
            syn["Wrist"].append("hand")
        if (has["arm"] or has["upperarm"]) and not (has["collar"] or has["clavicle"]):
            syn["Collar"].append("shoulder")
        else:
            syn["Shoulder"].append("shoulder")
        for j in _SIDE_JOINTS:
            joints[f"{side}_{j}"] = find(side, syn[j])
        wrist = joints[f"{side}_Wrist"]
        palm = find(side, _PALM if not has["wrist"] else _PALM + ("hand",))
        if palm is not None and wrist is not None and not _is_below(parent, palm, wrist):
            palm = None
        palms.append(palm)

    def ancestors(n: str | None) -> list[str]:
        out = []
        while n is not None:
            out.append(n)
            n = parent.get(n)
        return out

    def common(a: str | None, b: str | None) -> str | None:
        if a is None or b is None:
            return None
        up = set(ancestors(a))
        return next((n for n in ancestors(b) if n in up and n not in (a, b)), None)

    pelvis = find(None, _PELVIS)
    thighs = common(joints["L_Hip"], joints["R_Hip"])
    if pelvis is None or (thighs is not None and pelvis not in ancestors(joints["L_Hip"])):
        pelvis = thighs
    chest = common(joints["L_Collar"] or joints["L_Shoulder"], joints["R_Collar"] or joints["R_Shoulder"])
    head = find(None, _HEAD)
    neck = find(None, _NECK)
    if head is None and chest is not None:      # a spine numbered on past the chest: neck .. head
        chain = _same_stem_chain(parent, chest)
        head = chain[-1] if chain else None
        if neck is None and len(chain) >= 2:
            neck = chain[0]
    if neck is None and head is not None and parent.get(head) not in (None, chest):
        neck = parent.get(head)
    if chest is not None and pelvis is not None and pelvis in ancestors(chest):
        chain = ancestors(chest)
        chain = chain[:chain.index(pelvis)][::-1]       # pelvis (excluded) .. chest
    else:
        chain = []
    spine1 = chain[0] if len(chain) >= 2 else None
    spine2 = chain[len(chain) // 2] if len(chain) >= 3 else None
    joints.update(Pelvis=pelvis, Spine1=spine1, Spine2=spine2, Spine3=chest, Neck=neck, Head=head,
                  L_Hand=None, R_Hand=None)
    out = [joints.get(n) for n in JOINT_NAMES]
    # A bone can play one joint only: a later duplicate (a bad guess) is dropped.
    seen: set[str] = set()
    for j, n in enumerate(out):
        if n is not None and n in seen:
            out[j] = None
        elif n is not None:
            seen.add(n)
    return BoneMap(out, (palms[0], palms[1]), kind)


def _stem(name: str) -> str:
    return re.sub(r"[._]?\d+$", "", name.rsplit(":", 1)[-1]).lower()


def _same_stem_chain(parent: dict[str, str | None], start: str) -> list[str]:
    """The bones below `start` that continue its name (`spine.003` -> `spine.004` -> ...), each the
    only such child of the one before."""
    chain, n = [], start
    while True:
        kids = [c for c, p in parent.items() if p == n and _stem(c) == _stem(start)]
        if len(kids) != 1:
            return chain
        n = kids[0]
        chain.append(n)


def _is_below(parent: dict[str, str | None], bone: str, ancestor: str) -> bool:
    n = parent.get(bone)
    while n is not None:
        if n == ancestor:
            return True
        n = parent.get(n)
    return False


def check_hierarchy(joints: Sequence[str | None], parent: dict[str, str | None]) -> list[str]:
    """Mapped bones whose nearest mapped ancestor is not their SMPL parent's bone, as messages."""
    mapped = {n for n in joints if n is not None}
    wrong = []
    for j, n in enumerate(joints):
        if n is None or j == 0:
            continue
        p = int(PARENTS[j])
        while p >= 0 and joints[p] is None:
            p = int(PARENTS[p])
        anc = parent.get(n)
        while anc is not None and anc not in mapped:
            anc = parent.get(anc)
        expected = joints[p] if p >= 0 else None
        if anc != expected:
            wrong.append(f"{n} as {JOINT_NAMES[j]} (its mapped parent is {anc}, expected {expected})")
    return wrong
