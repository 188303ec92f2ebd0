"""Auto-regressive synthesis (paper section 4.5), numpy only: PoseNet every frame, ControlNet near
the chair, both through `couch_addon.core.nets`, features through `couch_addon.core.features`.

The root follows a planned track and the networks do the body. `plan_track` lays out where the
root goes with the capture's own planner (`core/path.py`): around the chair to its front, turn,
back onto the seat over the capture's median sit-down curve, optionally stand up and walk away.
Each step builds X_i exactly as the dataset does, with PoseNet's own J_i fed back and a phase
clock during the sit-down. Why a track and a clock rather than letting PoseNet steer:
docs/ARCHITECTURE.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike

from . import features as F
from . import sensors
from .mesh_field import MeshField
from .nets import Models
from .path import approach_path, turn_to, walk_track
from .postprocess import SEAT_ON, contact_weights, lock_contacts
from .procedural_chairs import chair_to_world, world_to_chair
from .skeleton import (
    JOINT_INDEX,
    NUM_NET_JOINTS,
    PARENTS,
    Body,
    facing_direction,
    forward_kinematics,
    global_to_local,
    joint_positions,
    rot_y,
    rot_z,
    sixd_to_matrix,
    smoothstep,
)
from .styles import apply_style, load_style_offsets, style_weights
from .threads import one_blas_thread

WINDOW = 61            # frames -30..30 around the pivot (index 30)
PIVOT_FRAME = 30
SIT = np.array([0.0, 0.0, 1.0])

# The track's timing and shape, from the capture (medians over 200 sequences, /tmp-free: rerun
# `model_export.evaluation.evaluate` to see them again): the root is 0.38 m in front of the seated pelvis when
# the sit-down starts, moves back onto it between 0.2 and 1.33 s, the phase goes 0 -> 1 in 1.4 s.
SIT_BACKUP = 0.38
SIT_ROOT_START, SIT_ROOT_END = 6, 40          # frames after sit start
SIT_SECONDS = 1.4
WALK_SPEED = 1.15                             # m/s, the capture's median cruising speed
IDLE_BEFORE = 0.5                             # s standing before walking off
TURN_SECONDS = 1.3                            # the final turn / back-up to the stand point
SEATED_SECONDS = 4.0                          # seated before standing up (when asked to)
STAND_SECONDS = 1.2
# The capture's stand-up root (median over 111 sequences): still for 11 frames after the stand
# start (the trunk leans forward), forward onto the feet by frame 33.
STAND_ROOT_START, STAND_ROOT_END = 11, 33
WALK_PHASE_FADE = 8                           # frames: the walk cycle eases to its nearer end before the pause
GOAL_BLEND = 10                               # frames: the goal moves from the seat to the walk's end
CONTROL_FADE = 10                             # frames: the control signal eases out after the stand start
CONTROL_FADE_DIST = 0.25                      # m: and in over this much of the approach inside CONTROL_RADIUS
SIT_PAUSE = 4                                 # frames standing still between the turn and the sit-down
LABEL_SMOOTH = 11                             # frames: the capture's soft action labels


@dataclass
class Scene:
    """What the rollout needs about the chair and the task, all in world coordinates."""

    field: MeshField
    chair_pose: np.ndarray          # (x, y, z, yaw) of the chair's canonical frame
    bounds: np.ndarray              # (2, 3) chair bounding box in its canonical frame
    goal_pos: np.ndarray            # seated pelvis target (3,)
    goal_yaw: float                 # heading when seated (the chair's facing)
    contacts: np.ndarray            # (2, 3) palm targets; NaN rows = no contact for that hand


@dataclass
class Track:
    """Where the root goes, per frame, in the world: ground position (T, 2), yaw (T,), action soft
    labels (T, 3), and the goal (position (T, 3), yaw (T,), action (T, 3)) as the dataset defines
    it: the seat until the stand-up starts, then where the walk away ends. Event frames too."""

    xy: np.ndarray
    yaw: np.ndarray
    action: np.ndarray
    goal_pos: np.ndarray
    goal_yaw: np.ndarray
    goal_action: np.ndarray
    sit_start: int
    seated: int
    stand_start: int | None = None
    stood: int | None = None
    walk_end: int | None = None      # the walk away stops here (standing still after it)

    def __len__(self) -> int:
        return len(self.xy)

    @cached_property
    def control_goal(self) -> np.ndarray:
        """(T, 3) the goal ControlNet's reach is measured from: the seat, also after the stand-up
        starts (the track's goal then leaves for the walk's end, 3 m in GOAL_BLEND frames, and
        measured from it the control signal dropped from 0.64 to 0 in two frames, a 30-56 m/s²
        head pop at every stand-up with contacts; issue 12). CONTROL_FADE eases it out instead."""
        if self.stand_start is None:
            return self.goal_pos
        out = self.goal_pos.copy()
        out[self.stand_start:] = self.goal_pos[self.stand_start - 1]
        return out

    def window(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The 61-frame window around frame i (clamped at the track's ends): its frame indices,
        root positions, yaws and action labels."""
        idx = np.clip(np.arange(i - PIVOT_FRAME, i + PIVOT_FRAME + 1), 0, len(self) - 1)
        root = np.concatenate([self.xy[idx], np.zeros((WINDOW, 1))], 1)
        return idx, root, self.yaw[idx], self.action[idx]


def plan_track(scene: Scene, body: Body, start: np.ndarray, start_yaw: float, frames: int,
               stand_up: bool = False) -> Track:
    """The root's track for a walk from `start` (world x, y) to the seat, with the capture's
    approach (around the chair, to a point in front, turn, back up), sit-down and stand-up."""
    pose = np.asarray(scene.chair_pose, float)
    goal_c = world_to_chair(np.asarray(scene.goal_pos, float)[None], pose)[0]
    start_c = world_to_chair(np.array([[start[0], start[1], 0.0]]), pose)[0, :2]
    lo, hi = scene.bounds[0, :2], scene.bounds[1, :2]
    grow = 0.32 * body.height / 1.7
    if np.all(start_c > lo - grow) and np.all(start_c < hi + grow):
        raise ValueError("the start point is inside the chair's footprint (or within "
                         f"{grow:.2f} m of it): move the start away from the chair")
    stand = goal_c[:2] + np.array([0.0, -SIT_BACKUP])
    approach_far = np.array([stand[0], min(lo[1] - grow - 0.2, stand[1] - 0.6)])
    approach = stand + np.array([0.0, -0.5])
    path = approach_path(start_c, approach_far, approach, lo - grow, hi + grow)
    walk = walk_track(path, WALK_SPEED, float(start_yaw - pose[3]), stand, 0.0, idle_before=IDLE_BEFORE,
                      turn_time=TURN_SECONDS)
    xy, yaw = [walk.xy], [walk.yaw]
    labels = [np.repeat([[1.0, 0.0, 0.0]], len(walk.xy), 0)]
    labels[0][walk.move_start:walk.move_end + 1] = [0.0, 1.0, 0.0]
    sit_start = len(walk.xy) + SIT_PAUSE
    seated = sit_start + int(round(SIT_SECONDS * F.FPS))
    n_pause = sit_start - len(walk.xy)
    xy.append(np.repeat(stand[None], n_pause, 0))
    yaw.append(np.zeros(n_pause))
    labels.append(np.repeat([[1.0, 0.0, 0.0]], n_pause, 0))
    # Sit down: the root goes back onto the seat goal along the capture's curve.
    n_seated = int(round(SEATED_SECONDS * F.FPS)) if stand_up else max(1, frames - sit_start)
    t = np.arange(seated - sit_start + n_seated)
    u = smoothstep((t - SIT_ROOT_START) / (SIT_ROOT_END - SIT_ROOT_START))[:, None]
    xy.append(stand + u * (goal_c[:2] - stand))
    yaw.append(np.zeros(len(t)))
    labels.append(np.repeat(SIT[None], len(t), 0))
    stand_start = stood = walk_end = None
    leave_end, leave_yaw = None, 0.0
    if stand_up:
        stand_start = sit_start + len(t)
        n_rise = int(round(STAND_SECONDS * F.FPS))
        # The capture's stand-up: still "sit" until stood (its labels), the root forward over the
        # feet along its median curve (the pelvis rising 3-4 frames behind it). Labelled "walk"
        # and moving from the first frame, PoseNet stood up straight over the seat in 0.2 s.
        u = smoothstep((np.arange(1, n_rise + 1) - STAND_ROOT_START) / (STAND_ROOT_END - STAND_ROOT_START))[:, None]
        xy.append(goal_c[:2] + u * (stand - goal_c[:2]))
        yaw.append(np.zeros(n_rise))
        labels.append(np.repeat(SIT[None], n_rise, 0))
        stood = stand_start + n_rise
        side = 1.0 if start_c[0] >= goal_c[0] else -1.0     # leave towards the side it came from
        p1 = stand + np.array([0.0, -0.9])
        p2 = p1 + np.array([np.sin(0.7 * side), -np.cos(0.7 * side)]) * 2.5
        leave = walk_track(np.array([stand, p1, p2]), WALK_SPEED, 0.0, None, None, idle_before=0.2)
        lab = np.repeat([[1.0, 0.0, 0.0]], len(leave.xy), 0)
        lab[leave.move_start:leave.move_end + 1] = [0.0, 1.0, 0.0]
        xy.append(leave.xy)
        yaw.append(leave.yaw)
        labels.append(lab)
        leave_end, leave_yaw = leave.xy[-1], float(leave.yaw[-1])
        walk_end = stood + leave.move_end
    xy_c, yaw_c, act = np.concatenate(xy), np.concatenate(yaw), np.concatenate(labels)
    if len(xy_c) < frames:     # hold the last state (seated, or standing where the walk ended)
        pad = frames - len(xy_c)
        xy_c = np.vstack([xy_c, np.repeat(xy_c[-1:], pad, 0)])
        yaw_c = np.concatenate([yaw_c, np.full(pad, yaw_c[-1])])
        act = np.vstack([act, np.repeat([SIT if not stand_up else np.array([1.0, 0.0, 0.0])], pad, 0)])
    kernel = np.ones(LABEL_SMOOTH) / LABEL_SMOOTH
    half = LABEL_SMOOTH // 2
    act = np.stack([np.convolve(np.pad(act[:, k], half, mode="edge"), kernel, mode="valid") for k in range(3)], -1)

    n = len(xy_c)
    world_xy = chair_to_world(np.concatenate([xy_c, np.zeros((n, 1))], 1), pose)[:, :2]
    world_yaw = yaw_c + pose[3]
    goal_pos = np.repeat(np.asarray(scene.goal_pos, float)[None], n, 0)
    goal_yaw = np.full(n, float(scene.goal_yaw))
    goal_action = np.repeat(SIT[None], n, 0)
    if stand_start is not None:
        end = chair_to_world(np.array([[leave_end[0], leave_end[1], 0.0]]), pose)[0]
        end[2] = body.standing_pelvis_height
        # The goal hands over from the seat to the walk's end over GOAL_BLEND frames: switched in
        # one frame, the head jerked (60-90 m/s²) at every stand start (issue 12).
        w = smoothstep(np.arange(1, n - stand_start + 1) / (GOAL_BLEND + 1))[:, None]
        goal_pos[stand_start:] += w * (end - goal_pos[stand_start:])
        turn = turn_to(leave_yaw + pose[3], float(scene.goal_yaw)) - float(scene.goal_yaw)
        goal_yaw[stand_start:] += w[:, 0] * turn
        goal_action[stand_start:] += w * (np.array([0.0, 1.0, 0.0]) - goal_action[stand_start:])
    return Track(world_xy, world_yaw, act, goal_pos, goal_yaw, goal_action, sit_start, seated, stand_start, stood,
                 walk_end)


@dataclass
class State:
    joints: np.ndarray               # (24, 3) world
    glob_rot: np.ndarray             # (22, 3, 3) world
    prev_joints: np.ndarray          # (24, 3) one frame earlier
    root: np.ndarray                 # (3,) on the floor
    yaw: float
    phase: float = 0.0
    sitting: bool = False            # the phase is the sit-down's 0 -> 1 (else the walk cycle)
    history_hand_phase: list[np.ndarray] = field(default_factory=list)
    control: np.ndarray | None = None        # (56,) last ControlNet output (C+)
    control_state: object | None = None
    net_j: np.ndarray | None = None          # (264,) PoseNet's own J_{i} (root frame of i), fed back as X_i's J
    local_rot: np.ndarray | None = None      # (24, 3, 3) the output pose: locals, the root's in the world
    labels: np.ndarray | None = None         # (5,) predicted contact labels (pelvis, hands, feet)


def standing_pose(body: Body, start: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Standing with the arms hanging (the capture's idle pose): world joints (24, 3) and global
    rotations (24, 3, 3) at `start` facing `yaw`."""
    local = np.tile(np.eye(3), (24, 1, 1))
    local[0] = rot_z(yaw)
    for side, sign in (("L", 1.0), ("R", -1.0)):
        local[JOINT_INDEX[f"{side}_Shoulder"]] = rot_y(sign * np.radians(87.0))
        local[JOINT_INDEX[f"{side}_Elbow"]] = rot_z(-sign * np.radians(14.0))
    pelvis = np.array([start[0], start[1], body.standing_pelvis_height - 0.012 * body.height])
    glob, joints = forward_kinematics(local, pelvis, body.offsets)
    return joints, glob


def standing_state(body: Body, start: np.ndarray, yaw: float) -> State:
    """The capture's idle standing pose at `start` facing `yaw`, with a still history."""
    joints, glob = standing_pose(body, start, yaw)
    root = np.array([start[0], start[1], 0.0])
    st = State(joints, glob[:NUM_NET_JOINTS], joints.copy(), root, float(yaw))
    st.history_hand_phase = [np.zeros(2) for _ in range(PIVOT_FRAME + 1)]
    st.local_rot = global_to_local(glob)
    return st


def control_active(i: int, st: State, scene: Scene, track: Track) -> np.ndarray:
    """(2,) which hands ControlNet drives at frame i: a contact, near the seat goal, before standing
    up (and over the CONTROL_FADE frames the signal eases out, `control_weight`)."""
    near = np.linalg.norm((track.control_goal[i] - st.root)[:2]) < F.CONTROL_RADIUS
    seat_goal = track.stand_start is None or i < track.stand_start + CONTROL_FADE
    return ~np.isnan(scene.contacts[:, 0]) & near & seat_goal


def control_weight(frame: ArrayLike, distance: ArrayLike, stand_start: ArrayLike) -> np.ndarray:
    """How much of the control signal PoseNet sees at `frame`, the root `distance` m on the ground
    from the goal (arrays broadcast; `stand_start` < 0: no stand-up): it eases in over
    CONTROL_FADE_DIST inside CONTROL_RADIUS and out over CONTROL_FADE frames from the stand start.
    Switched on and off in one frame, the hands' signal appearing or vanishing jerked the head by
    60-90 m/s² (issue 12). One formula for the single and the batched rollout."""
    w = np.clip((F.CONTROL_RADIUS - np.asarray(distance, float)) / CONTROL_FADE_DIST, 0.0, 1.0)
    frame, stand_start = np.asarray(frame), np.asarray(stand_start)
    fade = np.clip(1.0 - (frame - stand_start + 1) / (CONTROL_FADE + 1), 0.0, 1.0)
    return np.where((stand_start >= 0) & (frame >= stand_start), w * fade, w)


def posenet_input(i: int, st: State, scene: Scene, track: Track, active: np.ndarray,
                  baseline: bool = False, control: np.ndarray | None = None) -> np.ndarray:
    """X_i in the PoseNet input layout, the trajectory and goal from the track; `active` from
    `control_active`; `control` is C_i (ControlNet's output of the previous frame), default st.control."""
    idx, root, yaw, action = track.window(i)
    frames = np.array([PIVOT_FRAME])
    goal_dir = facing_direction(track.goal_yaw[idx])
    if baseline:
        hands = st.joints[[JOINT_INDEX["L_Hand"], JOINT_INDEX["R_Hand"]]]
        rel = (rot_z(st.yaw).T @ (hands - np.nan_to_num(scene.contacts)).T).T
        control = F.baseline_control(rel[None], active[None])[0]
    else:
        control = control if control is not None else st.control
        control = control if control is not None else np.zeros(F.CONTROL_SIZE)
        control = _anchor_control(_mask_control(control, active), st, scene, active)
        if active.any():
            dist = float(np.linalg.norm((track.control_goal[i] - st.root)[:2]))
            stand = -1 if track.stand_start is None else track.stand_start
            control = np.asarray(control, np.float64) * float(control_weight(i, dist, stand))
    cub, cyl = sensors.sense(scene.field, scene.bounds, scene.chair_pose, st.root, st.yaw)
    if st.net_j is not None:
        j_block = st.net_j
    else:
        j_block = F.joint_block(st.joints[None], st.glob_rot[None], st.root[None], np.array([st.yaw]),
                                st.prev_joints[None])[0]
    return np.concatenate([
        j_block,
        F.trajectory_block(root, yaw, action, frames)[0],
        F.goal_block(root, yaw, track.goal_pos[idx], goal_dir, track.goal_action[idx], frames)[0],
        F.phase_input_block(np.array([st.phase]), np.array([st.sitting]))[0],
        control, cub, cyl,
    ])


def _anchor_control(control: np.ndarray, st: State, scene: Scene, active: np.ndarray) -> np.ndarray:
    """C as PoseNet was trained on it: key 0 is the palm relative to its contact now (in this
    frame's root frame), and ControlNet's later keys are shifted by the same correction, fading out
    over the second (`model_export/scheduled.py` rebuilds C the same way). Without this, key 0 is
    ControlNet's guess of the next frame's palm and the contact cannot be read off C exactly."""
    if not active.any():
        return control
    out = control.copy()
    hands = st.joints[[JOINT_INDEX["L_Hand"], JOINT_INDEX["R_Hand"]]]
    rel = (hands - np.nan_to_num(scene.contacts)) @ rot_z(st.yaw)        # world -> root frame
    keys = out[:42].reshape(2, len(F.CONTROL_OFFSETS), 3)
    fade = np.linspace(1.0, 0.0, len(F.CONTROL_OFFSETS))[:, None]
    for h in np.flatnonzero(active):
        keys[h] += (rel[h] - keys[h, 0]) * fade
    out[:42] = keys.reshape(-1)
    return out


def _mask_control(control: np.ndarray, active: np.ndarray) -> np.ndarray:
    out = control.copy()
    for h in range(2):
        if not active[h]:
            out[h * 21:(h + 1) * 21] = 0.0
            out[42 + h * 7:42 + (h + 1) * 7] = 0.0
    return out


# The sit phase never moves faster than the capture's fastest transitions (its phase ramps run
# 31-79 frames sitting down and 28-69 standing up, over the first 200 sequences): PoseNet's raw Phi
# jumps (0.58 on the first sit-down frame after a walk, 1 -> 0.6 in two frames at the stand-up),
# and the pose and the grounding follow the phase, so a jump there is a pop in the body.
SIT_FASTEST_SECONDS = 1.0
STAND_FASTEST_SECONDS = 0.9


def phase_clock(i: int, predicted: np.ndarray, st: State, track: Track) -> tuple[float, bool]:
    """Phi for frame i+1 and whether it is the sit phase. Walking: the network's cycle. Sitting
    down: the network's, but never slower than the capture's median sit-down and never faster
    than its fastest, from 0; seated: 1; standing up: the same two bounds back to 0. The capture's
    phase is 0 while standing still before the sit-down; fed the walk cycle there (near 1, "seated"
    in the sit phase's terms) PoseNet started lowering the body, and the sit phase's 0 then pulled
    it back up (a pop), so the cycle fades to its nearer end over WALK_PHASE_FADE frames and the
    pause is 0."""
    nxt = i + 1
    if track.stand_start is not None and nxt >= track.stand_start:
        if track.stood is not None and nxt >= track.stood:
            # The walk away ends standing still: the cycle eases to its nearer end and stays 0,
            # as before the sit-down (wrapping 0.95 -> 0 as the root stopped, the head popped).
            return _ease_walk_phase(nxt, _walk_phase(predicted), track.walk_end), False
        clock = 1.0 - (nxt - track.stand_start) / (STAND_SECONDS * F.FPS)
        prev = st.phase if st.sitting else 1.0
        fastest = prev - 1.0 / (STAND_FASTEST_SECONDS * F.FPS)
        return _clip(max(float(min(predicted[0], clock, prev)), fastest), 0.0, 1.0), True
    if nxt >= track.sit_start:
        clock = (nxt - track.sit_start) / (SIT_SECONDS * F.FPS)
        prev = st.phase if st.sitting else 0.0
        fastest = prev + 1.0 / (SIT_FASTEST_SECONDS * F.FPS)
        return _clip(min(float(max(predicted[0], clock, prev)), fastest), 0.0, 1.0), True
    return _ease_walk_phase(nxt, _walk_phase(predicted), track.sit_start - SIT_PAUSE), False


def _ease_walk_phase(nxt: int, walk: float, stop: int | None) -> float:
    """The walk cycle at frame `nxt`, eased to its nearer end over the WALK_PHASE_FADE frames
    before `stop` (None: never) and 0 from there on (standing still)."""
    if stop is None or nxt < stop - WALK_PHASE_FADE:
        return walk
    if nxt >= stop:
        return 0.0
    w = (nxt - stop + WALK_PHASE_FADE + 1) / (WALK_PHASE_FADE + 1)
    return walk + ((1.0 - 1e-6 if walk >= 0.5 else 0.0) - walk) * w


def _clip(v: float, lo: float, hi: float) -> float:
    """float(np.clip(v, lo, hi)) for a Python float, NaN included, without numpy's scalar overhead
    (the rollout calls this every frame)."""
    return lo if v < lo else hi if v > hi else v


_PELVIS_XY = F.POSENET_OUTPUT.slice("J").start + np.arange(2)


def pelvis_on_root(y: np.ndarray) -> np.ndarray:
    """PoseNet's output (..., 321) with the pelvis's ground offset from the root set to 0: the root
    is the pelvis projected on the floor, so that offset is 0 in every training frame and the loss
    never constrains it (its normalised std is the floor 1); the track decides where the pelvis is."""
    y = np.array(y, copy=True)
    y[..., _PELVIS_XY] = 0.0
    return y


def apply_output(i: int, st: State, y: np.ndarray, body: Body, track: Track) -> State:
    """Move to frame i+1: the root from the track, the body from PoseNet's output Y_{i+1}."""
    o = F.POSENET_OUTPUT
    nxt = min(i + 1, len(track) - 1)
    root = np.array([track.xy[nxt, 0], track.xy[nxt, 1], 0.0])
    yaw = float(track.yaw[nxt])
    rot = rot_z(yaw)
    y = pelvis_on_root(y)
    j = y[o.slice("J")].reshape(NUM_NET_JOINTS, 12)
    pelvis = j[0, :3] @ rot.T + root
    glob22 = rot @ sixd_to_matrix(j[:, 3:9])
    # Pose by FK of the predicted rotations on the body's own bones (`joint_positions`): bones stay
    # rigid, and the joints are what a rig keyed with these rotations shows. Palms (22, 23) follow
    # the wrists.
    glob = np.concatenate([glob22, glob22[[PARENTS[22], PARENTS[23]]]])
    local = global_to_local(glob)
    phase, sitting = phase_clock(i, y[o.slice("Phi")], st, track)
    # Grounding: PoseNet's pelvis height drifts down when it is fed its own J (the whole body sinks
    # 5-7 cm into the floor within a second of walking); standing and walking, the lower foot is on
    # the floor, so the body is lifted (or lowered) onto it, handing over to the seat while sitting.
    # The corrected J is what is fed back, so the drift does not accumulate.
    net_j = y[o.slice("J")].copy()
    joints = joint_positions(glob[None], pelvis[None], body.offsets)[0]
    feet = [JOINT_INDEX["L_Foot"], JOINT_INDEX["R_Foot"]]
    shift = (body.rest_joints[feet[0], 2] - joints[feet, 2].min()) * ((1.0 - phase) if sitting else 1.0)
    joints = joints + np.array([0.0, 0.0, shift])          # FK commutes with moving the pelvis
    net_j.reshape(NUM_NET_JOINTS, 12)[:, 2] += shift
    return State(joints, glob[:NUM_NET_JOINTS], st.joints, root, yaw, phase, sitting, st.history_hand_phase,
                 st.control, st.control_state, net_j, local, y[o.slice("contacts")].copy())


def _walk_phase(phi: np.ndarray) -> float:
    """The walk cycle from the predicted (Phi, sin, cos): the angle gives the cycle, the raw value
    picks the side of the wrap (so an idle 0 does not read as 0.99)."""
    angle = (float(np.arctan2(phi[1], phi[2])) / (2 * np.pi)) % 1.0    # the angle in phi's float32
    p0 = float(phi[0])
    best = angle - 1.0 if abs(angle - 1.0 - p0) < abs(angle - p0) else angle    # min(..., key=): ties, NaN
    return _clip(best, 0.0, 1.0 - 1e-6)


def controlnet_step(models: Models, st: State, scene: Scene, active: np.ndarray) -> State:
    """ControlNet's C+ for the next frame from the palms' straight lines and the phase window;
    `active` from `control_active`."""
    contacts = np.nan_to_num(scene.contacts)
    hands = st.joints[[JOINT_INDEX["L_Hand"], JOINT_INDEX["R_Hand"]]][None]
    line = F.hand_line_block(hands, contacts, active[None], np.array([st.yaw]), np.array([0]))[0]
    ph = np.zeros((WINDOW, 2))
    for k in range(PIVOT_FRAME + 1):
        ph[PIVOT_FRAME - k] = st.history_hand_phase[-1 - k]
    if st.control is not None:
        fut = st.control[42:].reshape(2, 7).T  # keys 0..6 over [0, 1] s
        for k, off in enumerate(F.CONTROL_OFFSETS[1:], start=1):
            ph[PIVOT_FRAME + off] = fut[k]
    window = F.hand_phase_window_block(ph, np.repeat(active[None], WINDOW, 0), np.array([PIVOT_FRAME]))[0]
    state = st.control_state if st.control_state is not None else models.controlnet.init_state(1)
    out, state = models.controlnet.step(np.concatenate([line, window])[None], state)
    c = _mask_control(out[0], active)
    hand_phase = np.clip(c[42:].reshape(2, 7)[:, 0], 0, 1)
    st.control, st.control_state = c, state
    st.history_hand_phase = st.history_hand_phase[-PIVOT_FRAME:] + [hand_phase]
    return st


INPUT_CLIP = 4.0  # standard deviations: keeps a drifting rollout inside what PoseNet was trained on


def clip_to_data(models: Models, x: np.ndarray) -> np.ndarray:
    n = models.posenet.norm
    std = 1.0 / n.x_inv_std
    return np.clip(x, n.x_mean - INPUT_CLIP * std, n.x_mean + INPUT_CLIP * std)


def sit_phase(out: dict[str, np.ndarray]) -> np.ndarray:
    """(T,) the sit phase of a rollout's frames: 0 -> 1 sitting down, 1 seated, 1 -> 0 standing
    up, 0 while walking (the walk cycle is not a sit phase)."""
    return np.where(out["sitting"], out["phase"], 0.0)


def is_baseline(models: Models) -> bool:
    """The NSM+Control baseline's model file (PoseNet sees the contacts directly, no ControlNet)."""
    return models.config.get("control") == "baseline"


def rollout(models: Models, body: Body, scene: Scene, start: np.ndarray, start_yaw: float,
            frames: int, stand_up: bool = False, progress: Callable[[float], None] | None = None,
            ) -> dict[str, np.ndarray]:
    """Synthesise `frames` frames; returns world joints (T, 24, 3), global rotations (T, 22, 3, 3),
    local rotations (T, 24, 3, 3), root (T, 3), yaw (T,), phase (T,), hand phases (T, 2), sitting
    (T,), predicted contact labels (T, 5), and the track's event frames.

    Runs as a batch of one through `batched_rollout.rollout_batch` (the same steps as
    `rollout_reference`, with the track-only inputs precomputed and fewer numpy calls a frame)."""
    from .batched_rollout import rollout_batch

    return rollout_batch(models, body, [scene], [np.asarray(start, float)], start_yaw, frames, stand_up, progress)[0]


@one_blas_thread     # as `rollout`: BLAS threads split a product's sums differently (4e-8 m apart in 240 frames)
def rollout_reference(models: Models, body: Body, scene: Scene, start: np.ndarray, start_yaw: float,
                      frames: int, stand_up: bool = False, progress: Callable[[float], None] | None = None,
                      ) -> dict[str, np.ndarray]:
    """The rollout one step at a time through `posenet_input`, `controlnet_step` and `apply_output`:
    the readable definition that `rollout` (batched) must reproduce (tests compare them)."""
    track = plan_track(scene, body, start, start_yaw, frames + 1, stand_up)
    st = standing_state(body, track.xy[0], float(track.yaw[0]))
    baseline = is_baseline(models)
    keys = ("joints", "glob_rot", "local_rot", "root", "yaw", "phase", "hand_phase", "sitting", "labels")
    out: dict[str, list] = {k: [] for k in keys}
    for i in range(frames):
        active = control_active(i, st, scene, track)
        # ControlNet at frame i plans C+_{i+1}, which PoseNet uses at frame i+1; at frame i it uses
        # the plan made one frame earlier (C_i, as in training), or this one on the first frame.
        control = st.control
        if not baseline and models.controlnet is not None and active.any():
            st = controlnet_step(models, st, scene, active)
            control = st.control if control is None else control
        else:
            st.history_hand_phase = st.history_hand_phase[-PIVOT_FRAME:] + [np.zeros(2)]
        x = posenet_input(i, st, scene, track, active, baseline, control)
        y = models.posenet(clip_to_data(models, x))
        st = apply_output(i, st, y, body, track)
        for k, v in zip(keys, (st.joints, st.glob_rot, st.local_rot, st.root, st.yaw, st.phase,
                               st.history_hand_phase[-1], st.sitting, st.labels), strict=True):
            out[k].append(v)
        if progress is not None and ((i + 1) % F.FPS == 0 or i + 1 == frames):
            progress((i + 1) / frames)
    res = {k: np.asarray(v) for k, v in out.items()}
    res["events"] = np.array([track.sit_start, track.seated, track.stand_start or -1, track.stood or -1])
    return res


# ---------------------------------------------------------------- the public API (add-on, evaluation)

@dataclass
class Motion:
    """A synthesised clip at 30 fps, ready to key: `local_rot` (T, 24, 3, 3) SMPL local rotations
    (the pelvis's is its world rotation), `pelvis` (T, 3) world positions, `joints` (T, 24, 3) world
    positions by FK on the body, `phase` (T,), `hand_phase` (T, 2), `sitting` (T,) bool, and the
    contacts (2, 3) it aimed at (NaN rows: no contact)."""

    local_rot: np.ndarray
    pelvis: np.ndarray
    joints: np.ndarray
    phase: np.ndarray
    hand_phase: np.ndarray
    sitting: np.ndarray
    contacts: np.ndarray
    events: np.ndarray                  # frames of sit start, seated, stand start, stood (-1: none)
    fps: int = F.FPS

    @property
    def frames(self) -> int:
        return len(self.pelvis)

    def seconds_to_sit(self, margin: float = 1.0) -> float | None:
        """None when the clip reaches the seat; else the duration it needs to (the track's seated
        frame plus `margin` s seated), so a bake too short to sit can say how long to make it."""
        seated = int(self.events[1])
        if 0 <= seated < self.frames:
            return None
        return (seated if seated >= 0 else 2 * self.frames) / self.fps + margin


def make_scene(field: MeshField, chair_pose: np.ndarray, goal_pos: np.ndarray,
               contacts: np.ndarray | None = None, bounds: np.ndarray | None = None) -> Scene:
    """A Scene from a chair field built in the chair's canonical frame (origin on the floor under
    the seat, the sitter facing -Y), the chair's world pose (x, y, z, yaw), the seated pelvis goal
    and per-hand world contacts ((2, 3), NaN row or None for no contact)."""
    pose = np.asarray(chair_pose, float)
    c = np.full((2, 3), np.nan) if contacts is None else np.asarray(contacts, float).reshape(2, 3)
    b = field.bounds if bounds is None else np.asarray(bounds, float)
    return Scene(field, pose, b, np.asarray(goal_pos, float), float(pose[3]), c)


SEATED_STYLES = ("idle", "lean_back", "lean_forward", "cross_legs", "chin_on_hand", "network")
PLANTED_FEET = {"cross_legs": (False, True)}   # which feet stay on the floor while seated, per style
_STYLE_CACHE: dict[str, dict[str, np.ndarray]] = {}


def style_offsets(style: str) -> np.ndarray | None:
    """The seated style's pose offsets (`core/styles.py`); None for "network" (as PoseNet sits)."""
    if style == "network":
        return None
    if "offsets" not in _STYLE_CACHE:
        _STYLE_CACHE["offsets"] = load_style_offsets()
    offsets = _STYLE_CACHE["offsets"]
    if style not in offsets:
        raise ValueError(f"seated style {style!r} needs weights/seated_styles.npz "
                         "(python -m model_export.training.styles), which is missing; "
                         "use the 'network' style or reinstall the add-on")
    return offsets[style]


def synthesize(models: Models, body: Body, scene: Scene, start: np.ndarray, start_yaw: float, *,
               seconds: float = 16.0, stand_up: bool = False, contact_lock: bool = True, style: str = "idle",
               progress: Callable[[float], None] | None = None) -> Motion:
    """Walk from `start` (x, y on the floor) facing `start_yaw`, sit on the chair touching the
    contacts, (optionally) stand up; `seconds` of motion at 30 fps. `progress(fraction)` is called
    about once a second of motion. Raises ValueError on inputs the networks cannot use."""
    if models.posenet is None:
        raise ValueError(f"{models.path} holds no PoseNet")
    if style not in SEATED_STYLES:
        raise ValueError(f"unknown seated style {style!r}; one of {', '.join(SEATED_STYLES)}")
    frames = int(round(seconds * F.FPS))
    if frames < 1:
        raise ValueError("seconds must be positive")
    out = rollout(models, body, scene, np.asarray(start, float)[:2], float(start_yaw), frames, stand_up, progress)
    return finish_motion(out, body, scene, frames, contact_lock, style)


@one_blas_thread
def finish_motion(out: dict[str, np.ndarray], body: Body, scene: Scene, frames: int, contact_lock: bool,
                  style: str) -> Motion:
    """A rollout's output as a Motion: the seated style layered on, then the contact lock (the same
    for one clip or each of a batch of variants)."""
    local, joints = out["local_rot"], out["joints"]
    offsets = style_offsets(style)
    if offsets is not None:
        seated, stand_start = int(out["events"][1]), int(out["events"][2])
        local = apply_style(local, out["yaw"], offsets, style_weights(frames, seated, stand_start))
        joints = forward_kinematics(local, joints[:, 0], body.offsets)[1]
    if contact_lock:
        weights = contact_weights(joints, out["hand_phase"], scene.contacts, sit_phase(out))
        # Feet the network says are down and that are still near the floor (a crossed leg is not);
        # with a style, seated feet stay planted where they landed (the network alone sometimes
        # keeps a leg raised, its average of the capture's crossed legs).
        feet = (out["labels"][:, 3:5] > 0.5) & (joints[:, [10, 11], 2] < body.rest_joints[10, 2] + 0.04)
        if offsets is not None:
            seated_now = style_weights(frames, seated, stand_start) > 0
            feet |= seated_now[:, None] & np.array(PLANTED_FEET.get(style, (True, True)))[None]
        seated_w = smoothstep((sit_phase(out) - SEAT_ON[0]) / (SEAT_ON[1] - SEAT_ON[0]))
        local, joints = lock_contacts(local, joints[:, 0], body, scene.contacts, weights, feet,
                                      sdf=sensors.posed_sdf(scene.field, scene.chair_pose), seated=seated_w)
    return Motion(local, joints[:, 0].copy(), joints, out["phase"], out["hand_phase"], out["sitting"],
                  scene.contacts.copy(), out["events"])


@one_blas_thread
def sample_contacts(models: Models, field: MeshField, chair_pose: np.ndarray, n: int = 1, seed: int = 0,
                    bounds: np.ndarray | None = None, seat: np.ndarray | None = None) -> np.ndarray:
    """ContactNet proposals for the seat at `seat` (the world sit target; default: the chair
    frame's origin, the seat centre of a one-seat chair): (n, 2, 3) world palm targets, a NaN row where the
    sample says that hand has no contact. Seeded: the same seed gives the same samples."""
    if models.contactnet is None:
        raise ValueError(f"{models.path} holds no ContactNet")
    pose = np.asarray(chair_pose, float)
    b = field.bounds if bounds is None else np.asarray(bounds, float)
    seat_xy = np.zeros(2) if seat is None else world_to_chair(np.asarray(seat, float)[None], pose)[0, :2]
    box = F.contactnet_box(seat_xy)
    cond = F.contactnet_condition(sensors.chair_occupancy(field, box), b, box)
    unit, present = models.contactnet.sample(cond, n, np.random.default_rng(seed))
    local = F.unit_to_contacts(unit.reshape(n, 2, 3).astype(np.float64), box)
    world = chair_to_world(local.reshape(-1, 3), pose).reshape(n, 2, 3)
    world[present < 0.5] = np.nan
    return world
