"""The contact lock: IK after the networks that pins each palm on its contact while the hand is in
contact, and each foot where it landed while its contact label is on (off when measuring the raw
networks, on by default for artists).

A hand is in contact by its local phase (ControlNet's, 1 = on the contact), by the palm already
being near the contact, or by the body being seated: the weight is the largest of the three,
released where the pose brings the palm to the face (a seated style), and eased in and out over
BLEND_FRAMES or more so no pin pops. The palm goes to the contact lifted a palm radius off the
surface. The arm is solved with the same two-bone IK as the capture synthesis (shoulder -> elbow
-> wrist, the elbow kept in the arm's current bending plane) but never straighter than
MIN_ELBOW_FLEXION; the hand keeps its world orientation. A contact beyond that reach is shared
(issue 12) by the collar (<= MAX_COLLAR) and a lean spread over the spine (<= MAX_LEAN, the neck
turning half of it back); what is left is not reached: a stretched arm and a pitched trunk read
worse than a hand a few centimetres short.
"""

from __future__ import annotations

import numpy as np

from .ik import two_bone_ik
from .labels import FOOT_HEIGHT_MARGIN
from .metrics import Sdf, capsule_samples
from .motion_quality import PLANTED_MAX_SPEED, capsule_depths
from .skeleton import (
    CAPSULES,
    JOINT_INDEX,
    PARENTS,
    Body,
    axis_angle_to_matrix,
    forward_kinematics,
    global_to_local,
    smoothstep,
)

ARMS = (("L_Shoulder", "L_Elbow", "L_Wrist", "L_Hand"), ("R_Shoulder", "R_Elbow", "R_Wrist", "R_Hand"))
PHASE_ON = (0.3, 0.7)          # hand phase: weight 0 at the first, 1 at the second (ControlNet peaks ~0.8)
NEAR_ON = (0.20, 0.08)         # m from the contact: weight 0 at the first, 1 at the second
SIT_ON = (0.3, 0.9)            # sit phase: the hands reach for their contacts as the hips go down
SMOOTH_FRAMES = 9


def _ramp(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return smoothstep((x - lo) / (hi - lo))


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(T, 3, 3) smallest rotations taking unit vectors a onto b, batched (Rodrigues)."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    v = np.cross(a, b)
    c = np.sum(a * b, -1)
    k = np.zeros((len(a), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    k = k - np.swapaxes(k, 1, 2)
    scale = 1.0 / np.maximum(1.0 + c, 1e-9)
    return np.eye(3)[None] + k + (k @ k) * scale[:, None, None]


BLEND_FRAMES = 12             # a pin eases in and out over at least this many frames (0.4 s)


def _ease(raw: np.ndarray, frames: int = BLEND_FRAMES) -> np.ndarray:
    """Widen a (T,) weight so it never changes faster than 1/frames per frame: a dilation by a
    flat-topped cone (w[t] = max_k raw[t+k] - max(0, |k| - pad)/frames) turns every step into a
    ramp that starts before it, then Hann smoothing over 2 pad + 1 frames rounds the ramp's ends.
    The flat top is as wide as the smoothing, so every frame of full contact stays exactly 1 and
    the result is never below `raw`."""
    pad = SMOOTH_FRAMES // 2
    w = raw.copy()
    for k in range(1, min(len(raw), frames + pad + 1)):
        drop = max(0, k - pad) / frames
        w[:-k] = np.maximum(w[:-k], raw[k:] - drop)
        w[k:] = np.maximum(w[k:], raw[:-k] - drop)
    return np.maximum(_smooth(w, SMOOTH_FRAMES), raw)


def contact_weights(joints: np.ndarray, hand_phase: np.ndarray, contacts: np.ndarray,
                    sit_phase: np.ndarray | None = None) -> np.ndarray:
    """(T, 2) how strongly each palm is pinned to its contact (0 for a hand without one).
    `sit_phase` (T,) is the sit-down / stand-up phase (0 standing, 1 seated; 0 while walking): the
    contacts are what the person holds while seated, so a seated hand is pinned even where
    ControlNet's phase stays low. A palm the pose brings to the face (a seated style such as
    chin_on_hand) is released, so the style shows. Every weight eases in and out over
    BLEND_FRAMES or more, so switching a pin never pops the arm."""
    w = np.zeros((len(joints), 2))
    head = joints[:, JOINT_INDEX["Head"]]
    for h, arm in enumerate(ARMS):
        if np.isnan(contacts[h]).any():
            continue
        palm = joints[:, JOINT_INDEX[arm[3]]]
        dist = np.linalg.norm(palm - contacts[h], axis=-1)
        raw = np.maximum(_ramp(hand_phase[:, h], *PHASE_ON), _ramp(-dist, -NEAR_ON[0], -NEAR_ON[1]))
        if sit_phase is not None:
            raw = np.maximum(raw, _ramp(np.asarray(sit_phase, float), *SIT_ON))
        face = np.linalg.norm(palm - head, axis=-1)
        release = _ramp(-face, -FACE_RELEASE[0], -FACE_RELEASE[1])
        if sit_phase is not None:
            seated = np.asarray(sit_phase, float) >= 0.999
            release = np.maximum(release, seated * _ramp(palm[:, 2] - contacts[h, 2], *LIFT_RELEASE))
        raw = raw * (1.0 - release)
        w[:, h] = _ease(raw)
    return w


LEGS = (("L_Hip", "L_Knee", "L_Ankle", "L_Foot"), ("R_Hip", "R_Knee", "R_Ankle", "R_Foot"))
FOOT_BLEND = 4                 # frames to ease a foot lock in and out
REPLANT = 0.12                 # m: a foot the networks move this far from its pin is planted anew there,
REPLANT_PELVIS_SPEED = 0.3     # m/s: while the body moves this fast (rising, walking; never sitting still)


def _while_on_the_floor(on: np.ndarray, low: np.ndarray) -> np.ndarray:
    """(T,) contact runs `on` grown over the frames next to them where the foot is still `low`
    (on the floor and slower than a swing, as the motion report counts a planted foot). The
    networks' contact label, like the capture's, needs a foot slower than 15 cm/s as well as a low
    one, so it turns on a few frames after the foot touches down and off before it lifts: eased
    in and out there, the foot slid 15-50 cm/s along the floor at every step (most of the
    planted-foot p95 on the fixed scenes, session 11)."""
    out = on.copy()
    for a, b in _runs(on):
        while a > 0 and low[a - 1] and not out[a - 1]:
            a -= 1
            out[a] = True
        while b < len(on) and low[b] and not out[b]:
            out[b] = True
            b += 1
    return out


def foot_targets(joints: np.ndarray, foot_contact: np.ndarray, floor_z: float, released: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Where each foot (ball) is pinned while its contact label is on: where it was when the
    contact began, on the floor; (T, 2, 3) targets and (T, 2) weights easing in and out. Where the
    networks move a labelled foot more than REPLANT from its pin (pulling the feet back under the
    body to stand up), the pin eases out, the foot follows them for 2 FOOT_BLEND frames and is
    pinned anew: holding it would leave the feet half a metre in front of a standing body. Only
    while the pelvis moves (REPLANT_PELVIS_SPEED): a still, seated body keeps its feet pinned.

    Two pins of one foot closer than 2 FOOT_BLEND free frames share the gap (the first eases out
    over its first half, the next in over the rest): overlapping, the next pin's ease-in took the
    frames of the last one's ease-out and the foot jumped 55 cm to its next spot in one frame (a
    4-frame step of the networks' in a turn; 526 m/s² in one of 120 evaluation clips, session 9).
    Pins grow over the frames next to them where the foot is still on the floor
    (`_while_on_the_floor`), except into `released` (T, 2) frames, where a pin was let go."""
    t = len(joints)
    targets = np.zeros((t, 2, 3))
    weights = np.zeros((t, 2))
    pelvis_speed = np.linalg.norm(np.gradient(joints[:, 0], axis=0), axis=-1) * 30.0 if t > 1 else np.zeros(t)
    for f, leg in enumerate(LEGS):
        j = JOINT_INDEX[leg[3]]
        speed = np.linalg.norm(np.gradient(joints[:, j, :2], axis=0), axis=-1) * 30.0 if t > 1 else np.zeros(t)
        low = (joints[:, j, 2] - floor_z < FOOT_HEIGHT_MARGIN) & (speed < PLANTED_MAX_SPEED)
        if released is not None:
            low &= ~released[:, f]
        on = _while_on_the_floor(np.asarray(foot_contact[:, f], bool), low)
        pins: list[tuple[int, int, np.ndarray]] = []      # (first frame, first frame after, spot)
        k = 0
        while k < t:
            if not on[k]:
                k += 1
                continue
            spot = joints[k, j].copy()
            spot[2] = floor_z
            end = k
            while end < t and on[end] and (np.linalg.norm(joints[end, j, :2] - spot[:2]) < REPLANT
                                           or pelvis_speed[end] < REPLANT_PELVIS_SPEED):
                end += 1
            pins.append((k, end, spot))
            drifted = end < t and on[end]
            k = end + 2 * FOOT_BLEND + 2 if drifted else end  # re-plant after a short free stretch
        for i, (k, end, spot) in enumerate(pins):
            gap_before = k - pins[i - 1][1] if i > 0 else FOOT_BLEND * 2
            gap_after = pins[i + 1][0] - end if i + 1 < len(pins) else FOOT_BLEND * 2
            lo = max(0, k - min(FOOT_BLEND, gap_before // 2))
            hi = min(t, end + min(FOOT_BLEND, gap_after - gap_after // 2))
            targets[lo:hi, f] = spot
            frames = np.arange(lo, hi)
            ramp = np.minimum(np.clip((frames - lo + 1) / (k - lo + 1), 0, 1),
                              np.clip((hi - frames) / (hi - end + 1), 0, 1))
            weights[lo:hi, f] = np.maximum(weights[lo:hi, f], smoothstep(ramp))
    return targets, weights


def _pin_limb(glob: np.ndarray, joints: np.ndarray, body: Body, chain: tuple[str, str, str, str],
              end_targets: np.ndarray, on: np.ndarray, default_pole: np.ndarray, reach: float = 0.9995,
              soft: float | None = None) -> None:
    """Turn the chain's two bones (in `glob`, in place) so its end joint (palm, ball of the foot)
    lands on `end_targets` for the frames `on`, the last segment keeping its world orientation.
    The bending plane is the limb's current one, leaning on `default_pole` (T, 3) as the limb
    straightens, so a nearly straight limb does not flip its elbow or knee between frames."""
    s, e, w, p = (JOINT_INDEX[n] for n in chain)
    wrist_target = end_targets - (joints[on, p] - joints[on, w])
    pole = joints[on, e] - 0.5 * (joints[on, s] + joints[on, w]) + 0.03 * default_pole[on]
    mid, end, _ = two_bone_ik(joints[on, s], wrist_target, body.bone_length(chain[1]), body.bone_length(chain[2]),
                              pole, reach=reach, soft=soft)
    up = _align(joints[on, e] - joints[on, s], mid - joints[on, s])
    fore_old = (up @ (joints[on, w] - joints[on, e])[..., None])[..., 0]
    fore = _align(fore_old, end - mid)
    glob[on, e] = fore @ up @ glob[on, e]
    glob[on, s] = up @ glob[on, s]


def _body_frame(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward and left ground directions of the hips, per frame."""
    left = joints[:, JOINT_INDEX["L_Hip"]] - joints[:, JOINT_INDEX["R_Hip"]]
    left[:, 2] = 0.0
    left /= np.maximum(np.linalg.norm(left, axis=-1, keepdims=True), 1e-9)
    return np.cross(left, np.array([0.0, 0.0, 1.0])), left


# The reach is shared (issue 12): the elbow never straightens past MIN_ELBOW_FLEXION, the collar
# raises / protracts the shoulder by at most MAX_COLLAR, and the spine bends by at most MAX_LEAN
# (spread over Spine1-3, the lumbar joint sitting on the pelvis first; the trunk's pelvis->neck
# line then leans at most about 9 degrees more, issue 12's limit being 10); a contact beyond all of
# that is not reached (the palm stops short) rather than breaking the pose.
MIN_ELBOW_FLEXION = np.radians(15.0)
REACH_AIM = 0.98               # of the reach at the elbow limit: where the trunk and collar bring the wrist
MAX_LEAN = np.radians(16.0)    # of spine rotation: the pelvis->neck line turns about 9 degrees
MAX_COLLAR = np.radians(15.0)
SPINE_SHARE = (("Spine1", 0.4), ("Spine2", 0.3), ("Spine3", 0.3))
HEAD_KEEP = 0.5                # share of the trunk's lean the neck turns back (1 cranes the neck)
TRUNK_SMOOTH = 15              # frames: the lean and collar follow the contacts smoothly (no pops)
PALM_RADIUS_FRACTION = CAPSULES[-1][2]   # of body height: the palm's half thickness above a surface
# A hand the pose brings to the face, or (seated) far above its contact, is a style's gesture
# (chin_on_hand puts the palm about 0.3 m from the Head joint and 0.5-0.7 m above a seat contact).
FACE_RELEASE = (0.45, 0.33)    # m palm-head: released from the first to the second
LIFT_RELEASE = (0.30, 0.45)    # m palm above its contact while seated


def arm_reach(body: Body, arm: tuple[str, str, str, str]) -> float:
    """Shoulder-to-wrist distance with the elbow at MIN_ELBOW_FLEXION."""
    u, f = body.bone_length(arm[1]), body.bone_length(arm[2])
    return float(np.sqrt(u * u + f * f + 2 * u * f * np.cos(MIN_ELBOW_FLEXION)))


def palm_targets(contacts: np.ndarray, height: float, sdf: Sdf | None = None) -> np.ndarray:
    """(2, 3) where the palms are pinned: each contact moved out of the chair by a palm radius
    along the distance field's gradient (up when no field is given: contacts are on top faces), so
    a pinned hand rests on the surface instead of inside it."""
    c = np.asarray(contacts, float).copy()
    r = PALM_RADIUS_FRACTION * height
    ok = ~np.isnan(c).any(-1)
    if not ok.any():
        return c
    if sdf is None:
        c[ok, 2] += r
        return c
    c[ok] = push_out(c[ok], sdf, r)
    return c


def _normals(sdf: Sdf, points: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """(N, 3) unit outward normals of the distance field at `points` (N, 3), by central differences
    (zero where the field is flat)."""
    g = np.stack([(sdf(points + eps * np.eye(3)[k]) - sdf(points - eps * np.eye(3)[k])) / (2 * eps)
                  for k in range(3)], -1)
    return g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-9)


def push_out(points: np.ndarray, sdf: Sdf, radius: float, steps: int = 3) -> np.ndarray:
    """(N, 3) points moved out of the chair along the distance field's gradient until they are at
    least `radius` from its surface (points already that far stay where they are)."""
    p = np.asarray(points, float).copy()
    for _ in range(steps):
        d = sdf(p)
        bad = d < radius
        if not bad.any():
            break
        p[bad] = p[bad] + (radius - d[bad])[:, None] * _normals(sdf, p[bad])
    return p


def _smooth(x: np.ndarray, frames: int) -> np.ndarray:
    """Hann smoothing along axis 0 (edge padded)."""
    if frames < 3 or len(x) < 2:
        return x
    k = np.hanning(frames + 2)[1:-1]
    k /= k.sum()
    pad = frames // 2
    xp = np.pad(x, [(pad, pad)] + [(0, 0)] * (x.ndim - 1), mode="edge")
    return np.stack([np.convolve(xp[:, i], k, mode="valid") for i in range(x.shape[1])], 1) if x.ndim == 2 else \
        np.convolve(xp, k, mode="valid")


def _rotate_subtree(glob: np.ndarray, root: int, rot: np.ndarray) -> None:
    """Turn joint `root` and everything below it by world rotations rot (T, 3, 3), in place."""
    below = [j for j in range(len(PARENTS)) if _descends(j, root)]
    glob[:, below] = rot[:, None] @ glob[:, below]


def _needed_angle(pivot: np.ndarray, point: np.ndarray, target: np.ndarray, reach: float,
                  cap: float) -> tuple[np.ndarray, np.ndarray]:
    """The smallest rotation (angle <= cap, axis) about `pivot` that brings `point` within `reach`
    of `target` (or as close as the cap allows), per frame."""
    a, t = point - pivot, target - pivot
    ax = np.cross(a, t)
    ax /= np.maximum(np.linalg.norm(ax, axis=-1, keepdims=True), 1e-12)
    lo, hi = np.zeros(len(a)), np.full(len(a), cap)
    for _ in range(20):
        mid = 0.5 * (lo + hi)
        moved = (axis_angle_to_matrix(ax * mid[:, None]) @ a[..., None])[..., 0]
        ok = np.linalg.norm(moved - t, axis=-1) <= reach
        hi, lo = np.where(ok, mid, hi), np.where(ok, lo, mid)
    far = np.linalg.norm(a - t, axis=-1) > reach
    return np.where(far, hi, 0.0), ax


def _share_reach(glob: np.ndarray, joints: np.ndarray, body: Body, targets: np.ndarray,
                 weights: np.ndarray) -> np.ndarray:
    """Lean the spine and raise the collars (in `glob`, in place) where a pinned palm target is
    beyond the arm's reach at its elbow limit; returns the (T,) lean angle. The lean is the blend
    of both hands' needs weighted by need (no switching between hands), smoothed over time."""
    pivot = joints[:, JOINT_INDEX["Spine1"]]
    rotvec = np.zeros((len(glob), 3))
    total = np.zeros(len(glob))
    for h, arm in enumerate(ARMS):
        if np.isnan(targets[h]).any():
            continue
        hand = joints[:, JOINT_INDEX[arm[3]]] - joints[:, JOINT_INDEX[arm[2]]]
        wrist_t = targets[h] - hand
        need, ax = _needed_angle(pivot, joints[:, JOINT_INDEX[arm[0]]], wrist_t, REACH_AIM * arm_reach(body, arm),
                                 MAX_LEAN)
        need = need * weights[:, h]
        rotvec += need[:, None] * need[:, None] * ax
        total += need
    rotvec = _smooth(rotvec / np.maximum(total, 1e-9)[:, None], TRUNK_SMOOTH)
    angle = np.linalg.norm(rotvec, axis=-1)
    rotvec *= (np.minimum(angle, MAX_LEAN) / np.maximum(angle, 1e-12))[:, None]
    if angle.max() > 1e-6:
        done = 0.0
        for name, share in SPINE_SHARE:     # rotations at Spine1, 2, 3 compose to the full lean
            _rotate_subtree(glob, JOINT_INDEX[name], axis_angle_to_matrix(rotvec * share))
            done += share
        head = JOINT_INDEX["Neck"]
        _rotate_subtree(glob, head, axis_angle_to_matrix(-HEAD_KEEP * done * rotvec))
    return np.minimum(angle, MAX_LEAN)


def _raise_collars(glob: np.ndarray, joints: np.ndarray, body: Body, targets: np.ndarray,
                   weights: np.ndarray) -> None:
    """Turn each collar (at most MAX_COLLAR) so a shoulder out of reach of its wrist target moves
    towards it, smoothed over time (in `glob`, in place)."""
    for h, arm in enumerate(ARMS):
        if np.isnan(targets[h]).any() or not (weights[:, h] > 1e-4).any():
            continue
        collar = JOINT_INDEX[arm[0].replace("Shoulder", "Collar")]
        hand = joints[:, JOINT_INDEX[arm[3]]] - joints[:, JOINT_INDEX[arm[2]]]
        need, ax = _needed_angle(joints[:, collar], joints[:, JOINT_INDEX[arm[0]]], targets[h] - hand,
                                 REACH_AIM * arm_reach(body, arm), MAX_COLLAR)
        rotvec = _smooth(need[:, None] * weights[:, h, None] * ax, TRUNK_SMOOTH)
        if np.abs(rotvec).max() > 1e-9:
            _rotate_subtree(glob, collar, axis_angle_to_matrix(rotvec))


def _descends(j: int, ancestor: int) -> bool:
    while j >= 0:
        if j == ancestor:
            return True
        j = int(PARENTS[j])
    return False


SEAT_CAPSULES = frozenset({("L_Hip", "R_Hip"), ("Pelvis", "Spine2"), ("L_Hip", "L_Knee"), ("R_Hip", "R_Knee")})
SEAT_TOLERANCE = 0.005         # m: a seated pelvis or thigh capsule may rest this far into the seat
SEAT_LIFT_FRAMES = 20          # frames: the seat lift changes by at most its peak over this many per frame
SEAT_ON = (0.2, 0.6)           # sit phase: the lift comes in between these (the hips reach the seat late)


def seat_lift(joints: np.ndarray, height: float, sdf: Sdf, seated: np.ndarray) -> np.ndarray:
    """(T,) how far (m) to raise the body so its pelvis and thigh capsules rest on the seat instead
    of inside it (issue 12: the raw networks sink 1.4-9 cm, the capture's own sitters 3-4 cm at its
    pelvis clearance; this is post-processing, the raw figure is reported beside it). `seated` (T,)
    in [0, 1] gates it (the sit phase: only a sitting body is lifted). Never below what each frame
    needs (within SEAT_TOLERANCE), eased so it changes smoothly (no pop). Only points under a
    surface facing up count (within 60° of up: a seat, its front edge); walls are `back_push`'s."""
    pts, radii, names = capsule_samples(joints, height)
    ids = [i for i, n in enumerate(names) if n in SEAT_CAPSULES]
    pts, radii = pts[:, ids], radii[ids]
    lift = np.zeros(len(joints))
    for _ in range(3):      # a lift changes what the seat's edges see: settle it
        moved = pts + np.array([0.0, 0.0, 1.0]) * lift[:, None, None, None]
        depth = np.maximum(radii[None, :, None] - sdf(moved), 0.0)
        inside = depth > 0
        if inside.any():    # only under surfaces that face up: lifting does not leave a backrest or an armrest's side
            depth[inside] *= _normals(sdf, moved[inside])[:, 2] >= 0.5
        lift = lift + np.maximum(depth.max(axis=(1, 2)) - SEAT_TOLERANCE, 0.0) * seated
    peak = float(lift.max())
    if peak < 1e-6:
        return np.zeros(len(joints))
    return _ease(lift / peak, SEAT_LIFT_FRAMES) * peak


BACK = ("Pelvis", "Spine2")       # the lower back: the capsule a backrest can take in


def back_push(joints: np.ndarray, height: float, sdf: Sdf, seated: np.ndarray) -> np.ndarray:
    """(T, 3) how far (m) to move the seated body forward, horizontally, so its lower back rests on
    the backrest instead of inside it (the networks lean back into it: heldout_003's lower back went
    2.7 cm in raw, 2.0 after the seat lift, session 11). Only where the deepest point's surface is
    a wall (its normal mostly horizontal), `seated` of the way, eased like the seat lift (no pop).
    After `seat_lift`, on the lifted pose."""
    pts, radii, names = capsule_samples(joints, height)
    i = names.index(BACK)
    p, r = pts[:, i], radii[i]
    push = np.zeros((len(joints), 3))
    for _ in range(2):
        moved = p + push[:, None]
        depth = r - sdf(moved)                                     # (T, K)
        k = depth.argmax(1)
        grad = _normals(sdf, moved[np.arange(len(p)), k])
        flat = np.linalg.norm(grad[:, :2], axis=-1)
        wall = flat > 0.7
        way = np.zeros_like(grad)
        way[:, :2] = grad[:, :2] / np.maximum(flat, 1e-9)[:, None]
        more = np.maximum(depth.max(1) - SEAT_TOLERANCE, 0.0) * wall * np.clip(seated, 0.0, 1.0)
        push = push + way * more[:, None]
    size = np.linalg.norm(push, axis=-1)
    peak = float(size.max())
    if peak < 1e-6:
        return np.zeros((len(joints), 3))
    way = _smooth(push, SMOOTH_FRAMES)
    way /= np.maximum(np.linalg.norm(way, axis=-1, keepdims=True), 1e-12)
    return way * (_ease(size / peak, SEAT_LIFT_FRAMES) * peak)[:, None]


def lock_contacts(local_rot: np.ndarray, pelvis: np.ndarray, body: Body, contacts: np.ndarray,
                  weights: np.ndarray, foot_contact: np.ndarray | None = None, sdf: Sdf | None = None,
                  seated: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pin the palms (and, with `foot_contact` (T, 2), the feet): returns new local rotations
    (T, 24, 3, 3) and world joints (T, 24, 3). `weights` (T, 2) from `contact_weights`; the palm
    goes `weight` of the way to its target (`palm_targets`: the contact lifted off the surface by
    a palm radius, along `sdf`'s gradient when a world distance function is given); the reach is
    shared by collar, spine and elbow within their limits; a foot in contact stays where it landed
    (pushed out of the chair when `sdf` says it landed inside). With `seated` (T,) weights and an
    `sdf`, the body is first raised out of the seat (`seat_lift`, on the pose before the pins), the
    pins then solved on it. One round: the feet staying on the floor turn the thighs down as the
    hips rise, and lifting again for the thighs diverged (8-12 cm, measured on the fixed scenes)."""
    glob, joints = forward_kinematics(local_rot, pelvis, body.offsets)
    if seated is not None and sdf is not None:
        lift = np.outer(seat_lift(joints, body.height, sdf, seated), [0.0, 0.0, 1.0])
        pelvis, joints = pelvis + lift, joints + lift[:, None]          # a raised pelvis raises every joint
        push = back_push(joints, body.height, sdf, seated)
        pelvis, joints = pelvis + push, joints + push[:, None]
    glob = glob.copy()
    targets = palm_targets(contacts, body.height, sdf)
    if (weights > 1e-4).any():
        _share_reach(glob, joints, body, targets, weights)
        glob, joints = forward_kinematics(global_to_local(glob), pelvis, body.offsets)
        glob = glob.copy()
        _raise_collars(glob, joints, body, targets, weights)
        glob, joints = forward_kinematics(global_to_local(glob), pelvis, body.offsets)
        glob = glob.copy()
    fwd, left = _body_frame(joints)
    for h, arm in enumerate(ARMS):
        on = weights[:, h] > 1e-4
        if on.any():
            palm = joints[on, JOINT_INDEX[arm[3]]]
            out = left * (1.0 if h == 0 else -1.0)
            pole = np.array([0.0, 0.0, -1.0]) + 0.5 * out - 0.3 * fwd     # elbows down, out and back
            reach = arm_reach(body, arm) / (body.bone_length(arm[1]) + body.bone_length(arm[2]))
            goal = palm + weights[on, h, None] * (targets[h] - palm)
            if sdf is not None:     # on the way to the contact too, the palm never goes into the chair
                goal = push_out(goal, sdf, PALM_RADIUS_FRACTION * body.height)
            _pin_limb(glob, joints, body, arm, goal, on, pole, reach=reach, soft=REACH_AIM * reach)
    if foot_contact is not None:
        _pivot_feet(glob, joints, fwd, body.rest_joints[JOINT_INDEX["L_Foot"], 2])
        glob, joints = forward_kinematics(global_to_local(glob), pelvis, body.offsets)
        contact = np.asarray(foot_contact, bool)
        pinned_glob, pinned, fw = _pin_feet(glob.copy(), joints, body, pelvis, contact, fwd, left, sdf, seated)
        if sdf is not None:
            # A pin whose shin the pose takes into the chair (the body turning and backing onto the
            # seat over a foot held where it landed; not yet sitting) lets go there and the foot is
            # planted anew.
            standing = np.ones(len(joints), bool) if seated is None else np.asarray(seated) < 0.5
            stuck = np.stack([(_lower_leg_depth(pinned, leg, body.height, sdf, from_knee=0.3)[0] > PIN_INTO_CHAIR)
                              & (fw[:, f] > 1e-4) & standing for f, leg in enumerate(LEGS)], 1)
            released = np.zeros_like(contact)
            if stuck.any():
                for f in range(2):
                    for a, b in _runs(stuck[:, f]):
                        released[max(0, a - FOOT_BLEND):b + FOOT_BLEND, f] = True
                pinned_glob, pinned, fw = _pin_feet(glob.copy(), joints, body, pelvis, contact & ~released, fwd,
                                                    left, sdf, seated, released)
            if seated is not None:
                hover = _toe_rest(joints, pinned, body, sdf, np.asarray(seated, float))
                if hover.max() > 1e-4:
                    pinned_glob, pinned, fw = _pin_feet(glob.copy(), joints, body, pelvis, contact & ~released, fwd,
                                                        left, sdf, seated, released, hover)
        glob, joints = pinned_glob, pinned
        if sdf is not None:
            _free_feet_out_of_chair(glob, joints, body, fw, sdf, fwd)
            # Turning the leg moves the deepest point about as far as asked, but the next one may
            # come in: once more on the turned pose.
            glob, joints = forward_kinematics(global_to_local(glob), pelvis, body.offsets)
            glob = glob.copy()
            _free_feet_out_of_chair(glob, joints, body, fw, sdf, fwd)
    local = global_to_local(glob)
    _, new_joints = forward_kinematics(local, pelvis, body.offsets)
    return local, new_joints


PIN_INTO_CHAIR = 0.01          # m: a pinned leg's shin or foot this deep in the chair ends the pin there
TOE_REST = 0.03                # m: a seated ball of the foot may rise this far off the floor (the toes,
                               # pointing down at MAX_TIPTOE, still reach it)
THIGHS = (("L_Hip", "L_Knee"), ("R_Hip", "R_Knee"))


def _thigh_depths(joints: np.ndarray, height: float, sdf: Sdf) -> np.ndarray:
    """(T, 2) how deep each thigh capsule is inside the chair (m, >= 0), as the motion report measures it."""
    return np.stack([capsule_depths(joints, height, sdf, frozenset({n})) for n in THIGHS], 1)


def _toe_rest(lifted: np.ndarray, pinned: np.ndarray, body: Body, sdf: Sdf, seated: np.ndarray) -> np.ndarray:
    """(T, 2) how far each seated foot's pin rises off the floor, where pulling the ball of the foot
    down to the floor (from the seat-lifted pose `lifted` to the `pinned` one) took that leg's thigh
    into the seat's front edge: a sitter on a seat too high for the legs rests on the toes. The rise
    undoes the share of the pin's drop that sank the thigh (the thigh sinks about in proportion),
    at most TOE_REST, and only as far as the shin and foot stay out of the chair; eased over
    SEAT_LIFT_FRAMES (no pop; the ease may reach a few frames where the shin test said less), then
    `seated` of the way (never while the body stands). On the fixed scenes the pins sank the thighs
    1.5-2.4 cm into a stool's and an armchair's front (session 11)."""
    before = _thigh_depths(lifted, body.height, sdf)
    after = _thigh_depths(pinned, body.height, sdf)
    sunk = after - np.maximum(before, SEAT_TOLERANCE)
    feet = [JOINT_INDEX["L_Foot"], JOINT_INDEX["R_Foot"]]
    drop = np.maximum(lifted[:, feet, 2] - pinned[:, feet, 2], 0.0)
    share = np.clip(sunk / np.maximum(after - before, 1e-6), 0.0, 1.0) * (sunk > 0)
    hover = np.minimum(share * drop, TOE_REST)
    for f, leg in enumerate(LEGS):
        # Not where raising the shin and foot takes them into the chair (a foot tucked under an
        # armchair's front): the largest share of the rise that keeps them as deep as they were.
        if hover[:, f].max() < 1e-6:
            continue
        lower = [JOINT_INDEX[n] for n in leg[1:]]               # knee, ankle, ball: they rise together
        depth = _lower_leg_depth(pinned, leg, body.height, sdf)[0]
        fits = np.zeros(len(hover))
        for frac in (0.25, 0.5, 0.75, 1.0):
            raised = pinned.copy()
            raised[:, lower, 2] += frac * hover[:, f, None]
            clear = _lower_leg_depth(raised, leg, body.height, sdf)[0] <= depth + 1e-3
            fits = np.where(clear & (fits == frac - 0.25), frac, fits)
        hover[:, f] *= fits
    for f in range(2):
        peak = float(hover[:, f].max())
        if peak > 1e-6:
            hover[:, f] = _ease(hover[:, f] / peak, SEAT_LIFT_FRAMES) * peak
    return hover * np.clip(seated, 0.0, 1.0)[:, None]          # eased, then never where the body stands


def _pin_feet(glob: np.ndarray, joints: np.ndarray, body: Body, pelvis: np.ndarray, foot_contact: np.ndarray,
              fwd: np.ndarray, left: np.ndarray, sdf: Sdf | None, seated: np.ndarray | None,
              released: np.ndarray | None = None, hover: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The feet's pins (`lock_contacts`) on `glob` (in place) and `joints` (the pose before them):
    returns the pinned global rotations, joints (after FK) and the (T, 2) pin weights (0 where
    the foot steps from one pin to the next: a leg in a step is free to be turned out of the chair)."""
    floor = body.rest_joints[JOINT_INDEX["L_Foot"], 2]
    targets_f, fw = foot_targets(joints, foot_contact, floor, released)
    if seated is not None:
        targets_f = _seat_the_feet(joints, targets_f, fw, np.asarray(seated, float))
    if sdf is not None:
        targets_f = _out_of_chair(targets_f, sdf, CAPSULES[10][2] * body.height)
    standing = None if seated is None else np.asarray(seated) < 1e-4
    targets_f = _keep_feet_apart(joints, targets_f, fw, left, floor, standing)
    lifted = None if seated is None or sdf is None else np.asarray(seated) > 1e-4      # the seat lift's frames
    targets_f, fw, stepping = _step_between_pins(joints, targets_f, fw, left, floor, lifted)
    targets_f, fw = _swing_apart(joints, targets_f, fw, left, floor, stepping)
    joints = joints.copy()
    for f, leg in enumerate(LEGS):
        on = fw[:, f] > 1e-4
        if on.any():
            ball = joints[on, JOINT_INDEX[leg[3]]]
            goal = ball + fw[on, f, None] * (targets_f[on, f] - ball)
            if seated is not None:
                _tiptoe(glob, joints, leg, goal, on, np.asarray(seated, float)[on])
            if hover is not None:   # a seated foot resting on its toes (`_toe_rest`), pointing as on the floor
                goal[:, 2] += fw[on, f] * hover[on, f]
            _pin_limb(glob, joints, body, leg, goal, on, fwd)
    glob, joints = forward_kinematics(global_to_local(glob), pelvis, body.offsets)
    return glob.copy(), joints, np.where(stepping, 0.0, fw)     # a stepping foot is not held


def _lower_leg_depth(joints: np.ndarray, leg: tuple[str, str, str, str], height: float, sdf: Sdf,
                     from_knee: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(T,) how deep the shank and foot capsules (knee -> ankle -> ball) are inside the chair, and
    (T, 3) the deepest point of each frame; `from_knee`: the share of the shank next to the knee left
    out (a seated calf rests against the seat's front edge)."""
    k, a, b = (JOINT_INDEX[n] for n in leg[1:])
    u = np.linspace(from_knee, 1.0, 5)[None, :, None]
    w = np.linspace(0.0, 1.0, 5)[None, 1:, None]
    pts = np.concatenate([joints[:, k, None] + u * (joints[:, a, None] - joints[:, k, None]),
                          joints[:, a, None] + w * (joints[:, b, None] - joints[:, a, None])], 1)
    radius = np.array([CAPSULES[8][2]] * 5 + [CAPSULES[10][2]] * 4) * height
    depth = radius[None] - sdf(pts)
    deepest = depth.argmax(1)
    return np.maximum(depth.max(1), 0.0), pts[np.arange(len(pts)), deepest]


def _free_feet_out_of_chair(glob: np.ndarray, joints: np.ndarray, body: Body, fw: np.ndarray, sdf: Sdf,
                            fwd: np.ndarray) -> None:
    """A leg no pin holds (the networks' own steps) whose shin or foot goes into the chair is turned
    at the hip (the whole leg) so its deepest point leaves the chair horizontally, along the field's
    gradient there, by that depth (eased over FOOT_BLEND frames either side, in `glob`, in place).
    Moving the foot alone bent the knee further in. A foot stepping back under a sofa's front as the
    body stands put the shin 3.5 cm into it (heldout_007, session 10)."""
    e = 1e-3
    for f, leg in enumerate(LEGS):
        depth, deepest = _lower_leg_depth(joints, leg, body.height, sdf)
        depth = depth * (fw[:, f] <= 1e-4)
        if depth.max() < 1e-3:
            continue
        grad = np.stack([(sdf(deepest + e * np.eye(3)[i]) - sdf(deepest - e * np.eye(3)[i])) / (2 * e)
                         for i in range(2)], -1)
        out = np.concatenate([grad, np.zeros((len(grad), 1))], -1)
        flat = np.linalg.norm(out, axis=-1) < 1e-6
        out[flat] = fwd[flat]
        out /= np.linalg.norm(out, axis=-1, keepdims=True)
        # The direction smoothed over time, the size eased so it is never below the depth (no pop).
        way = _smooth(out * np.maximum(depth, 1e-6)[:, None], SMOOTH_FRAMES)
        way /= np.maximum(np.linalg.norm(way, axis=-1, keepdims=True), 1e-12)
        size = _ease(depth / depth.max(), FOOT_BLEND) * depth.max()
        hip = joints[:, JOINT_INDEX[leg[0]]]
        arm = deepest - hip
        axis = np.cross(arm, way)
        norm = np.linalg.norm(axis, axis=-1)
        angle = size / np.maximum(norm, 1e-6)        # |arm x way| is the lever of a turn about axis
        on = (size > 1e-4) & (norm > 1e-6)
        if on.any():
            rot = np.tile(np.eye(3), (len(glob), 1, 1))
            rot[on] = axis_angle_to_matrix((axis / np.maximum(norm, 1e-12)[:, None] * angle[:, None])[on])
            _rotate_subtree(glob, JOINT_INDEX[leg[0]], rot)


def _seat_the_feet(joints: np.ndarray, targets: np.ndarray, weights: np.ndarray, seated: np.ndarray) -> np.ndarray:
    """A foot pinned through a sit-down slides, as the weight goes onto the seat (`seated` 0 -> 1),
    from where it landed to where the pose keeps it seated (the networks' ball of the foot, its
    median over the pin's fully seated frames), and stays there for the rest of that pin. The
    networks pull the feet back under the seat as the hips go down (5-14 cm in the evaluation
    clips); pinned where they landed, the leg reached forward and the knee and thigh went down
    into the seat's front (session 10). Returns new (T, 2, 3) targets."""
    out = targets.copy()
    s = np.clip(seated, 0.0, 1.0)
    for f, leg in enumerate(LEGS):
        j = JOINT_INDEX[leg[3]]
        for a, b in _runs(weights[:, f] > 1e-4):
            full = np.flatnonzero(s[a:b] > 0.999)
            if not len(full):
                continue
            spot = np.median(joints[a + full, j, :2], axis=0)
            w = s[a:b].copy()
            w[full[0]:] = 1.0                                   # seated and after: the seated spot
            out[a:b, f, :2] += w[:, None] * (spot - out[a:b, f, :2])
    return out


STEP_FRAMES = 20               # frames: a foot free for at most this long between two pins takes a step
STEP_MIN_FRAMES = 4            # frames: a shorter gap between two pins is bridged on the floor
STEP_MIN_LENGTH = 0.01         # m: so is a shorter move (a contact label dropping out: no hop on the spot)
STEP_LIFT = (0.03, 0.06)       # m: the ball of the foot rises at least / at most this high in a step
STEP_LIFT_PER_M = 0.4          # of the step's length: how high the step lifts between those bounds
STEP_LEAD = 0.2                # of the step's time: the foot rises (and lands) before (after) it moves
STEP_RISE = 0.3                # of the step's time: how long the foot takes to rise to its lift (and land)


def _step_between_pins(joints: np.ndarray, targets: np.ndarray, weights: np.ndarray, left: np.ndarray,
                       foot_z: float, lifted: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A foot free for a short while between two pins (a step, or a re-plant where the networks
    dragged it) is taken from the first spot to the next in a step: it rises first, moves while
    lifted and comes down onto the next spot, at least STEP_LIFT[0] up, or as high as the networks
    swing it (not on `lifted` (T,) frames, where the seat lift has raised the whole pose). Eased
    out and in where the networks had it, the foot slid along the floor at every step: the
    networks' feet shuffle low at the start of a walk (0-1.4 cm up at 50-100 cm/s), and the
    planted-foot p95 of the fixed scenes was 17.5-19.5 cm/s (session 11). A gap shorter than
    STEP_MIN_FRAMES, or a move under STEP_MIN_LENGTH, is bridged on the floor (a lift in one or two
    frames is a pop; a label dropping out is no step). A step that would pass closer than
    FEET_APART to the other foot (along the hips' `left`, both feet near the floor) arcs out round
    it while it is lifted (without the arc, `_swing_apart` shifted the crossing steps, and the pins
    they landed on with them, by up to 18 cm for their whole stretch, a seated foot included).
    Returns targets (T, 2, 3) and weights (T, 2) with the steps' frames pinned to their path, and
    (T, 2) which frames are steps."""
    out_t, out_w = targets.copy(), weights.copy()
    stepping = np.zeros(weights.shape, bool)
    rise = np.zeros(weights.shape)                                # (T, 2) how far into its lift each step is
    for f, leg in enumerate(LEGS):
        j = JOINT_INDEX[leg[3]]
        full = _runs(weights[:, f] > 1.0 - 1e-4)
        for (_, e), (k, _) in zip(full[:-1], full[1:], strict=True):
            if k - e > STEP_FRAMES:
                continue
            a, b = targets[e - 1, f], targets[k, f]
            length = float(np.linalg.norm((b - a)[:2]))
            lift = (float(np.clip(STEP_LIFT_PER_M * length, *STEP_LIFT))
                    if k - e >= STEP_MIN_FRAMES and length >= STEP_MIN_LENGTH else 0.0)
            s = (np.arange(e, k) - e + 1) / (k - e + 1)
            u = smoothstep((s - STEP_LEAD) / (1.0 - 2.0 * STEP_LEAD))
            path = a + u[:, None] * (b - a)
            r = smoothstep(s / STEP_RISE) * smoothstep((1.0 - s) / STEP_RISE)
            floor = max(a[2], b[2])
            path[:, 2] = floor + lift * r
            if lift > 0:        # as high as the networks swing it, eased in and out like the lift
                swing = joints[e:k, j, 2] if lifted is None else np.where(lifted[e:k], floor, joints[e:k, j, 2])
                path[:, 2] = np.maximum(path[:, 2], floor + r * (swing - floor))
            out_t[e:k, f], out_w[e:k, f], stepping[e:k, f], rise[e:k, f] = path, 1.0, True, r
    if stepping.any():
        # Round the other foot where both are near the floor, by the step's worst overlap; the outward
        # move follows the square of the rise, so it happens in the air.
        feet = joints[:, [JOINT_INDEX["L_Foot"], JOINT_INDEX["R_Foot"]]]
        heel = feet - joints[:, [JOINT_INDEX["L_Ankle"], JOINT_INDEX["R_Ankle"]]]
        for f, sign in ((0, 1.0), (1, -1.0)):
            for a, b in _runs(stepping[:, f]):
                held = feet[a:b] + out_w[a:b, :, None] * (out_t[a:b] - feet[a:b])
                low = (held[..., 2] < foot_z + SWING_LOW).all(1)
                gap = np.maximum(FEET_APART - _separation(held, heel[a:b], left[a:b], f, sign), 0.0) * low
                if gap.max() > 0:
                    out_t[a:b, f, :2] += (gap.max() * sign * rise[a:b, f] ** 2)[:, None] * left[a:b, :2]
    return out_t, out_w, stepping


MAX_TIPTOE = np.radians(50.0)  # how far a seated foot may point down (heel up) to keep its ball pinned


def _tiptoe(glob: np.ndarray, joints: np.ndarray, leg: tuple[str, str, str, str], goal: np.ndarray,
            on: np.ndarray, seated: np.ndarray) -> None:
    """Seated, point each pinned foot down towards its pin (heel up, at most MAX_TIPTOE, `seated` of
    the way) so the ankle stays about where the pose has it (in `glob` and `joints`, in place; the
    leg's pin then moves the ankle little). Without it, a body the seat lift raised reached its
    pinned feet by straightening the legs, and the thighs turned down into the seat's front (5-9 cm
    in 27 of 120 evaluation clips, session 10); a sitter on a high seat rises onto the balls of the
    feet instead. A foot already pointing at its pin (no lift) is left as it is."""
    a, b = JOINT_INDEX[leg[2]], JOINT_INDEX[leg[3]]
    seg = joints[on, b] - joints[on, a]                          # ankle -> ball
    want = goal - joints[on, a]
    length = np.linalg.norm(seg, axis=-1)
    flat = np.linalg.norm(seg[:, :2], axis=-1)
    heading = seg[:, :2] / np.maximum(flat, 1e-9)[:, None]
    pitch = np.arctan2(-seg[:, 2], flat)                         # down from the horizontal
    pitch_want = np.arctan2(-want[:, 2], np.maximum(np.sum(want[:, :2] * heading, -1), 1e-9))
    new = pitch + np.clip(seated, 0.0, 1.0) * np.clip(pitch_want - pitch, 0.0, MAX_TIPTOE)
    turn = new - pitch > 1e-6
    if not turn.any():
        return
    new_seg = np.concatenate([heading * (length * np.cos(new))[:, None], -(length * np.sin(new))[:, None]], -1)
    rot = _align(seg[turn], new_seg[turn])
    rows = np.flatnonzero(on)[turn]
    glob[rows, a] = rot @ glob[rows, a]
    joints[rows, b] = joints[rows, a] + new_seg[turn]


FEET_APART = 0.08              # m: a pinned ball of the foot stays this far on its own side of the other


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _separation(balls: np.ndarray, heel: np.ndarray, left: np.ndarray, f: int, sign: float) -> np.ndarray:
    """(T,) how far foot f is on its own side of the other one along the hips' left (sign +1 for
    the left foot), the smaller of the balls' and the ankles' separations."""
    ankles = balls - heel
    return np.minimum(sign * np.sum((balls[:, f] - balls[:, 1 - f]) * left, -1),
                      sign * np.sum((ankles[:, f] - ankles[:, 1 - f]) * left, -1))


FEET_SHIFT_MAX = 0.05          # m: a pin is moved at most this far to uncross the feet


def _keep_feet_apart(joints: np.ndarray, targets: np.ndarray, weights: np.ndarray, left: np.ndarray,
                     foot_z: float, standing: np.ndarray | None = None) -> np.ndarray:
    """Foot targets (T, 2, 3) moved sideways so a pinned foot stays on its own side of the other
    one in the hips' heading frame (turning on the spot, the hips swing over a pinned foot and the
    feet cross). Each pin moves once, by its worst overlap, for its whole stretch, so the foot
    still does not slide while planted; an overlap over FEET_SHIFT_MAX is left as it is (moving a
    long pin further displaces the whole stretch, and releasing it lets the networks' foot slide:
    measured both ways on the fixed scenes, both worse). Only frames with both feet near the
    floor count (a raised, crossed leg is a pose), and only while the body moves (turning, as
    REPLANT_PELVIS_SPEED), and, given `standing` (T,) bool, only before the sit-down: a seated
    pose (a style, the seat lift settling the hips) never moves a pin it shares with the approach."""
    out = targets.copy()
    feet = joints[:, [JOINT_INDEX["L_Foot"], JOINT_INDEX["R_Foot"]]]
    heel = feet - joints[:, [JOINT_INDEX["L_Ankle"], JOINT_INDEX["R_Ankle"]]]     # ankle = ball - heel
    moving = np.linalg.norm(np.gradient(joints[:, 0], axis=0), axis=-1) * 30.0 > REPLANT_PELVIS_SPEED
    if standing is not None:
        moving &= np.asarray(standing, bool)
    for _ in range(2):
        held = np.where((weights > 1e-4)[..., None], out, feet)
        low = (held[..., 2] < foot_z + SWING_LOW).all(1) & moving
        for f, sign in ((0, 1.0), (1, -1.0)):
            sep = np.where(low, _separation(held, heel, left, f, sign), np.inf)
            for a, b in _runs(weights[:, f] > 1e-4):
                worst = a + int(np.argmin(sep[a:b]))
                need = FEET_APART - sep[worst]
                if 0 < need <= FEET_SHIFT_MAX:
                    out[a:b, f, :2] += (need * sign * left[worst])[:2]
    return out


MAX_FOOT_YAW = np.radians(35.0)   # a foot on the floor points at most this far from the hips' heading


def _pivot_feet(glob: np.ndarray, joints: np.ndarray, fwd: np.ndarray, foot_z: float) -> None:
    """Turn each foot near the floor about the vertical (in `glob`, in place) so it points within
    MAX_FOOT_YAW of the hips' heading: in a turn the hips swing round while the networks (and a
    pinned foot) keep the foot's old heading, the heel ends up beyond the other foot and the
    ankles cross. Pinned feet then pivot on the ball, as people turn."""
    for leg in LEGS:
        a, b = JOINT_INDEX[leg[2]], JOINT_INDEX[leg[3]]
        d = joints[:, b, :2] - joints[:, a, :2]
        rel = np.arctan2(fwd[:, 0] * d[:, 1] - fwd[:, 1] * d[:, 0], np.sum(fwd[:, :2] * d, -1))
        low = _ramp(-(joints[:, b, 2] - foot_z), -SWING_LOW, -0.5 * SWING_LOW)
        delta = _smooth((np.clip(rel, -MAX_FOOT_YAW, MAX_FOOT_YAW) - rel) * low, SMOOTH_FRAMES)
        if np.abs(delta).max() > 1e-6:
            rot = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]) * delta[:, None])
            glob[:, [a, b]] = rot[:, None] @ glob[:, [a, b]]


SWING_LOW = 0.15               # m above the standing foot height: feet this low are both on the floor


def _swing_apart(joints: np.ndarray, targets: np.ndarray, weights: np.ndarray, left: np.ndarray,
                 foot_z: float, stepping: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Where a foot that is not pinned crosses the other one near the floor (the networks' steps
    in a turn), move it sideways to its own side (a foot in the air may move; a raised, crossed
    leg is a pose and is left alone). Returns the targets and weights with those frames added.

    The shift is continuous through the pins: a pin the shifted foot lands on takes the shift it
    landed with for its whole stretch (so it does not slide), and the foot leaving it eases from
    there to the shift it needs next. Ending the shift where a pin began put the foot back in one frame: 26 cm at
    heldout_009's frame 107, 230 m/s² (session 8). A foot easing in or out of a pin counts as
    swinging, measured where the lock puts it (the blend of pin and networks' foot): only fully free
    feet did, and 16 of 120 evaluation clips crossed in those blends (1 now, session 9)."""
    feet = joints[:, [JOINT_INDEX["L_Foot"], JOINT_INDEX["R_Foot"]]]
    heel = feet - joints[:, [JOINT_INDEX["L_Ankle"], JOINT_INDEX["R_Ankle"]]]
    held = feet + weights[..., None] * (targets - feet)        # where the lock puts each ball
    low = (held[..., 2] < foot_z + SWING_LOW).all(1)
    out_t, out_w = targets.copy(), weights.copy()
    t = len(joints)
    swinging = weights < 1.0 - 1e-4                             # swinging, or easing in or out of a pin
    if stepping is not None:        # a step between two pins (`_step_between_pins`) swings too: each
        swinging = swinging | stepping      # pin takes the shift it was entered with, not the last free one's
    for f, sign in ((0, 1.0), (1, -1.0)):
        sep = _separation(held, heel, left, f, sign)
        free = swinging[:, f]
        bad = free & low & (sep < FEET_APART - 1e-6)    # a step's arc can leave a foot exactly FEET_APART out
        if not bad.any():
            continue
        both_free = free & swinging[:, 1 - f]  # both swinging: each moves half the way
        need = np.where(bad, (FEET_APART - sep) * np.where(both_free, 0.5, 1.0), 0.0)
        w = _ease(bad.astype(float), FOOT_BLEND)
        # The shift spreads over the eased frames (largest need nearby), so the foot moves smoothly.
        need = np.maximum.reduce([np.roll(need, k) for k in range(-FOOT_BLEND - 4, FOOT_BLEND + 5)])
        shift = np.where(free[:, None], (w * need * sign)[:, None] * left, 0.0)
        shift[:, 2] = 0.0
        for a, b in _runs(~free):
            entry = shift[a - 1].copy() if a > 0 else np.zeros(3)
            shift[a:b] = entry
            for k in range(b, min(t, b + 2 * FOOT_BLEND)):     # leaving it: from the pin's shift
                if not free[k]:
                    break
                r = smoothstep((k - b + 1) / (2 * FOOT_BLEND + 1))
                shift[k] = (1.0 - r) * entry + r * shift[k]
        moved = np.linalg.norm(shift, axis=-1) > 1e-6
        if not moved.any():
            continue
        ball = feet[moved, f]
        pinned = weights[moved, f, None]
        out_t[moved, f] = ball + shift[moved] + np.where(pinned > 1e-4, pinned * (targets[moved, f] - ball), 0.0)
        out_w[moved, f] = 1.0
    return out_t, out_w


def _out_of_chair(points: np.ndarray, sdf: Sdf, radius: float, reach: float = 0.6) -> np.ndarray:
    """Floor targets (..., 3) inside the chair (closer than `radius` to it) moved horizontally by
    the shortest way out, searched over 24 directions in 1 cm steps up to `reach` (a gradient
    would point down through a chair base standing on the floor)."""
    p = points.reshape(-1, 3).copy()
    bad = np.flatnonzero(sdf(p) < radius)
    if len(bad):
        ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
        dirs = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1)
        steps = np.arange(1, int(reach / 0.01) + 1) * 0.01
        cand = p[bad, None, None] + steps[None, None, :, None] * dirs[None, :, None]      # (N, 24, S, 3)
        free = sdf(cand) >= radius
        first = np.where(free.any(-1), free.argmax(-1), len(steps))                     # (N, 24)
        best = first.argmin(-1)
        ok = first[np.arange(len(bad)), best] < len(steps)
        moved = cand[np.arange(len(bad)), best, np.minimum(first[np.arange(len(bad)), best], len(steps) - 1)]
        p[bad[ok]] = moved[ok]
    return p.reshape(points.shape)
