"""Retarget BVH takes from common skeletons onto the project's SMPL body (Z up, metres, 30 fps).

Position matching: the source's forward kinematics gives world positions of the joints that
correspond to SMPL joints (by a name map; CMU, Mixamo, LaFAN, SMPL and SMPL-X names are built in
and a JSON file can add more); joints the source lacks are placed from their neighbours. SMPL
global rotations are then solved bone by bone, turning the SMPL rest bone direction onto the
source bone direction, with the twist about the bone taken from the source joint's own rotation
(the pelvis and the upper spine use the hips and shoulders instead, which every skeleton has).
Rest offsets keep SMPL's rest directions with the source's bone lengths, so FK of the result puts
the joints where the source has them. Units (m, cm, mm, inch, CMU) and the up axis are detected
from the figure, and the frame rate is resampled to 30 fps (positions linearly, rotations by slerp).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from couch_addon.core.ik import bone_rotation
from couch_addon.core.skeleton import (
    FOOT_JOINT_HEIGHT_FRACTION,
    HEAD_TOP_FRACTION,
    JOINT_INDEX,
    JOINT_NAMES,
    PARENTS,
    SMPLX_NAMES,
    forward_kinematics,
    global_to_local,
    make_body,
    matrix_to_quat,
    rest_positions,
    slerp_matrices,
)
from model_export.data.bvh import BvhTake, read_bvh
from model_export.data.capture_format import FPS

J = JOINT_INDEX
N = len(JOINT_NAMES)

# SMPL joint -> source joint, per skeleton convention. Joints left out are placed from neighbours.
_LR = (("L_", "Left"), ("R_", "Right"))
# CMU (cgspeed conversion): CMU's "Neck" sits at Spine1 (zero offset), so the base of the neck
# between the shoulders is "Neck1".
CMU_MAP: dict[str, str] = {
    "Pelvis": "Hips", "L_Hip": "LeftUpLeg", "R_Hip": "RightUpLeg", "Spine1": "Spine",
    "L_Knee": "LeftLeg", "R_Knee": "RightLeg", "L_Ankle": "LeftFoot", "R_Ankle": "RightFoot",
    "Spine3": "Spine1", "L_Foot": "LeftToeBase", "R_Foot": "RightToeBase", "Neck": "Neck1",
    "Head": "Head", "L_Shoulder": "LeftArm", "R_Shoulder": "RightArm", "L_Elbow": "LeftForeArm",
    "R_Elbow": "RightForeArm", "L_Wrist": "LeftHand", "R_Wrist": "RightHand",
}
MIXAMO_MAP: dict[str, str] = {
    "Pelvis": "Hips", "Spine1": "Spine", "Spine2": "Spine1", "Spine3": "Spine2", "Neck": "Neck", "Head": "Head",
    **{f"{p}{s}": f"{q}{t}" for p, q in _LR for s, t in (
        ("Hip", "UpLeg"), ("Knee", "Leg"), ("Ankle", "Foot"), ("Foot", "ToeBase"), ("Collar", "Shoulder"),
        ("Shoulder", "Arm"), ("Elbow", "ForeArm"), ("Wrist", "Hand"), ("Hand", "HandMiddle1"))},
}
LAFAN_MAP: dict[str, str] = {**{k: v for k, v in MIXAMO_MAP.items() if not k.endswith("_Hand")},
                             "L_Foot": "LeftToe", "R_Foot": "RightToe"}
# Anatomical names (MotionBuilder / mocap-bank style: LeftHip, LeftKnee, Chest, LeftCollar, ...).
ANATOMICAL_MAP: dict[str, str] = {
    "Pelvis": "Hips", "Spine1": "Chest", "Spine3": "Chest2", "Neck": "Neck", "Head": "Head",
    **{f"{p}{s}": f"{q}{s}" for p, q in _LR for s in ("Hip", "Knee", "Ankle", "Collar", "Shoulder", "Elbow", "Wrist")},
    **{f"{p}Foot": f"{q}Toe" for p, q in _LR},
}
NAME_MAPS: dict[str, dict[str, str]] = {
    "smpl": {n: n for n in JOINT_NAMES},
    "smplx": {JOINT_NAMES[i]: n for i, n in enumerate(SMPLX_NAMES)},
    "cmu": CMU_MAP, "mixamo": MIXAMO_MAP, "lafan": LAFAN_MAP, "anatomical": ANATOMICAL_MAP,
}
# Without these a take cannot be retargeted; every other joint can be placed from its neighbours.
REQUIRED = ("Pelvis", "L_Hip", "R_Hip", "L_Knee", "R_Knee", "L_Ankle", "R_Ankle", "Head", "L_Shoulder",
            "R_Shoulder", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist")
# The child whose direction each joint's rotation follows (the rest are placed by rest offsets).
PRIMARY_CHILD: dict[str, str] = {
    "Spine1": "Spine2", "Spine2": "Spine3", "Neck": "Head", "L_Hip": "L_Knee", "R_Hip": "R_Knee",
    "L_Knee": "L_Ankle", "R_Knee": "R_Ankle", "L_Ankle": "L_Foot", "R_Ankle": "R_Foot",
    "L_Collar": "L_Shoulder", "R_Collar": "R_Shoulder", "L_Shoulder": "L_Elbow", "R_Shoulder": "R_Elbow",
    "L_Elbow": "L_Wrist", "R_Elbow": "R_Wrist", "L_Wrist": "L_Hand", "R_Wrist": "R_Hand",
}
# Metres per file unit that are tried; the one giving a plausible adult height wins.
UNIT_CANDIDATES: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "cmu": 0.056444}
HEAD_ANKLE_FRACTION = 0.82  # vertical Head-joint-to-ankle distance of a standing body / its height
TYPICAL_HEIGHT = 1.70
FLOOR_TOLERANCE = 0.02  # m; a detected floor closer than this to z = 0 is left alone


class RetargetError(ValueError):
    """A take that cannot be retargeted (unknown skeleton, missing joints), with the reason."""


def _strip(name: str) -> str:
    """Joint name without namespace prefixes ('mixamorig:Hips', 'Armature|Hips' -> 'hips')."""
    for sep in (":", "|"):
        name = name.rsplit(sep, 1)[-1]
    if name.lower().startswith("mixamorig") and not name.lower().startswith("mixamorig:"):
        name = name[len("mixamorig"):].lstrip("_")
    return name.lower()


def load_name_maps(extra: str | Path | None = None) -> dict[str, dict[str, str]]:
    """The built-in name maps plus those of a JSON file {"map name": {"SMPL joint": "source joint"}}."""
    maps = {k: dict(v) for k, v in NAME_MAPS.items()}
    if extra is not None:
        doc = json.loads(Path(extra).read_text())
        if not isinstance(doc, dict):
            raise RetargetError(f"{extra}: a name map file holds {{map name: {{SMPL joint: source joint}}}}")
        for name, mapping in doc.items():
            bad = [k for k in mapping if k not in J]
            if bad:
                raise RetargetError(f"{extra}: map {name!r} names unknown SMPL joints {bad}")
            maps[name] = {str(k): str(v) for k, v in mapping.items()}
    return maps


def match_names(source_names: list[str], maps: dict[str, dict[str, str]] | None = None,
                ) -> tuple[str, dict[str, int]]:
    """The name map that covers most of the source's joints: (map name, SMPL joint -> source index)."""
    maps = maps or NAME_MAPS
    index = {_strip(n): i for i, n in enumerate(source_names)}
    best: tuple[float, str, dict[str, int]] = (-1.0, "", {})
    for name, mapping in maps.items():
        found = {smpl: index[_strip(src)] for smpl, src in mapping.items() if _strip(src) in index}
        # Required joints first, then the share of the map that the file has (CMU and Mixamo share
        # most names; the map whose every name is present is the file's own), then coverage.
        score = sum(1 for r in REQUIRED if r in found) * 100 + 10 * len(found) / max(len(mapping), 1) + len(found) / N
        if score > best[0]:
            best = (score, name, found)
    _, name, found = best
    missing = [r for r in REQUIRED if r not in found]
    if missing:
        raise RetargetError(f"no name map covers this skeleton (best: {name!r}, missing {missing}); "
                            f"add a map with --name-map")
    return name, found


# ---------------------------------------------------------------- axes, units, time

def up_rotation(up: np.ndarray) -> np.ndarray:
    """Rotation taking the file's up direction to +Z (a proper rotation about a horizontal axis)."""
    u = np.asarray(up, dtype=np.float64)
    u = u / np.linalg.norm(u)
    z = np.array([0.0, 0.0, 1.0])
    if np.allclose(u, z):
        return np.eye(3)
    if np.allclose(u, -z):
        return np.diag([1.0, -1.0, -1.0])
    if np.allclose(u, [0.0, 1.0, 0.0]):  # the usual BVH Y up: the figure facing +Z ends up facing -Y
        return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    axis = np.cross(u, z)
    s, c = np.linalg.norm(axis), float(u @ z)
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def detect_up_and_unit(head: np.ndarray, ankles: np.ndarray) -> tuple[np.ndarray, str, float]:
    """(up axis, unit name, metres per unit) from Head and ankle positions (T, 3) in file axes.

    Up is the coordinate axis closest to the mean ankle->head direction; the unit is the candidate
    that makes the standing head-to-ankle height closest to a typical adult's.
    """
    v = head - ankles
    mean = v.mean(0)
    k = int(np.argmax(np.abs(mean)))
    up = np.zeros(3)
    up[k] = np.sign(mean[k]) or 1.0
    extent = float(np.percentile(v @ up, 90))
    if extent <= 0:
        raise RetargetError("cannot tell the up axis: the head is never above the ankles")
    want = HEAD_ANKLE_FRACTION * TYPICAL_HEIGHT
    name = min(UNIT_CANDIDATES, key=lambda u: abs(np.log(extent * UNIT_CANDIDATES[u] / want)))
    return up, name, UNIT_CANDIDATES[name]


def resample(positions: np.ndarray, rotations: np.ndarray, fps_in: float, fps_out: float = FPS,
             ) -> tuple[np.ndarray, np.ndarray]:
    """Positions (T, ..., 3) linearly and rotations (T, ..., 3, 3) by slerp onto a new frame rate."""
    t = len(positions)
    if abs(fps_in - fps_out) < 1e-3 * fps_out or t < 2:
        return positions, rotations
    times = np.arange(0.0, (t - 1) / fps_in + 1e-9, 1.0 / fps_out) * fps_in
    i0 = np.clip(np.floor(times).astype(int), 0, t - 2)
    w = times - i0
    wp = w.reshape((-1,) + (1,) * (positions.ndim - 1))
    pos = positions[i0] * (1 - wp) + positions[i0 + 1] * wp
    wr = np.broadcast_to(w.reshape((-1,) + (1,) * (rotations.ndim - 3)), (len(times),) + rotations.shape[1:-2])
    rot = slerp_matrices(rotations[i0], rotations[i0 + 1], wr)
    return pos, rot


# ---------------------------------------------------------------- solving

@dataclass
class Retargeted:
    """A take on the SMPL body: what a capture file needs, plus how it was read."""

    local_rot: np.ndarray    # (T, 24, 4) quaternions
    root_pos: np.ndarray     # (T, 3)
    offsets: np.ndarray      # (24, 3)
    joints: np.ndarray       # (T, 24, 3) FK of the above
    height: float
    fps: int = FPS
    info: dict = field(default_factory=dict)


def _perp_axis(d: np.ndarray) -> np.ndarray:
    """The world axis least aligned with a direction, made perpendicular to it (a twist reference)."""
    d = d / max(np.linalg.norm(d), 1e-12)
    a = np.eye(3)[int(np.argmin(np.abs(d)))]
    a = a - (a @ d) * d
    return a / np.linalg.norm(a)


def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation turning direction a onto direction b."""
    a = a / max(np.linalg.norm(a), 1e-12)
    b = b / max(np.linalg.norm(b), 1e-12)
    v, c = np.cross(a, b), float(a @ b)
    if c < -0.999999:
        return bone_rotation(a, _perp_axis(a), -a, _perp_axis(a))
    kx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + kx + kx @ kx / (1 + c)


def complete_joints(pos: np.ndarray, rot: np.ndarray, have: np.ndarray, rest_dir_src: np.ndarray,
                    template: np.ndarray) -> np.ndarray:
    """Place the SMPL joints the source lacks: between mapped neighbours by the template's bone
    lengths, or (leaves: hands, feet) along the source parent's rest direction to its next joint."""
    pos = pos.copy()
    tlen = np.linalg.norm(template, axis=-1)
    children: dict[int, list[int]] = {}
    for j in range(1, N):
        children.setdefault(int(PARENTS[j]), []).append(j)
    for j in range(1, N):
        if have[j]:
            continue
        p = int(PARENTS[j])
        # Walk down the primary chain to a joint the source has.
        chain, c = [j], j
        while not have[c]:
            nxt = PRIMARY_CHILD.get(JOINT_NAMES[c])
            if nxt is None:
                break
            c = J[nxt]
            chain.append(c)
        if have[c] and c != j:
            total = sum(tlen[k] for k in chain)
            pos[:, j] = pos[:, p] + (pos[:, c] - pos[:, p]) * (tlen[j] / max(total, 1e-9))
        else:  # a leaf: continue the parent's bone with its own rotation
            scale = np.median(np.linalg.norm(pos[:, p] - pos[:, int(PARENTS[p])], axis=-1)) / max(tlen[p], 1e-9)
            d = rest_dir_src[p] if np.linalg.norm(rest_dir_src[p]) > 0 else template[j]
            d = d / np.linalg.norm(d)
            pos[:, j] = pos[:, p] + np.einsum("tij,j->ti", rot[:, p], d) * tlen[j] * scale
        have = have.copy()
        have[j] = True
    return pos


def solve_rotations(pos: np.ndarray, src_rot: np.ndarray, src_rest_pos: np.ndarray | None = None,
                    template: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """SMPL local rotations (T, 24, 3, 3) and rest offsets (24, 3) whose FK matches `pos` (T, 24, 3).

    `src_rot` (T, 24, 3, 3) are the source joints' global rotations relative to the source's rest
    pose (identity = rest), used as twist references; `src_rest_pos` (24, 3) is the source's rest
    pose on SMPL joints, whose bone directions say how the source's rest differs from SMPL's.
    """
    template = make_body(TYPICAL_HEIGHT).offsets if template is None else template
    rest = rest_positions(template)
    t = len(pos)
    glob = np.broadcast_to(np.eye(3), (t, N, 3, 3)).copy()

    def rest_frame_fix(j: int, c: int) -> np.ndarray:
        if src_rest_pos is None:
            return np.eye(3)
        return _min_rotation(rest[c] - rest[j], src_rest_pos[c] - src_rest_pos[j])

    lat = pos[:, J["L_Hip"]] - pos[:, J["R_Hip"]]
    up = pos[:, J["Spine1"]] - 0.5 * (pos[:, J["L_Hip"]] + pos[:, J["R_Hip"]])
    glob[:, 0] = bone_rotation(rest[J["L_Hip"]] - rest[J["R_Hip"]],
                               rest[J["Spine1"]] - 0.5 * (rest[J["L_Hip"]] + rest[J["R_Hip"]]), lat, up)
    sh = pos[:, J["L_Shoulder"]] - pos[:, J["R_Shoulder"]]
    glob[:, J["Spine3"]] = bone_rotation(rest[J["Neck"]] - rest[J["Spine3"]],
                                         rest[J["L_Shoulder"]] - rest[J["R_Shoulder"]],
                                         pos[:, J["Neck"]] - pos[:, J["Spine3"]], sh)
    for name, child in PRIMARY_CHILD.items():
        j, c = J[name], J[child]
        rd = rest[c] - rest[j]
        axis = rest_frame_fix(j, c) @ _perp_axis(rd)
        cur_axis = np.einsum("tij,j->ti", src_rot[:, j], axis)
        glob[:, j] = bone_rotation(rd, _perp_axis(rd), pos[:, c] - pos[:, j], cur_axis)
    for name in ("Head", "L_Foot", "R_Foot", "L_Hand", "R_Hand"):  # leaves: the source's own rotation
        glob[:, J[name]] = src_rot[:, J[name]]
    offsets = np.zeros((N, 3))
    for c in range(1, N):
        p = int(PARENTS[c])
        offsets[c] = np.median(np.einsum("tji,tj->ti", glob[:, p], pos[:, c] - pos[:, p]), axis=0)
    return global_to_local(glob), offsets


LIMB_BONES = ("L_Knee", "R_Knee", "L_Ankle", "R_Ankle", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist")
HEIGHT_AGREEMENT = 0.08  # head- and limb-based heights further apart than this share: trust the limbs


def height_of(offsets: np.ndarray) -> float:
    """Body height of a rest skeleton: Head joint to the lowest foot joint, plus head top and sole.

    Skeletons put the head joint at different places (CMU's is at the skull base, about 0.25 of
    the SMPL height lower), so where that disagrees with the height the limb lengths imply (the
    median ratio of thigh, shin, upper and forearm to the SMPL template's), the limbs win.
    """
    rest = rest_positions(offsets)
    by_head = float((rest[J["Head"], 2] - rest[:, 2].min()) / (1 - HEAD_TOP_FRACTION - FOOT_JOINT_HEIGHT_FRACTION))
    template = make_body(TYPICAL_HEIGHT).offsets
    by_limbs = TYPICAL_HEIGHT * float(np.median([np.linalg.norm(offsets[J[b]]) / np.linalg.norm(template[J[b]])
                                                 for b in LIMB_BONES]))
    return by_head if abs(by_head - by_limbs) <= HEIGHT_AGREEMENT * by_limbs else by_limbs


def retarget_take(take: BvhTake, maps: dict[str, dict[str, str]] | None = None, unit: str | float | None = None,
                  up: str | None = None, floor: bool = True) -> Retargeted:
    """A parsed BVH retargeted onto the SMPL body at 30 fps, Z up, metres, feet on z = 0.

    `unit` ("cm", a number of metres per unit) and `up` ("y", "z", "-y", ...) override the
    detection; `floor` moves the take vertically so the standing feet rest on z = 0.
    """
    map_name, found = match_names(take.names, maps)
    glob_r, glob_p = take.forward_kinematics()
    # Rest pose of the source (all rotations zero) in file axes.
    src_rest = np.zeros((len(take.names), 3))
    for j, p in enumerate(take.parents):
        src_rest[j] = 0.0 if p < 0 else src_rest[p] + take.offsets[j]
    ankles = 0.5 * (glob_p[:, found["L_Ankle"]] + glob_p[:, found["R_Ankle"]])
    up_auto, unit_name, scale = detect_up_and_unit(glob_p[:, found["Head"]], ankles)
    if up is not None:
        sign = -1.0 if up.startswith("-") else 1.0
        up_auto = np.eye(3)["xyz".index(up.lstrip("+-").lower())] * sign
    if unit is not None:
        unit_name, scale = (unit, UNIT_CANDIDATES[unit]) if isinstance(unit, str) else ("custom", float(unit))
    a = up_rotation(up_auto)

    idx = np.array([found.get(n, -1) for n in JOINT_NAMES])
    have = idx >= 0
    pos = np.zeros((take.num_frames, N, 3))
    rot = np.broadcast_to(np.eye(3), (take.num_frames, N, 3, 3)).copy()
    rest_src = np.zeros((N, 3))
    rest_dir_src = np.zeros((N, 3))  # each mapped joint's rest direction to its next joint (for leaves)
    children: dict[int, list[int]] = {}
    for j, p in enumerate(take.parents):
        if p >= 0:
            children.setdefault(int(p), []).append(j)
    for j in range(N):
        if have[j]:
            pos[:, j] = glob_p[:, idx[j]] @ a.T * scale
            rot[:, j] = a @ glob_r[:, idx[j]] @ a.T
            rest_src[j] = a @ src_rest[idx[j]] * scale
            k = int(idx[j])
            while True:  # first descendant (or End Site) with a non-zero offset
                kids = children.get(k, [])
                if kids:
                    off = take.offsets[kids[0]]
                    if np.linalg.norm(off) > 1e-9:
                        rest_dir_src[j] = a @ off
                        break
                    k = kids[0]
                    continue
                if k in take.end_sites:
                    rest_dir_src[j] = a @ take.end_sites[k]
                break
        else:
            p = int(PARENTS[j])  # a missing joint turns with its parent
            rot[:, j] = rot[:, p]
    template = make_body(TYPICAL_HEIGHT).offsets
    pos, rot = resample(pos, rot, take.fps)
    pos = complete_joints(pos, rot, have, rest_dir_src, template)
    rest_full = complete_joints(rest_src[None], np.eye(3)[None, None].repeat(N, 1), have, rest_dir_src, template)[0]
    local, offsets = solve_rotations(pos, rot, rest_full, template)
    root = pos[:, 0].copy()
    _, joints = forward_kinematics(local, root, offsets)
    height = height_of(offsets)
    shift = 0.0
    if floor:
        feet = np.minimum(joints[:, J["L_Foot"], 2], joints[:, J["R_Foot"], 2])
        shift = FOOT_JOINT_HEIGHT_FRACTION * height - float(np.percentile(feet, 2))
        if abs(shift) < FLOOR_TOLERANCE:
            shift = 0.0
        root[:, 2] += shift
        joints[..., 2] += shift
    err = np.linalg.norm(joints - pos - np.array([0, 0, shift]), axis=-1)
    info = {"name_map": map_name, "mapped_joints": int(have.sum()), "unit": unit_name, "metres_per_unit": scale,
            "up": "".join(("-" if v < 0 else "") + "xyz"[i] for i, v in enumerate(up_auto) if v != 0),
            "source_fps": round(take.fps, 3), "source_frames": take.num_frames, "floor_shift_m": round(shift, 4),
            "fit_error_mean_m": float(err.mean()), "fit_error_max_m": float(err.max())}
    return Retargeted(matrix_to_quat(local), root, offsets, joints, height, FPS, info)


def retarget_bvh(path: str | Path, name_map_file: str | Path | None = None, **kw) -> Retargeted:
    """Read and retarget one BVH file (see `retarget_take`)."""
    return retarget_take(read_bvh(path), load_name_maps(name_map_file), **kw)
