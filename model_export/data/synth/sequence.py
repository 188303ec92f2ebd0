"""One capture sequence: a subject walks up to a chair, reaches for its contacts, sits, does a
seated free interaction, and sometimes stands up and walks away.

The story is built in the chair's canonical frame (sitter faces -Y) as per-frame controls, solved
to SMPL rotations by `pose.solve`, and finally moved into the world by the chair's pose. Labels
that the paper derives from geometry (contacts) are computed from the solved joints by
`couch_addon.core.labels`, the same code that labels real captures.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np

from couch_addon.core.labels import contact_labels
from couch_addon.core.path import approach_path
from couch_addon.core.procedural_chairs import Chair, catalogue, world_to_chair
from couch_addon.core.skeleton import (
    JOINT_INDEX,
    PELVIS_SEAT_CLEARANCE_FRACTION,
    Body,
    forward_kinematics,
    matrix_to_quat,
    rot_x,
    rot_z,
    smoothstep,
)
from model_export.data.capture_format import FPS, SEATED_STYLES
from model_export.data.synth.locomotion import (
    left_of,
    plan_footsteps,
    walk_track,
)
from model_export.data.synth.pose import Controls, pelvis_rotation, solve, trunk_locals
from model_export.data.synth.subjects import SUBJECTS, Subject

J = JOINT_INDEX
HELDOUT_FRACTION = 0.15
STANCE_MID = 0.3  # mid-stance of the left foot, as a fraction of the gait cycle after its landing
ATTEMPTS = 5  # tries at leaning further towards unreachable seat contacts
HOLD_REACH = 0.96  # a hand holds its contact only while it is within this share of the arm (elbow still bent ~20 deg)
STAND_UP_RATE = 0.35
# Sequences come in groups of VARIANTS that share subject, chair, seat, start, style and every other
# draw, and differ only in their contacts (type, points, timing): the control signal C is then the
# only thing that tells them apart, so PoseNet cannot guess the contact from the chair.
VARIANTS = 3


@lru_cache(maxsize=2)
def _chairs(split: str) -> tuple[Chair, ...]:
    return tuple(catalogue(split))


def ramp(t: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """0 before t0, smooth rise, 1 after t1 (never, when t0 is infinite)."""
    if not np.isfinite(t0):
        return np.zeros_like(t)
    return smoothstep((t - t0) / max(t1 - t0, 1e-6))


def _smooth_noise(rng: np.random.Generator, n: int, scale: float, period: float) -> np.ndarray:
    """Band-limited noise (a few random sinusoids) for idle sway and glances."""
    t = np.arange(n) / FPS
    out = np.zeros(n)
    for _ in range(3):
        f = rng.uniform(0.5, 1.5) / period
        out += np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi)) * rng.uniform(0.4, 1.0)
    return out * scale / 2.0


@dataclass
class Plan:
    """The random choices that make one sequence (all in the chair frame)."""

    subject: Subject
    body: Body
    chair: Chair
    chair_pose: np.ndarray
    spot_x: float
    contact_type: str
    style: str
    stands_up: bool
    start_xy: np.ndarray
    start_yaw: float
    seed_rng: np.random.Generator = field(repr=False)
    contact_rng: np.random.Generator = field(repr=False)


def valid_contact_types(chair: Chair, spot_x: float) -> list[str]:
    """Contact types a sitter at `spot_x` can reach on this chair."""
    types = ["none", "left_seat", "right_seat", "both_seat"]
    if chair.has_arms:
        near = {side: abs(chair.armrest_top(side)[0][0] - spot_x) < 0.5 for side in ("left", "right")}
        if near["left"]:
            types.append("left_armrest")
        if near["right"]:
            types.append("right_armrest")
        if near["left"] and near["right"]:
            types.append("both_armrests")
    types.append("seat_edge")
    return types


def draw_contact_type(chair: Chair, spot_x: float, subject: Subject, rng: np.random.Generator) -> str:
    """A contact type the sitter can reach, by the subject's habits: one-handed types by hand
    bias, two-handed ones by two_hand_rate."""
    types = valid_contact_types(chair, spot_x)
    weights = []
    for t in types:
        if t == "none":
            weights.append(0.3)
        elif t.startswith("both") or t == "seat_edge":
            weights.append(subject.two_hand_rate * 1.6)
        elif t.startswith("left"):
            weights.append(subject.hand_bias)
        else:
            weights.append(1 - subject.hand_bias)
    weights_a = np.array(weights) / np.sum(weights)
    return str(types[int(rng.choice(len(types), p=weights_a))])


def make_plan(index: int, seed: int) -> Plan:
    group = index // VARIANTS
    rng = np.random.default_rng(np.random.SeedSequence([seed, group]))
    contact_rng = np.random.default_rng(np.random.SeedSequence([seed, index, 1]))
    subject = SUBJECTS[group % len(SUBJECTS)]
    split = "heldout" if rng.random() < HELDOUT_FRACTION else "train"
    chairs = _chairs(split)
    chair = chairs[int(rng.integers(len(chairs)))]
    spot_x = float(rng.choice(chair.sit_spots_x()))
    contact_type = draw_contact_type(chair, spot_x, subject, contact_rng)
    style = str(SEATED_STYLES[int(rng.integers(len(SEATED_STYLES)))])
    stands_up = bool(rng.random() < STAND_UP_RATE)
    pose = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), 0.0, rng.uniform(-np.pi, np.pi)])
    lo, hi = chair.bounds()[:, :2]
    while True:
        ang, dist = rng.uniform(-np.pi, np.pi), rng.uniform(1.5, 6.0)
        start = np.array([np.sin(ang), -np.cos(ang)]) * dist
        if np.all(start > lo - 0.8) and np.all(start < hi + 0.8):
            continue  # inside (or brushing) the chair: draw again
        break
    start_yaw = float(rng.uniform(-0.9, 0.9))  # relative to the first walking direction
    return Plan(subject, subject.body(), chair, pose, spot_x, contact_type, style, stands_up, start,
                start_yaw, rng, contact_rng)


# ---------------------------------------------------------------- sitting geometry

@dataclass
class SitGeometry:
    pelvis: np.ndarray        # seated pelvis position (3,)
    feet_ball: np.ndarray     # (2, 2) ball-of-foot ground positions, shared by stance and seat
    feet_yaw: np.ndarray      # (2,)
    feet_pitch: np.ndarray    # (2,) heel raise when seated (short legs on a high seat sit on tiptoe)
    stand_xy: np.ndarray      # standing pelvis ground position before sitting
    seated_lean: float        # radians


def sit_geometry(body: Body, chair: Chair, spot_x: float, rng: np.random.Generator) -> SitGeometry:
    """Where the pelvis and feet go, kept clear of the backrest and the seat front."""
    h = body.height
    off = body.offsets
    clearance = PELVIS_SEAT_CLEARANCE_FRACTION * h
    z = chair.seat_top + clearance
    ext = chair.seat_extent()
    y_front, y_back = ext[0, 1], ext[1, 1]
    thigh = np.linalg.norm(off[J["L_Knee"]])
    shin = np.linalg.norm(off[J["L_Ankle"]])
    # Back limit: the buttocks/lower back (0.11 h behind the pelvis joint) must clear the backrest.
    ys = np.linspace(y_front + 0.1, y_back, 60)
    probe = np.stack([np.full_like(ys, spot_x), ys, np.full_like(ys, z + 0.05)], -1)
    free = chair.sdf(probe, parts=("back",)) > 0.085 * h
    y_back_limit = ys[free].max() if free.any() else y_front + 0.12
    y_knee_limit = y_front + 0.93 * thigh - 0.06
    y = min(y_back_limit, y_knee_limit) - rng.uniform(0.0, 0.03)
    y = max(y, y_front + 0.12)
    pelvis = np.array([spot_x, y, z])

    # Feet: shin near vertical under the knee, knee in front of the hip by what the thigh allows.
    ankle_h = body.rest_joints[J["L_Ankle"], 2]
    feet, yaws, pitches = [], [], []
    toe_out = np.radians(rng.uniform(4, 12))
    tilt = np.radians(rng.uniform(5, 15))
    # The knee stays above the seat's front edge so the thigh rests on the seat, not through it;
    # where the lower leg is too short for that, the shin goes vertical and the heels rise (at
    # most 42 deg of plantar flexion), and only then does the knee come lower.
    foot_off = off[J["L_Foot"]]
    grid = np.radians(np.linspace(0, 42, 85))
    drop = -(foot_off[1] * np.sin(grid) + foot_off[2] * np.cos(grid))  # ankle height above the ball
    knee_want = chair.seat_top + 0.035 * h / 1.7
    pitch = 0.0
    if knee_want > ankle_h + shin * np.cos(tilt):
        tilt = np.radians(rng.uniform(0, 4))
        need = knee_want - shin * np.cos(tilt) - body.foot_joint_height
        pitch = float(grid[np.argmin(np.abs(drop - need))])
    knee_z = min(knee_want, body.foot_joint_height + drop[np.searchsorted(grid, pitch)] + shin * np.cos(tilt)) \
        if pitch > 0 else ankle_h + shin * np.cos(tilt)
    ankle_z = knee_z - shin * np.cos(tilt)
    for side, sign in ((0, 1.0), (1, -1.0)):
        hip = pelvis + off[J["L_Hip" if side == 0 else "R_Hip"]]
        dz = hip[2] - knee_z
        dh = np.sqrt(max(thigh**2 - dz**2, 0.0))
        ankle = np.array([hip[0] + sign * 0.03, hip[1] - dh - shin * np.sin(tilt), ankle_z])
        for _ in range(12):  # move the foot forward until the calf clears the chair
            knee_est = np.array([ankle[0], ankle[1] + shin * np.sin(tilt), knee_z])
            seg = knee_est[None] + (ankle - knee_est)[None] * np.linspace(0, 1, 6)[:, None]
            if chair.sdf(seg).min() > 0.032 * h:
                break
            ankle[1] -= 0.03
        yaw = sign * toe_out
        ball = ankle + rot_z(yaw) @ rot_x(pitch) @ off[J["L_Foot" if side == 0 else "R_Foot"]]
        feet.append(ball[:2])
        yaws.append(yaw)
        pitches.append(pitch)
    feet_a = np.array(feet)
    ankles_mid = feet_a.mean(0) - (rot_z(0.0) @ off[J["L_Foot"]])[:2] * np.array([0, 1])
    stand_xy = ankles_mid + np.array([0.0, 0.05])
    return SitGeometry(pelvis, feet_a, np.array(yaws), np.array(pitches), stand_xy, np.radians(rng.uniform(2, 8)))


def contact_point(chair: Chair, side: int, kind: str, geo: SitGeometry, body: Body,
                  rng: np.random.Generator) -> np.ndarray:
    """A palm target on the chair's surface for one hand and a contact kind."""
    sign = 1.0 if side == 0 else -1.0
    ext = chair.seat_extent()
    px, py = geo.pelvis[0], geo.pelvis[1]
    hip_half = abs(body.offsets[J["L_Hip"], 0])
    # Points spread continuously over the part (the whole armrest, the seat beside the hip and
    # towards the front corner, the front edge), so that the chair does not give the contact away.
    if kind == "armrest":
        (x, z), (y0, y1) = chair.armrest_top("left" if side == 0 else "right")
        y = rng.uniform(y0 + 0.04, max(y0 + 0.05, min(y1 - 0.04, py + 0.12)))
        return np.array([x, y, z])
    if kind == "seat":
        x = px + sign * (hip_half + rng.uniform(0.06, 0.24))
        x = float(np.clip(x, ext[0, 0] + 0.03, ext[1, 0] - 0.03))
        y = max(py - rng.uniform(-0.04, 0.26), ext[0, 1] + 0.04)
        return np.array([x, y, chair.seat_top])
    if kind == "edge":
        if chair.spec.family == "stool":
            x = ext[1, 0] - 0.015 if side == 0 else ext[0, 0] + 0.015
            return np.array([x, py - rng.uniform(-0.05, 0.12), chair.seat_top])
        x = px + sign * rng.uniform(0.06, 0.30)
        x = float(np.clip(x, ext[0, 0] + 0.03, ext[1, 0] - 0.03))
        return np.array([x, ext[0, 1] + 0.025, chair.seat_top])
    raise ValueError(kind)


def contacts_for(contact_type: str) -> tuple[str | None, str | None]:
    """(left kind, right kind) for a contact type."""
    table = {
        "none": (None, None), "left_armrest": ("armrest", None), "right_armrest": (None, "armrest"),
        "both_armrests": ("armrest", "armrest"), "left_seat": ("seat", None), "right_seat": (None, "seat"),
        "both_seat": ("seat", "seat"), "seat_edge": ("edge", "edge"),
    }
    return table[contact_type]


# ---------------------------------------------------------------- the story

def generate(index: int, seed: int) -> dict:
    """Generate sequence `index` of a capture set with `seed`; returns the capture dict."""
    plan = make_plan(index, seed)
    rng = plan.seed_rng
    subj, body, chair = plan.subject, plan.body, plan.chair
    off = body.offsets
    h = body.height
    geo = sit_geometry(body, chair, plan.spot_x, rng)
    step_t = 60.0 / subj.cadence
    ball_fwd = -off[J["L_Foot"], 1]
    foot_clear = 0.07 * h / 1.7

    # --- approach: path to a point in front of the chair, then turn and back up to the stance.
    lo, hi = chair.bounds()[:, :2]
    grow = 0.32 * h / 1.7
    # Walk to a point clear of the chair in front of it, on towards it, then turn and step back.
    approach_far = np.array([geo.stand_xy[0], min(lo[1] - grow - 0.2, geo.stand_xy[1] - 0.6)])
    approach = geo.stand_xy + np.array([0.0, -0.5])
    path = approach_path(plan.start_xy, approach_far, approach, lo - grow, hi + grow)
    turn_time = max(1.3, 3.2 * step_t)
    first_dir = path[1] - path[0]
    start_yaw = float(np.arctan2(first_dir[0], -first_dir[1])) + plan.start_yaw
    track = walk_track(path, subj.walk_speed * rng.uniform(0.93, 1.07), start_yaw, geo.stand_xy,
                       0.0, idle_before=rng.uniform(0.5, 1.2), turn_time=turn_time)
    ball_side = abs(off[J["L_Foot"], 0])
    feet = plan_footsteps(track, subj.cadence, subj.step_width, ball_fwd, foot_clear,
                          final_feet=geo.feet_ball, final_yaw=geo.feet_yaw,
                          first_foot=int(rng.integers(2)), ball_side=ball_side)
    t_sit0 = max(track.move_end, feet.last_land - int(0.15 * FPS)) / FPS + rng.uniform(0.05, 0.3)

    # --- sitting down timings (seconds)
    drop_len = subj.sit_drop * rng.uniform(0.85, 1.15) / 0.608
    lean_peak = np.radians(subj.sit_lean * rng.uniform(0.9, 1.1))
    t_drop0 = t_sit0 + 0.35
    t_seated = t_drop0 + drop_len
    interact = rng.uniform(3.0, 8.0)
    t_int_end = t_seated + 0.4 + interact
    rise_len = drop_len * rng.uniform(0.75, 0.95)
    stand_rng = np.random.default_rng(np.random.SeedSequence([seed, index // VARIANTS, 2]))
    # Trunk lean at seat-off (control radians; measured pelvis->neck is about 0.8 x this - 6 deg):
    # partly the subject's own sit-down lean, partly drawn, capped so it never passes ~70 deg.
    stand_peak = min(0.5 * lean_peak + np.radians(stand_rng.uniform(33.0, 45.0)), np.radians(84.0))
    if plan.stands_up:
        t_rise0 = t_int_end + 0.35
        t_stood = t_rise0 + rise_len
    else:
        t_rise0 = t_stood = np.inf
    n_main = int(np.ceil(((t_int_end if not plan.stands_up else t_stood + 0.2)) * FPS)) + 1

    # --- leaving: walk forward and off to a side
    leave_track = leave_feet = None
    if plan.stands_up:
        exit_ang = rng.uniform(-1.3, 1.3)
        exit_dist = rng.uniform(2.0, 4.0)
        p0 = geo.stand_xy
        p1 = p0 + np.array([0.0, -0.9])
        p2 = p1 + np.array([np.sin(exit_ang), -np.cos(exit_ang)]) * exit_dist
        leave_track = walk_track(np.array([p0, p1, p2]), subj.walk_speed * rng.uniform(0.9, 1.05), 0.0,
                                 None, None, idle_before=0.3)
        leave_feet = plan_footsteps(leave_track, subj.cadence, subj.step_width, ball_fwd, foot_clear,
                                    initial_feet=geo.feet_ball, initial_yaw=geo.feet_yaw,
                                    first_foot=int(rng.integers(2)), ball_side=ball_side)
        n_leave = len(leave_feet.xy) + int(rng.uniform(0.4, 0.8) * FPS)
    else:
        n_leave = 0
    n_appr = len(feet.xy)
    n = max(n_main, n_appr) + n_leave
    i_leave = max(n_main, n_appr)
    t = np.arange(n) / FPS

    # --- ground track and feet over the whole sequence
    root_xy = np.empty((n, 2))
    yaw = np.empty(n)
    m = min(len(track.xy), n)
    root_xy[:m], yaw[:m] = track.xy[:m], track.yaw[:m]
    root_xy[m:], yaw[m:] = track.xy[-1], track.yaw[-1]
    foot_xy = np.empty((n, 2, 2))
    foot_yaw = np.empty((n, 2))
    foot_lift = np.zeros((n, 2))
    foot_pitch = np.zeros((n, 2))
    planted = np.ones((n, 2), bool)
    foot_xy[:n_appr], foot_yaw[:n_appr] = feet.xy, feet.yaw
    foot_lift[:n_appr], foot_pitch[:n_appr], planted[:n_appr] = feet.lift, feet.pitch, feet.planted
    foot_xy[n_appr:], foot_yaw[n_appr:] = feet.xy[-1], feet.yaw[-1]
    walking = np.zeros(n, bool)
    walking[feet.first_lift:feet.last_land + 1] = True
    walk_phase = np.zeros(n)
    first_land = min(f for f, _ in feet.lands) if feet.lands else 0
    walk_phase[walking] = ((t[walking] - first_land / FPS) / (2 * step_t)) % 1.0
    if leave_track is not None and leave_feet is not None:
        k = len(leave_feet.xy)
        sl = slice(i_leave, i_leave + k)
        lt = min(k, len(leave_track.xy))
        root_xy[i_leave:i_leave + lt], yaw[i_leave:i_leave + lt] = leave_track.xy[:lt], leave_track.yaw[:lt]
        root_xy[i_leave + lt:], yaw[i_leave + lt:] = leave_track.xy[-1], leave_track.yaw[-1]
        foot_xy[sl], foot_yaw[sl] = leave_feet.xy, leave_feet.yaw
        foot_lift[sl], foot_pitch[sl], planted[sl] = leave_feet.lift, leave_feet.pitch, leave_feet.planted
        foot_xy[i_leave + k:], foot_yaw[i_leave + k:] = leave_feet.xy[-1], leave_feet.yaw[-1]
        lw = slice(i_leave + leave_feet.first_lift, i_leave + leave_feet.last_land + 1)
        walking[lw] = True
        lfirst = i_leave + min(f for f, _ in leave_feet.lands)
        walk_phase[lw] = ((t[lw] - lfirst / FPS) / (2 * step_t)) % 1.0
        t_leave_walk0 = (i_leave + leave_feet.first_lift) / FPS
    else:
        t_leave_walk0 = np.inf

    # --- gait oscillations while walking (pelvis bob, sway, twist; arm swing)
    gait = 2 * np.pi * walk_phase
    # Gait oscillations grow with the pelvis speed, so walking starts, stops and turns without pops.
    speed = np.linalg.norm(np.gradient(root_xy, axis=0), axis=-1) * FPS
    kern = np.hanning(9) / np.hanning(9).sum()
    w_walk = np.clip(np.convolve(np.pad(speed, 4, mode="edge"), kern, mode="valid") / (0.8 * subj.walk_speed), 0, 1)
    w_walk = w_walk * w_walk * (3 - 2 * w_walk)
    bob = 0.018 * h / 1.7 * np.cos(2 * gait - 2 * np.pi * STANCE_MID) * w_walk
    sway = 0.02 * np.cos(gait - 2 * np.pi * STANCE_MID / 2) * w_walk
    twist = np.radians(5.0) * np.sin(gait) * w_walk
    arm_swing = np.radians(subj.arm_swing) * np.stack([np.sin(gait), -np.sin(gait)], -1) * w_walk[:, None]

    # --- sit / stand progress curves
    sit_h = ramp(t, t_sit0 + 0.15, t_drop0 + drop_len * 0.9) - ramp(t, t_rise0, t_rise0 + rise_len * 0.85)
    sit_v = ramp(t, t_drop0, t_seated) - ramp(t, t_rise0 + 0.1, t_stood)
    # The trunk leans forward as the hips start back and peaks early in the drop (as in the CMU take).
    lean_up = ramp(t, t_sit0, t_drop0 + 0.3 * drop_len) - ramp(t, t_drop0 + 0.3 * drop_len, t_seated + 0.5)
    # Standing up, people lean further than they did sitting down (the weight goes over the feet
    # before the hips leave the seat) and the lean peaks around seat-off (the pelvis starts up at
    # t_rise0 + 0.1): the real takes peak at 44-59 deg (pelvis->neck), the capture reached 29-41
    # with 0.95 x the sit-down lean (issue 12). Its own generator, so nothing drawn before the
    # stand-up changes; one per group, as the variants of a group share their motion.
    t_lean_top = t_rise0 + 0.3 * rise_len
    lean_stand = ramp(t, t_int_end, t_lean_top) - ramp(t, t_lean_top, t_stood + 0.35)
    seated_w = ramp(t, t_drop0 + 0.5 * drop_len, t_seated + 0.6) - ramp(t, t_int_end, t_rise0 + 0.3 * rise_len)

    stand_z = body.standing_pelvis_height - 0.012 * h
    pelvis_xy = root_xy + left_of(yaw) * sway[:, None]
    pelvis_xy = pelvis_xy * (1 - sit_h[:, None]) + geo.pelvis[:2] * sit_h[:, None]
    pelvis_z = (stand_z + bob) * (1 - sit_v) + geo.pelvis[2] * sit_v

    # Trunk lean (radians, forward positive): habit + sitting swing + seated baseline + style.
    lean = (np.radians(subj.posture_lean) * (1 - seated_w) + geo.seated_lean * seated_w
            + lean_peak * lean_up + stand_peak * lean_stand)
    seated_mask = (t > t_seated + 0.3) & (t < t_int_end)
    t_int0 = t_seated + 0.4
    style_w = ramp(t, t_int0, t_int0 + 1.0) - ramp(t, t_int_end - 1.0, t_int_end)
    lat = _smooth_noise(rng, n, np.radians(2.0), 4.0) * seated_mask
    head_yaw = _smooth_noise(rng, n, np.radians(25.0), 5.0) * seated_w
    lean += 0.5 * _smooth_noise(rng, n, np.radians(1.5), 3.5) * seated_w
    if plan.style == "lean_back":
        lean += (recline_angle(body, chair, geo) - geo.seated_lean) * style_w
    elif plan.style == "lean_forward":
        lean += np.radians(rng.uniform(20, 32)) * style_w
    elif plan.style == "chin_on_hand":
        lean += np.radians(rng.uniform(26, 34)) * style_w
    sitting_lean = lean_peak * lean_up + stand_peak * lean_stand

    # --- feet: ball plants -> ankle targets
    foot_pitch = foot_pitch + sit_v[:, None] * geo.feet_pitch[None]
    ball = np.concatenate([foot_xy, np.full((n, 2, 1), body.foot_joint_height)], -1)
    ball[..., 2] += foot_lift
    foot_rot = rot_z(foot_yaw) @ rot_x(foot_pitch)
    foot_off = np.stack([off[J["L_Foot"]], off[J["R_Foot"]]])
    ankle_target = ball - np.einsum("tfij,fj->tfi", foot_rot, foot_off)
    knee_pole = np.concatenate([np.stack([np.sin(foot_yaw), -np.cos(foot_yaw)], -1),
                                np.full((n, 2, 1), 0.15)], -1)

    def make_controls(extra_lean: np.ndarray, extra_roll: np.ndarray) -> Controls:
        """Trunk from the lean curves; hips flex with the pelvis, the spine bends, the neck keeps the gaze."""
        # The stand-up's own lean takes over from a contact's reach lean (the two added passed 75 deg).
        total = lean + extra_lean * (1 - lean_stand)
        pelvis_pitch = 0.45 * sitting_lean + 0.3 * (total - sitting_lean)
        roll = lat + extra_roll
        c = Controls(
            pelvis_pos=np.concatenate([pelvis_xy, pelvis_z[:, None]], -1), yaw=yaw,
            pelvis_pitch=pelvis_pitch, pelvis_roll=np.radians(2.0) * np.sin(gait) * w_walk + 0.2 * roll,
            pelvis_twist=twist, spine_pitch=(total - pelvis_pitch)[:, None] * np.array([0.4, 0.3, 0.3]),
            spine_roll=roll[:, None] * np.array([0.3, 0.25, 0.25]),
            spine_twist=(-0.6 * twist)[:, None] * np.array([0.3, 0.4, 0.3]),
            neck_pitch=-0.35 * total, head_pitch=-0.25 * total, head_yaw=head_yaw,
            ankle_target=ankle_target.copy(), foot_rot=foot_rot.copy(), knee_pole=knee_pole.copy(),
            arm_swing=arm_swing, elbow_flex=np.radians(14.0) + 0.5 * np.maximum(arm_swing, 0),
            hand_target=np.zeros((n, 2, 3)), hand_dir=np.tile([0.0, 0.0, -1.0], (n, 2, 1)),
            elbow_pole=np.zeros((n, 2, 3)), ik_weight=np.zeros((n, 2)), foot_relax=np.zeros((n, 2)))
        c.pelvis_pos[:, 2] = limit_pelvis_height(body, c)
        return c

    # --- hand contacts: when to reach, hold and let go; seat contacts lean the trunk towards them.
    kinds = contacts_for(plan.contact_type)
    chin_hand = int(rng.integers(2)) if plan.style == "chin_on_hand" else -1
    holds: list[Hold | None] = [None, None]
    extra_lean, extra_roll = np.zeros(n), np.zeros(n)
    arm_len = [sum(np.linalg.norm(off[J[j]]) for j in (f"{s}_Elbow", f"{s}_Wrist", f"{s}_Hand")) for s in "LR"]
    # Contacts (which point, when) come from the sequence's own contact_rng, so the variants of a
    # group differ in nothing else. The hand arrives before the pelvis is down (support through the
    # sit-down) and often stays for the seated phase, as people do.
    crng = plan.contact_rng
    for side in range(2):
        if kinds[side] is None:
            continue
        needs_hand = plan.style == "lean_forward" or side == chin_hand
        t_arrive = t_drop0 + crng.uniform(0.35, 0.85) * drop_len
        hold_end = (t_rise0 + 0.4 * rise_len) if plan.stands_up else t[-1] - 0.3
        if kinds[side] == "armrest" and not needs_hand:
            t_release = hold_end
        elif needs_hand:
            t_release = t_int0 + crng.uniform(0.2, 0.6)
        else:
            t_release = min(t_arrive + crng.uniform(0.8, 6.0), hold_end)
        holds[side] = Hold(side, kinds[side], np.zeros(3), t_arrive - crng.uniform(0.55, 0.8), t_arrive,
                           t_release, t_release + crng.uniform(0.45, 0.7))
    planned = list(holds)
    planned_release = [hd.t_release if hd is not None else 0.0 for hd in holds]
    for attempt in range(ATTEMPTS):
        controls = make_controls(extra_lean, extra_roll)
        _, trunk_p = forward_kinematics(trunk_locals(controls), controls.pelvis_pos, off)
        short = False
        for side in range(2):
            hold = holds[side]
            if hold is None:
                continue
            # Each attempt fits the planned timing again (keeping the point once one was found).
            base = planned[side] if not hold.reachable else replace(planned[side], point=hold.point, reachable=True)
            shoulder = trunk_p[:, J[("L_Shoulder", "R_Shoulder")[side]]]
            fitted = fit_hold(base, chair, geo, body, crng, shoulder, arm_len[side], t, keep_point=attempt > 0)
            if fitted is None:
                short = True
            else:
                # A seated hold that reach cuts to under 60 % of its plan: lean towards it and retry.
                planned_len = planned_release[side] - fitted.t_arrive
                cut = hold.kind != "armrest" and fitted.t_release - fitted.t_arrive < 0.6 * planned_len
                short = short or (cut and attempt < ATTEMPTS - 1)
                holds[side] = fitted
        if not short or attempt == ATTEMPTS - 1:
            break
        # Some contact is out of reach: lean further towards the seat while the hands are down.
        for side in range(2):
            hold = holds[side]
            if hold is None or hold.kind == "armrest":
                continue
            release = max(hold.t_release, planned_release[side])
            w = ramp(t, hold.t_reach0, hold.t_arrive) - ramp(t, release, release + 0.5)
            extra_lean += np.radians(5.0) * w
            if holds[1 - side] is None or holds[1 - side].kind == "armrest":
                extra_roll += (1.0 if side == 0 else -1.0) * np.radians(5.0) * w
    holds = [hd if hd is not None and hd.reachable else None for hd in holds]

    # --- cross a leg if that is the style
    _, free_joints = solve(body, controls)
    planted_cross = np.zeros((n, 2), bool)
    if plan.style == "cross_legs":
        leg = int(rng.integers(2))
        sgn = 1.0 if leg == 0 else -1.0
        knee_other = free_joints[:, J[("R_Knee", "L_Knee")[leg]]]
        target = knee_other + np.array([-sgn * 0.05, -0.17, -0.15]) * h / 1.7
        cw = style_w
        controls.ankle_target[:, leg] = ankle_target[:, leg] * (1 - cw[:, None]) + target * cw[:, None]
        controls.foot_relax[:, leg] = cw
        controls.knee_pole[:, leg] = knee_pole[:, leg] + np.array([sgn * 0.3, 0, 0.8]) * cw[:, None]
        planted_cross[:, leg] = cw > 0.02

    # --- hands: free hands hang or rest on the thighs; contact hands reach, hold, let go.
    fwd = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros(n)], -1)
    up = np.array([0.0, 0.0, 1.0])
    contacts = np.full((2, 3), np.nan)
    hand_phase = np.zeros((n, 2))
    # Hands hang (moving with the trunk) until the thighs come level, then settle on the thighs,
    # and leave them again as the body rises (push off, then hang): held on a thigh that turns
    # upright, the arm was stretched to the IK's soft limit (elbow 5.7-6.4 deg at every stand-up,
    # and PoseNet learned it; issue 12, real takes never below 13.8).
    settle = ramp(t, t_drop0 + 0.55 * drop_len, t_seated + 0.3) - ramp(t, t_rise0 + 0.15 * rise_len,
                                                                        t_rise0 + 0.6 * rise_len)
    for side in range(2):
        sign = 1.0 if side == 0 else -1.0
        s = "LR"[side]
        out = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(n)], -1) * sign
        fk_palm = free_joints[:, J[f"{s}_Hand"]]
        hip, knee = free_joints[:, J[f"{s}_Hip"]], free_joints[:, J[f"{s}_Knee"]]
        thigh_rest = hip + 0.62 * (knee - hip) + up * 0.075 * h / 1.7 - out * 0.01
        target = fk_palm * (1 - settle[:, None]) + thigh_rest * settle[:, None]
        fk_dir = _unit(fk_palm - free_joints[:, J[f"{s}_Wrist"]])
        direction = _unit(_mix(fk_dir, _unit(fwd * 1.0 - up * 0.5), settle))
        # The elbow starts bent the way the hanging arm bends, so FK -> IK hands over smoothly.
        fk_elbow, fk_shoulder = free_joints[:, J[f"{s}_Elbow"]], free_joints[:, J[f"{s}_Shoulder"]]
        fk_pole = _unit(fk_elbow - 0.5 * (fk_shoulder + free_joints[:, J[f"{s}_Wrist"]]))
        pole = _unit(_mix(fk_pole, _unit(out * (0.3 if chair.has_arms else 0.7) - fwd * 0.7 - up * 0.3), settle))
        if plan.style == "lean_forward":
            target = _mix(target, knee + up * 0.06 + fwd * 0.02, style_w)
        if side == chin_hand:
            chin = free_joints[:, J["Head"]] + (fwd * 0.085 - up * 0.06) * h / 1.7
            target = _mix(target, chin, style_w)
            direction = _unit(_mix(direction, up + fwd * 0.2, style_w))
            pole = _unit(_mix(pole, -up + fwd * 0.5 + out * 0.2, style_w))
        hold = holds[side]
        if hold is not None:
            contacts[side] = hold.point
            reach = ramp(t, hold.t_reach0, hold.t_arrive) - ramp(t, hold.t_release, hold.t_free)
            arc = (np.sin(np.pi * np.clip((t - hold.t_reach0) / (hold.t_arrive - hold.t_reach0), 0, 1))
                   + np.sin(np.pi * np.clip((t - hold.t_release) / (hold.t_free - hold.t_release), 0, 1))) * 0.05
            target = _mix(target, np.broadcast_to(hold.point, target.shape), reach) + up * arc[:, None]
            direction = _unit(_mix(direction, _unit(fwd * 0.45 - up * 1.0 + out * 0.15), reach))
            # Elbows go back rather than out over an armrest when the hand is on the seat.
            out_w = 0.5 if hold.kind == "armrest" or not chair.has_arms else 0.1
            pole = _unit(_mix(pole, _unit(out * out_w - fwd * 0.8), reach))
            hand_phase[:, side] = (np.clip((t - hold.t_reach0) / (hold.t_arrive - hold.t_reach0), 0, 1)
                                   * (1 - np.clip((t - hold.t_release) / (hold.t_free - hold.t_release), 0, 1)))
        controls.hand_target[:, side] = target
        controls.hand_dir[:, side] = direction
        controls.elbow_pole[:, side] = pole
    ik_w = np.clip(ramp(t, t_sit0, t_sit0 + 0.5) - ramp(t, t_stood - 0.1, t_leave_walk0 + 0.4), 0, 1)
    controls.ik_weight = np.stack([ik_w, ik_w], -1)
    local, joints = solve(body, controls)
    contact_type = contact_type_of(kinds, holds)

    # --- annotations: actions, global phase, events
    sit_phase = np.clip((t - t_sit0) / (t_seated - t_sit0), 0, 1)
    stand_phase = np.clip((t - t_int_end) / (t_stood - t_int_end), 0, 1) if plan.stands_up else np.zeros(n)
    in_sit = (t >= t_sit0) & (t < (t_stood if plan.stands_up else np.inf))
    phase = np.where(walking & ~in_sit, walk_phase, 0.0)
    phase = np.where(in_sit, sit_phase * (1 - stand_phase), phase)
    hard = np.zeros((n, 3))
    hard[:, 0] = ~walking & ~in_sit
    hard[:, 1] = walking & ~in_sit
    hard[:, 2] = in_sit
    kernel = np.hanning(int(0.4 * FPS) | 1)
    kernel /= kernel.sum()
    soft = np.stack([np.convolve(np.pad(hard[:, k], len(kernel) // 2, mode="edge"), kernel, mode="valid")
                     for k in range(3)], -1)
    soft /= soft.sum(-1, keepdims=True)
    ev = {"walk_start": feet.first_lift, "walk_end": feet.last_land, "sit_start": int(round(t_sit0 * FPS)),
          "seated": int(round(t_seated * FPS)), "interaction_end": int(round(t_int_end * FPS)), "end": n - 1}
    if plan.stands_up and leave_feet is not None:
        ev.update({"stand_start": int(round(t_int_end * FPS)), "stood": int(round(t_stood * FPS)),
                   "leave_start": i_leave + leave_feet.first_lift, "leave_end": i_leave + leave_feet.last_land})

    return _to_world(plan, body, local, joints, soft.astype(np.float32), phase, hand_phase, contacts, geo,
                     ev, index, seed, contact_type)




def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def limit_pelvis_height(body: Body, c: Controls, reach: float = 0.985) -> np.ndarray:
    """Lower the pelvis where a leg could not reach its planted foot with a slightly bent knee
    (double support in long steps, stepping back to the seat), smoothly, never raising it."""
    off = body.offsets
    rot = pelvis_rotation(c)
    deficit = np.zeros(len(c.yaw))
    for side, (hip, knee, ankle) in enumerate((("L_Hip", "L_Knee", "L_Ankle"), ("R_Hip", "R_Knee", "R_Ankle"))):
        leg = reach * (np.linalg.norm(off[J[knee]]) + np.linalg.norm(off[J[ankle]]))
        hip_p = c.pelvis_pos + rot @ off[J[hip]]
        d = c.ankle_target[:, side] - hip_p
        horiz = np.linalg.norm(d[:, :2], axis=-1)
        max_drop = np.sqrt(np.maximum(leg**2 - horiz**2, 0.0))
        deficit = np.maximum(deficit, -d[:, 2] - max_drop)
    deficit = np.maximum(deficit, 0.0)
    widened = np.max(np.lib.stride_tricks.sliding_window_view(np.pad(deficit, 3, mode="edge"), 7), -1)
    kernel = np.hanning(9)
    kernel /= kernel.sum()
    smooth = np.convolve(np.pad(widened, 4, mode="edge"), kernel, mode="valid")
    return c.pelvis_pos[:, 2] - np.maximum(deficit, smooth)


def recline_angle(body: Body, chair: Chair, geo: SitGeometry) -> float:
    """How far back (radians, negative) the trunk can lean before the back touches the backrest."""
    if not chair.has_back:
        return -np.radians(3.0)
    angles = np.radians(np.arange(0, -36, -1.5))
    n = len(angles)
    c = _seated_trunk_controls(geo, angles)
    _, p = forward_kinematics(trunk_locals(c), c.pelvis_pos, body.offsets)
    pts, rad = [], []
    for a, b, r in (("Spine1", "Spine2", 0.055), ("Spine2", "Spine3", 0.058), ("Spine3", "Neck", 0.05)):
        for u in np.linspace(0, 1, 4):
            pts.append(p[:, J[a]] * (1 - u) + p[:, J[b]] * u)
            rad.append(r * body.height)
    pts_a = np.stack(pts, 1)  # (n, k, 3)
    d = chair.sdf(pts_a) - np.array(rad)[None]
    ok = d.min(1) > 0.012
    best = angles[0]
    for i in range(n):
        if not ok[i]:
            break
        best = angles[i]
    return float(best)


def _seated_trunk_controls(geo: SitGeometry, lean: np.ndarray) -> Controls:
    n = len(lean)
    z = np.zeros(n)
    z3 = np.zeros((n, 3))
    pelvis_pitch = 0.3 * lean
    spine = (lean - pelvis_pitch)[:, None] * np.array([0.4, 0.3, 0.3])
    return Controls(np.tile(geo.pelvis, (n, 1)), z, pelvis_pitch, z, z, spine, z3, z3, -0.35 * lean,
                    -0.25 * lean, z, np.zeros((n, 2, 3)), np.tile(np.eye(3), (n, 2, 1, 1)),
                    np.zeros((n, 2, 3)), np.zeros((n, 2)), np.zeros((n, 2)), np.zeros((n, 2, 3)),
                    np.zeros((n, 2, 3)), np.zeros((n, 2, 3)), np.zeros((n, 2)), np.zeros((n, 2)))


@dataclass
class Hold:
    """One hand's contact: the point, and when the hand starts reaching, arrives, lets go, is free."""

    side: int
    kind: str
    point: np.ndarray
    t_reach0: float
    t_arrive: float
    t_release: float
    t_free: float
    reachable: bool = False


def fit_hold(hold: Hold, chair: Chair, geo: SitGeometry, body: Body, rng: np.random.Generator,
             shoulder: np.ndarray, arm_len: float, t: np.ndarray, keep_point: bool) -> Hold | None:
    """Choose a contact point that the hand can reach at its planned arrival, and hold it only
    while it stays within reach (HOLD_REACH of the arm, so the elbow never locks straight).

    Returns None when no point of this kind is reachable at arrival; the caller then leans the
    trunk further towards the contacts and tries again.
    """
    for attempt in range(6):
        point = hold.point if keep_point and attempt == 0 and hold.reachable else \
            contact_point(chair, hold.side, hold.kind, geo, body, rng)
        ok = np.linalg.norm(shoulder - point, axis=-1) < HOLD_REACH * arm_len
        i_rel = min(int(round(hold.t_release * FPS)), len(t) - 1)
        # Arrive at the first reachable frame from a little before the planned arrival.
        window = np.arange(int(round((hold.t_arrive - 0.25) * FPS)), int(round((hold.t_arrive + 0.6) * FPS)))
        window = window[(window >= 0) & (window < min(len(t), i_rel))]
        hits = window[ok[window]] if len(window) else window
        if len(hits) == 0:
            continue
        i_arr = int(hits[0])
        shift = t[i_arr] - hold.t_arrive
        i_end = i_arr
        while i_end < i_rel and ok[i_end + 1]:
            i_end += 1
        if (i_end - i_arr) / FPS < 0.3:
            continue
        t_release = t[i_end] - 0.05
        return Hold(hold.side, hold.kind, point, hold.t_reach0 + shift, t[i_arr], t_release,
                    t_release + (hold.t_free - hold.t_release), True)
    return None


def contact_type_of(kinds: tuple[str | None, str | None], holds: list[Hold | None]) -> str:
    """The contact type that was actually realised (a hand whose contact was unreachable drops out)."""
    left, right = (kinds[0] if holds[0] else None), (kinds[1] if holds[1] else None)
    if left is None and right is None:
        return "none"
    if left == "edge" or right == "edge":
        return "seat_edge" if left and right else ("left_seat" if left else "right_seat")
    if left and right:
        return "both_armrests" if left == "armrest" else "both_seat"
    kind = left or right
    return f"{'left' if left else 'right'}_{'armrest' if kind == 'armrest' else 'seat'}"


def _mix(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    return a * (1 - w[:, None]) + b * w[:, None]


def _to_world(plan: Plan, body: Body, local: np.ndarray, joints: np.ndarray, action: np.ndarray,
              phase: np.ndarray, hand_phase: np.ndarray, contacts: np.ndarray, geo: SitGeometry,
              ev: dict[str, int], index: int, seed: int, contact_type: str) -> dict:
    pose = plan.chair_pose
    rz = rot_z(pose[3])
    local = local.copy()
    local[:, 0] = rz @ local[:, 0]
    root = joints[:, 0] @ rz.T + pose[:3]
    _, world_joints = forward_kinematics(local, root, body.offsets)
    mask = ~np.isnan(contacts[:, 0])
    contacts_w = np.where(mask[:, None], contacts @ rz.T + pose[:3], np.nan)
    labels = contact_labels(world_joints, lambda p: plan.chair.sdf(world_to_chair(p, pose)),
                            body.height, FPS)
    names = sorted(ev, key=lambda k: ev[k])
    return {
        "fps": np.int32(FPS), "sequence_id": f"seq_{index:05d}", "subject_id": np.int32(plan.subject.subject_id),
        "subject_height": np.float32(body.height), "rest_offsets": body.offsets.astype(np.float32),
        "chair_id": plan.chair.chair_id, "chair_family": plan.chair.spec.family,
        "chair_pose": pose.astype(np.float64),
        "local_rot": matrix_to_quat(local).astype(np.float32), "root_pos": root.astype(np.float32),
        "joints": world_joints.astype(np.float32), "action": action.astype(np.float32),
        "phase": phase.astype(np.float32), "hand_phase": hand_phase.astype(np.float32),
        "contact_labels": labels.astype(np.uint8), "contact_points": contacts_w.astype(np.float32),
        "contact_mask": mask, "contact_type": contact_type,
        "sit_target": (geo.pelvis @ rz.T + pose[:3]).astype(np.float32), "style": plan.style,
        "stands_up": np.bool_(plan.stands_up), "event_names": np.array(names),
        "event_frames": np.array([ev[k] for k in names], dtype=np.int32),
        "seed": np.int64(seed), "start_xy_chair": plan.start_xy.astype(np.float32),
    }

