"""Motion quality of one clip, measured the same way on synthesis and on real takes (issue 12).

`measure_clip` takes world joints (T, 24, 3) in the SMPL order at `fps` and returns flat figures
an animator notices first: pops (frame-to-frame accelerations), sit-down / stand-up timing and
trunk lean, a craned neck, straightened elbows, crossed feet, sliding planted feet, and bodies
inside the chair. Every rule is here once, so a real take and a synthesised clip are compared by
the same numbers (`model_export.motion_report` runs it on files; `evaluate` on its clips).

Definitions (degrees, cm, s; accelerations m/s^2):
- acceleration: second finite difference of a joint's world position times fps^2, for frames
  1..T-2. Per group (pelvis, spine, neck, head, shoulders, hands, feet): the peak and the 99th
  percentile over frames of the group's largest joint. A *pop frame* is a frame where any of the
  body-core joints (pelvis, spine, neck, head, shoulders) exceeds `pop_threshold`.
- sit-down / stand-up: from the pelvis height, as `model_export.data.reference_mocap` times the CMU
  take. Seated stretches are where the (5-frame median-filtered) pelvis is below half way between
  its 98th and 2nd percentiles for at least 0.25 s; a sit-down runs from the last time the pelvis
  is above 90 % of the standing-to-seated drop before the stretch to the first time it is below
  10 %; a stand-up is the same rule run backwards in time (so the two are mirror images). Peak
  lean: the largest angle of pelvis->neck from vertical from `LEAN_PAD_S` before to `LEAN_PAD_S`
  after the transition (the trunk leans most around seat-off, at the transition's edge).
- head-vs-trunk: neck extension = sagittal pitch of pelvis->neck minus pitch of neck->head, in the
  hips' heading frame (positive: head tilted back against the trunk, a craned neck); the change is
  its median over seated frames minus its median over standing frames before the sit-down.
- elbow flexion: the angle between upper arm and forearm directions (0 = straight), minimum over
  the clip and both arms.
- ankle crossing: frames where the left ankle is on the right of the right ankle along the hips'
  left direction, with both feet low (within `ANKLE_CROSS_LIFT` of their standing height: a leg
  crossed over the knee is a pose, crossed feet on the floor are a defect); minimum 3-D ankle
  distance over the same low frames.
- planted feet: a foot (ball joint) is planted when it is within labels.FOOT_HEIGHT_MARGIN of its
  standing height and moving slower than `PLANTED_MAX_SPEED` horizontally (a swing foot is far
  faster); median and 95th percentile of its horizontal speed over planted frames, cm/s; and how
  far a foot goes below its standing height (sinking into the floor).
- chair (with `sdf`): seat sinking = deepest pelvis/thigh capsule point inside the chair (capsule
  radius minus signed distance, the seat included); knee/foot penetration = the same for shins and
  feet; hand penetration = the same for the palm capsule (a hand pinned inside a surface).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from .labels import FOOT_HEIGHT_MARGIN
from .metrics import capsule_samples, foot_skating, trunk_lean_deg
from .skeleton import FOOT_JOINT_HEIGHT_FRACTION, JOINT_INDEX

Sdf = Callable[[np.ndarray], np.ndarray]

J = JOINT_INDEX
ACCEL_GROUPS: dict[str, tuple[int, ...]] = {
    "pelvis": (J["Pelvis"],), "spine": (J["Spine1"], J["Spine2"], J["Spine3"]), "neck": (J["Neck"],),
    "head": (J["Head"],), "shoulders": (J["L_Shoulder"], J["R_Shoulder"]), "hands": (J["L_Hand"], J["R_Hand"]),
    "feet": (J["L_Foot"], J["R_Foot"]),
}
POP_GROUPS = ("pelvis", "spine", "neck", "head", "shoulders")
# m/s^2: 1.5 x the largest body-core acceleration of the real takes measured by this module (CMU
# 143_18 and MocapBank; `model_export.motion_report` prints it and the report uses the measured one).
POP_THRESHOLD = 30.0
LEAN_PAD_S = 0.25
SIT_MIN_S = 0.25
ANKLE_CROSS_LIFT = 0.15       # m above the foot's standing height: both feet lower than this are "on the floor"
PLANTED_MAX_SPEED = 0.5       # m/s horizontal: slower than this and near the floor is planted
SEAT_CAPSULES = frozenset({("L_Hip", "R_Hip"), ("Pelvis", "Spine2"), ("L_Hip", "L_Knee"), ("R_Hip", "R_Knee")})
LEG_CAPSULES = frozenset({("L_Knee", "L_Ankle"), ("R_Knee", "R_Ankle"), ("L_Ankle", "L_Foot"), ("R_Ankle", "R_Foot")})
HAND_CAPSULES = frozenset({("L_Wrist", "L_Hand"), ("R_Wrist", "R_Hand")})


def accelerations(joints: np.ndarray, fps: float) -> np.ndarray:
    """(T-2, J) acceleration magnitudes by second finite differences, for frames 1..T-2."""
    return np.linalg.norm(joints[2:] - 2 * joints[1:-1] + joints[:-2], axis=-1) * fps * fps


def _median_filter(x: np.ndarray, width: int) -> np.ndarray:
    if len(x) < width:
        return x.copy()
    h = width // 2
    return np.median(np.lib.stride_tricks.sliding_window_view(np.pad(x, h, mode="edge"), width), axis=-1)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _descents(z: np.ndarray, fps: float) -> list[tuple[float, float, int, int]]:
    """Sit-downs of a pelvis height curve: (start, end) fractional frames (90 % -> 10 % of the drop)
    and the seated stretch [a, b) each leads into; only stretches with standing before them."""
    zs = _median_filter(z, 5)
    hi, lo = np.percentile(zs, 98), np.percentile(zs, 2)
    amp = hi - lo
    if len(z) < 3 or amp < max(0.08, 0.15 * hi):
        return []
    min_len = max(1, round(SIT_MIN_S * fps))
    merged: list[tuple[int, int]] = []
    for a, b in _runs(zs < lo + 0.5 * amp):
        if merged and a - merged[-1][1] < min_len:
            merged[-1] = (merged[-1][0], b)
        else:
            merged.append((a, b))
    out, prev_end = [], 0
    for a, b in merged:
        if b - a < min_len:
            continue
        before = z[prev_end:a]
        prev_end = b
        if len(before) < 2:
            continue
        top, bot = float(np.percentile(before, 90)), float(np.median(z[a:b]))
        drop = top - bot
        if drop < 0.5 * amp:
            continue
        above = np.flatnonzero(z[:a] >= bot + 0.9 * drop)
        f = int(above[-1]) if len(above) else 0
        lvl = bot + 0.9 * drop
        t90 = float(f) if f + 1 >= len(z) or z[f] == z[f + 1] else f + (z[f] - lvl) / (z[f] - z[f + 1])
        start = int(np.ceil(t90))
        below = np.flatnonzero(z[start:] <= bot + 0.1 * drop)
        g = start + int(below[0]) if len(below) else len(z) - 1
        lvl = bot + 0.1 * drop
        t10 = float(g) if g == 0 or z[g - 1] == z[g] else g - 1 + (z[g - 1] - lvl) / (z[g - 1] - z[g])
        out.append((t90, t10, a, b))
    return out


def transitions(pelvis_z: np.ndarray, fps: float) -> dict[str, list[tuple[float, float]]]:
    """{"sit_down": [(start, end)], "stand_up": [(start, end)]} in fractional frames, from the
    pelvis height alone; a stand-up is a sit-down of the time-reversed curve."""
    z = np.asarray(pelvis_z, float)
    n = len(z) - 1
    downs = [(s, e) for s, e, _, _ in _descents(z, fps)]
    ups = sorted((n - e, n - s) for s, e, _, _ in _descents(z[::-1], fps))
    return {"sit_down": downs, "stand_up": ups}


def _forward_left(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The hips' heading frame per frame: forward and left unit vectors on the ground."""
    left = joints[:, J["L_Hip"]] - joints[:, J["R_Hip"]]
    left[:, 2] = 0.0
    left /= np.maximum(np.linalg.norm(left, axis=-1, keepdims=True), 1e-9)
    forward = np.cross(left, np.array([0.0, 0.0, 1.0]))
    return forward, left


def neck_extension_deg(joints: np.ndarray) -> np.ndarray:
    """(T,) sagittal pitch of the trunk (pelvis->neck) minus that of the head (neck->head), deg."""
    fwd, _ = _forward_left(joints)
    trunk = joints[:, J["Neck"]] - joints[:, J["Pelvis"]]
    head = joints[:, J["Head"]] - joints[:, J["Neck"]]

    def pitch(v: np.ndarray) -> np.ndarray:
        return np.degrees(np.arctan2(np.sum(v * fwd, -1), v[:, 2]))

    return pitch(trunk) - pitch(head)


def elbow_flexion_deg(joints: np.ndarray) -> np.ndarray:
    """(T, 2) angle between upper arm and forearm of the left and right arm (0 = straight)."""
    out = []
    for s in ("L", "R"):
        up = joints[:, J[f"{s}_Elbow"]] - joints[:, J[f"{s}_Shoulder"]]
        fore = joints[:, J[f"{s}_Wrist"]] - joints[:, J[f"{s}_Elbow"]]
        cos = np.sum(up * fore, -1) / np.maximum(np.linalg.norm(up, axis=-1) * np.linalg.norm(fore, axis=-1), 1e-12)
        out.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return np.stack(out, -1)


def planted_feet(joints: np.ndarray, fps: float, height: float, floor_z: float = 0.0) -> np.ndarray:
    """(T, 2) feet near the floor and slow: within FOOT_HEIGHT_MARGIN of the standing foot height
    and slower than PLANTED_MAX_SPEED on the ground (central differences)."""
    feet = joints[:, [J["L_Foot"], J["R_Foot"]]]
    speed = np.linalg.norm(np.gradient(feet[..., :2], 1.0 / fps, axis=0), axis=-1)
    low = feet[..., 2] - floor_z < FOOT_JOINT_HEIGHT_FRACTION * height + FOOT_HEIGHT_MARGIN
    return low & (speed < PLANTED_MAX_SPEED)


def capsule_depths(joints: np.ndarray, height: float, sdf: Sdf, which: frozenset) -> np.ndarray:
    """(T,) deepest point of the named capsules inside the chair (m, >= 0)."""
    pts, radii, names = capsule_samples(joints, height)
    ids = [i for i, n in enumerate(names) if n in which]
    d = radii[None, ids, None] - sdf(pts[:, ids])
    return np.maximum(d, 0.0).max(axis=(1, 2))


def _as_sdf(sdf: Any) -> Sdf | None:
    if sdf is None or callable(sdf):
        return sdf
    return sdf.signed_distance          # a MeshField in world coordinates


def _q(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else float("nan")


def measure_clip(joints: np.ndarray, fps: float, height: float, sdf: Sdf | Any | None = None,
                 events: dict[str, int] | None = None, floor_z: float = 0.0,
                 pop_threshold: float = POP_THRESHOLD) -> dict[str, Any]:
    """All figures of one clip (see the module docstring); `sdf` maps world points to signed
    distances to the chair (or is a MeshField posed in the world); `events` (sit_start, seated,
    stand_start) only narrow the standing and seated windows of the head-vs-trunk change."""
    joints = np.asarray(joints, float)
    t = len(joints)
    m: dict[str, Any] = {"frames": t, "fps": float(fps)}
    acc = accelerations(joints, fps) if t >= 3 else np.zeros((0, joints.shape[1]))
    for name, ids in ACCEL_GROUPS.items():
        g = acc[:, list(ids)].max(1) if len(acc) else np.zeros(1)
        m[f"acc_peak_{name}"] = float(g.max())
        m[f"acc_p99_{name}"] = _q(g, 99)
    core = acc[:, [j for n in POP_GROUPS for j in ACCEL_GROUPS[n]]].max(1) if len(acc) else np.zeros(0)
    m["acc_peak_core"] = float(core.max()) if len(core) else 0.0
    m["pop_threshold"] = float(pop_threshold)
    m["pop_frames"] = int(np.sum(core > pop_threshold))
    m["pop_frame_list"] = (np.flatnonzero(core > pop_threshold) + 1).tolist()

    lean = trunk_lean_deg(joints)
    pad = LEAN_PAD_S * fps
    tr = transitions(joints[:, 0, 2], fps)
    for kind, spans in tr.items():
        m[f"{kind}_count"] = len(spans)
        m[f"{kind}_s"] = [float((e - s) / fps) for s, e in spans]
        m[f"{kind}_lean_deg"] = [float(lean[max(0, int(np.floor(s - pad))):min(t, int(np.ceil(e + pad)) + 1)].max())
                                 for s, e in spans]
        m[f"{kind}_frames"] = [[round(s, 2), round(e, 2)] for s, e in spans]

    ext = neck_extension_deg(joints)
    downs = tr["sit_down"]
    if events and events.get("sit_start", -1) >= 0 and events.get("seated", -1) >= 0:
        stand_w = np.arange(0, events["sit_start"])
        end = events.get("stand_start", -1)
        seat_w = np.arange(events["seated"], end if end is not None and end > events["seated"] else t)
    elif downs:
        s, e = downs[0]
        stand_w = np.arange(0, int(np.floor(s)))
        ups = [u for u in tr["stand_up"] if u[0] > e]
        seat_w = np.arange(int(np.ceil(e)), int(np.floor(ups[0][0])) if ups else t)
    else:
        stand_w = seat_w = np.arange(0)
    if len(stand_w) and len(seat_w):
        base = float(np.median(ext[stand_w]))
        m["head_trunk_change_deg"] = float(np.median(ext[seat_w])) - base
        m["head_trunk_change_max_deg"] = float(np.max(np.abs(ext[seat_w] - base)))
    else:
        m["head_trunk_change_deg"] = m["head_trunk_change_max_deg"] = float("nan")

    m["min_elbow_flexion_deg"] = float(elbow_flexion_deg(joints).min())

    foot_h = FOOT_JOINT_HEIGHT_FRACTION * height
    _, left = _forward_left(joints)
    sep = np.sum((joints[:, J["L_Ankle"]] - joints[:, J["R_Ankle"]]) * left, -1)
    low = (joints[:, [J["L_Foot"], J["R_Foot"]], 2] - floor_z < foot_h + ANKLE_CROSS_LIFT).all(1)
    m["ankle_cross_frames"] = int(np.sum((sep < 0) & low))
    m["ankle_cross_depth_cm"] = float(max(0.0, -sep[low].min()) * 100) if low.any() else 0.0
    dist = np.linalg.norm(joints[:, J["L_Ankle"]] - joints[:, J["R_Ankle"]], axis=-1)
    m["min_ankle_distance_cm"] = float(dist[low].min() * 100) if low.any() else float("nan")

    planted = planted_feet(joints, fps, height, floor_z)
    speeds = foot_skating(joints, planted, fps) * 100
    m["planted_speed_median_cms"] = _q(speeds, 50)
    m["planted_speed_p95_cms"] = _q(speeds, 95)
    m["planted_share"] = float(planted.mean())
    m["foot_below_floor_cm"] = float(max(0.0, (foot_h - (joints[:, [J["L_Foot"], J["R_Foot"]], 2] - floor_z)).max())
                                     * 100)

    f = _as_sdf(sdf)
    if f is not None:
        m["seat_sinking_cm"] = float(capsule_depths(joints, height, f, SEAT_CAPSULES).max() * 100)
        m["knee_foot_penetration_cm"] = float(capsule_depths(joints, height, f, LEG_CAPSULES).max() * 100)
        m["hand_penetration_cm"] = float(capsule_depths(joints, height, f, HAND_CAPSULES).max() * 100)
    return m
