"""N scenes advanced together: the rollout of `core/rollout.py`, batched over scenes.

Why: an animator wants several takes to choose from, and one PoseNet call on 8 rows costs far less
than 8 calls (`nets._matmul`), while the per-frame Python and numpy overhead (features, sensors,
FK, grounding) is paid once per frame instead of once per scene. Every step is the single
rollout's, row by row: features from the same block formulas, the networks row-exact (one gemv
per row), FK per level of the tree. So each scene's motion equals what `rollout.rollout` gives
for it alone (the tests check it to 1e-6; it is bit-identical here), and `rollout.rollout` itself
runs through this code with N = 1.

Scenes may differ in everything a Scene holds (contacts, goal, even the chair) and in body,
start, start yaw, length and stand-up; scenes on the same chair share one sensor call per frame.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import SimpleNamespace
from typing import TypeVar

import numpy as np

from . import features as F
from . import sensors
from .nets import Models
from .rollout import (
    CONTROL_FADE,
    INPUT_CLIP,
    PIVOT_FRAME,
    SEATED_STYLES,
    Motion,
    Scene,
    Track,
    control_weight,
    is_baseline,
    phase_clock,
    plan_track,
    standing_state,
)
from .skeleton import (
    JOINT_INDEX,
    NUM_NET_JOINTS,
    PARENTS,
    Body,
    facing_direction,
    global_to_local,
    joint_positions,
    rot_z,
    sixd_to_matrix,
)
from .threads import one_blas_thread

_T = TypeVar("_T")
_HANDS = slice(JOINT_INDEX["L_Hand"], JOINT_INDEX["R_Hand"] + 1)     # the palms, 22 and 23
_FEET = slice(JOINT_INDEX["L_Foot"], JOINT_INDEX["R_Foot"] + 1)      # 10 and 11
_WRISTS = slice(int(PARENTS[_HANDS.start]), int(PARENTS[_HANDS.start + 1]) + 1)
assert _HANDS == slice(22, 24) and _WRISTS == slice(20, 22) and _FEET == slice(10, 12)
_KEYS = len(F.CONTROL_OFFSETS)
_PAST = PIVOT_FRAME // 5 + 1     # trajectory keys up to the pivot (the phase window's past)
_FADE = np.linspace(1.0, 0.0, _KEYS)[:, None]
_LINE = np.linspace(1.0, 0.0, _KEYS)[None, :, None, None]
_OUT = F.POSENET_OUTPUT
_J, _PHI, _LABELS = _OUT.slice("J"), _OUT.slice("Phi"), _OUT.slice("contacts")
_PELVIS_XY = slice(_J.start, _J.start + 2)   # rollout.pelvis_on_root
_IN = F.POSENET_INPUT
_XJ, _XT, _XG, _XPHI, _XC, _XI, _XE = (_IN.slice(b) for b in ("J", "T", "G", "Phi", "C", "I", "E"))
assert _XI.stop == _XE.start and _XE.stop == _IN.size     # the sensors are X's tail (`_static_inputs`)
# Frames of track-only inputs computed at once: _CHUNK_ROWS scene-frames, at least _CHUNK frames (their
# memory: 110 kB a frame a scene; their fixed cost, ~0.3 ms a chunk, spread over more frames for few scenes).
_CHUNK, _CHUNK_ROWS = 32, 128


def _per_scene(value: _T | Sequence[_T], n: int, what: str) -> list[_T]:
    """One value for every scene: a sequence of n, or one value for all."""
    if isinstance(value, list | tuple | np.ndarray):
        if len(value) != n:
            raise ValueError(f"{len(value)} {what} for {n} scenes")
        return list(value)
    return [value] * n  # type: ignore[list-item]


@dataclass
class _Tracks:
    """The scenes' tracks padded to one length with their last frame (a window past a track's end
    reads its last frame, as `Track.window` clamps it)."""

    xy: np.ndarray          # (N, P, 2)
    yaw: np.ndarray         # (N, P)
    action: np.ndarray      # (N, P, 3)
    goal_pos: np.ndarray    # (N, P, 3)
    goal_dir: np.ndarray    # (N, P, 2) facing direction of the goal yaw
    goal_action: np.ndarray
    length: np.ndarray      # (N,) each track's own length

    @staticmethod
    def of_goal(tracks: list[Track], length: int) -> np.ndarray:
        """(N, length, 3) each track's `control_goal`, padded with its last frame."""
        return np.stack([np.concatenate([g, np.repeat(g[-1:], length - len(g), 0)])
                         for g in (t.control_goal for t in tracks)])

    @classmethod
    def of(cls, tracks: list[Track], pad: int) -> _Tracks:
        p = max(len(t) for t in tracks) + pad

        def padded(get: Callable[[Track], np.ndarray]) -> np.ndarray:
            return np.stack([np.concatenate([get(t), np.repeat(get(t)[-1:], p - len(t), 0)]) for t in tracks])

        return cls(padded(lambda t: t.xy), padded(lambda t: t.yaw), padded(lambda t: t.action),
                   padded(lambda t: t.goal_pos), facing_direction(padded(lambda t: t.goal_yaw)),
                   padded(lambda t: t.goal_action), np.array([len(t) for t in tracks]))


def _sensor_groups(scenes: list[Scene]) -> list[list[int]]:
    """Scenes that see the same chair at the same pose (one sensor call per frame for each group)."""
    groups: dict[tuple[int, bytes, bytes], list[int]] = {}
    for k, s in enumerate(scenes):
        key = (id(s.field), np.asarray(s.chair_pose, float).tobytes(), np.asarray(s.bounds, float).tobytes())
        groups.setdefault(key, []).append(k)
    return list(groups.values())


@one_blas_thread
def rollout_batch(models: Models, bodies: Body | Sequence[Body], scenes: Sequence[Scene],
                  starts: np.ndarray | Sequence[np.ndarray], yaws: float | Sequence[float],
                  frames: int | Sequence[int], stand_up: bool | Sequence[bool] = False,
                  progress: Callable[[float], None] | None = None) -> list[dict[str, np.ndarray]]:
    """`rollout.rollout` for N scenes at once: one dict per scene, the same keys and values as
    `rollout` gives for that scene alone. `bodies`, `yaws`, `frames` and `stand_up` are one value
    for all scenes or one per scene; `starts` is (N, 2) (or one (2,) start for all)."""
    scenes = list(scenes)
    n = len(scenes)
    if n == 0:
        return []
    body_l = _per_scene(bodies, n, "bodies")
    starts_a = np.asarray(starts, float)
    start_l = [starts_a] * n if starts_a.ndim == 1 else _per_scene(list(starts_a), n, "starts")
    yaw_l = [float(y) for y in _per_scene(yaws, n, "start yaws")]
    frame_l = np.array([int(f) for f in _per_scene(frames, n, "frame counts")])
    stand_l = [bool(s) for s in _per_scene(stand_up, n, "stand_up flags")]
    tracks = [plan_track(s, b, st, y, int(f) + 1, su)
              for s, b, st, y, f, su in zip(scenes, body_l, start_l, yaw_l, frame_l, stand_l, strict=True)]
    tr = _Tracks.of(tracks, PIVOT_FRAME + 1)
    baseline = is_baseline(models)
    use_control = not baseline and models.controlnet is not None
    if (models.posenet.i_slice, models.posenet.e_slice) != (_XI, _XE):
        raise ValueError(f"{models.path}: PoseNet's sensor ranges differ from the feature layout's I and E")
    posenet_rest = _posenet_rest(models)
    total = int(frame_l.max())
    contacts = np.stack([s.contacts for s in scenes])            # (N, 2, 3), NaN rows: no contact
    contacts0 = np.nan_to_num(contacts)
    per_frame = _FrameTables.of(tr, tracks, contacts, total)

    # The state of every scene, as rollout.State holds it for one. The root and yaw are the track's
    # (per_frame), and J is PoseNet's own from the second frame on, so only the joints (for the palms)
    # and the first frame's J inputs are kept here.
    init = [standing_state(b, t.xy[0], float(t.yaw[0])) for b, t in zip(body_l, tracks, strict=True)]
    joints = np.stack([s.joints for s in init])                  # (N, 24, 3)
    j_first = F.joint_block(joints, np.stack([s.glob_rot for s in init]), np.stack([s.root for s in init]),
                            np.array([s.yaw for s in init]), np.stack([s.prev_joints for s in init]))
    phase, sitting = np.zeros(n), np.zeros(n, bool)
    history = np.zeros((n, PIVOT_FRAME + 1, 2))                  # the hands' last 31 local phases
    control = np.zeros((n, F.CONTROL_SIZE), np.float32)          # ControlNet's last C+
    has_control = np.zeros(n, bool)
    net_j = np.zeros((n, F.J_SIZE), np.float32)                  # PoseNet's own J, fed back
    if use_control:
        cstate = models.controlnet.init_state(n)
        ch, cc = cstate.h.copy(), cstate.c.copy()
    offsets = np.stack([b.offsets for b in body_l])
    floor_foot = np.array([b.rest_joints[_FEET.start, 2] for b in body_l])
    groups = _sensor_groups(scenes)
    clocks = [SimpleNamespace(phase=0.0, sitting=False) for _ in range(n)]
    x_lo, x_hi = _clip_bounds(models)

    # The recording; while every scene runs, the frame's rotations and FK write straight into it
    # (glob_rot keeps all 24 joints until the end, when the local rotations follow from it).
    rec = {"joints": np.empty((n, total, 24, 3)), "glob_rot": np.empty((n, total, 24, 3, 3)),
           "root": per_frame.root[:, 1:total + 1],
           "yaw": per_frame.yaw[:, 1:total + 1], "phase": np.empty((n, total)), "hand_phase": np.empty((n, total, 2)),
           "sitting": np.empty((n, total), bool), "labels": np.empty((n, total, F.CONTACT_LABEL_SIZE), np.float32)}
    x_static = np.empty(0)
    chunk_start = 0
    all_rows, all_running = np.arange(n), int(frame_l.min())
    step_any = per_frame.active.any(-1) & use_control              # (N, T + 1): ControlNet runs
    # While every scene runs, whether ControlNet steps on any / every scene and drives any / every
    # hand come from these per-frame counts as Python bools (numpy's any / all cost microseconds).
    n_step, n_active = step_any.sum(0).tolist(), per_frame.active.sum((0, 2)).tolist()
    all_had_control = False                                      # every scene has had a C+
    lift = np.ones(n)                                            # grounding: 1, or 1 - phase sitting
    for i in range(total):
        # Every scene still running: a slice (views, no copies) while all are.
        rows_a = all_rows if i < all_running else np.flatnonzero(frame_l > i)
        rows: slice | np.ndarray = slice(None) if len(rows_a) == n else rows_a
        a = len(rows_a)
        direct = isinstance(rows, slice)
        if i == chunk_start or x_static.shape[0] != a:
            # The parts of X that follow from the track alone (root on the track: T, G, I, E), for
            # the next chunk of frames of every running scene in a few vectorised calls.
            chunk_start = i
            x_static, scene_code = _static_inputs(models, tr, scenes, groups, rows_a, i,
                                                  min(total, i + max(_CHUNK, _CHUNK_ROWS // a)), x_lo, x_hi)
        k = i - chunk_start
        if k + 1 == x_static.shape[1]:
            chunk_start = i + 1
        # --- which hands ControlNet drives (rollout.control_active): from the track alone
        active = per_frame.active[rows, i]
        any_active, all_active = (n_active[i] > 0, n_active[i] == 2 * n) if direct else (active.any(), active.all())
        rot_i = per_frame.rot[rows, i]
        hands = joints[rows, _HANDS]
        # --- ControlNet (rollout.controlnet_step) on the scenes it drives
        c_prev, c_prev_ok = control[rows], has_control[rows]
        step = step_any[rows, i]
        new_phase = np.zeros((a, 2))
        if n_step[i] > 0 if direct else step.any():
            c_prev, c_prev_ok = c_prev.copy(), c_prev_ok.copy()
            every = n_step[i] == n if direct else bool(step.all())
            sel: slice | np.ndarray = rows if every else rows_a[step]
            act = active if every else active[step]
            m = a if every else len(sel)
            # ControlNet's input, hand by hand (zero for a hand it does not drive): the straight
            # line palm -> contact at the 7 keys, then the phase window (the past from the
            # history, the future from its own last plan).
            x_c = np.zeros((m, F.CONTROLNET_INPUT.size))
            rel = (hands if every else joints[sel, _HANDS]) - contacts0[sel]
            line = (rel @ (rot_i if every else rot_i[step]))[:, None] * _LINE       # in the root frame
            # (Every hand driven, the masks are all True: plain copies.)
            np.copyto(x_c[:, :42].reshape(m, 2, _KEYS, 3), line.transpose(0, 2, 1, 3),
                      where=all_active or act[:, :, None, None])
            window = x_c[:, 42:].reshape(m, 2, len(F.TRAJ_OFFSETS))
            np.copyto(window[:, :, :_PAST], history[sel, ::5].transpose(0, 2, 1), where=all_active or act[:, :, None])
            np.copyto(window[:, :, _PAST:], control[sel, 42:].reshape(m, 2, _KEYS)[:, :, 1:],
                      where=(all_active and all_had_control) or (act & has_control[sel][:, None])[:, :, None])
            state = type(cstate)(ch[:, sel], cc[:, sel])
            c, state = models.controlnet.step(x_c, state)
            if not all_active:
                c = c * (per_frame.keep[rows, i] if every else per_frame.keep[sel, i])
            ch[:, sel], cc[:, sel] = state.h, state.c
            control[sel], has_control[sel] = c, True
            if every:
                np.minimum(np.maximum(c[:, 42::_KEYS], 0), 1, out=new_phase)     # np.clip, without its wrapper
            else:
                new_phase[step] = np.minimum(np.maximum(c[:, 42::_KEYS], 0), 1)
        history[rows, :-1] = history[rows, 1:]
        history[rows, -1] = new_phase
        # --- X_i (rollout.posenet_input): the track's parts precomputed, then J, Phi and C
        x = x_static[:, k].copy()                              # X before the sensors (in scene_code)
        if baseline:
            rel = np.swapaxes(rot_i, -1, -2) @ np.swapaxes(hands - contacts0[rows], -1, -2)
            x[:, _XC] = F.baseline_control(np.swapaxes(rel, -1, -2), active)
        else:
            # C_i: the plan made one frame earlier, or this frame's on the first one, else zero.
            if all_had_control:
                c_in, from_net = c_prev, True
            else:
                fresh = step & ~c_prev_ok
                c_in = np.where(fresh[:, None], control[rows], c_prev) if fresh.any() else c_prev
                from_net = c_prev_ok | step
                all_had_control = bool(has_control.all())
            x[:, _XC] = c_in if all_active else c_in * per_frame.keep[rows, i]
            if any_active:
                _anchor(x[:, _XC], hands, contacts0[rows], rot_i, active, from_net, all_active)
            x[:, _XC] *= per_frame.weight[rows, i][:, None]        # rollout.control_weight
        x[:, _XJ] = net_j[rows] if i > 0 else j_first[rows]
        ph = phase[rows]                                          # F.phase_block, written in place
        ang = 2 * np.pi * ph
        x[:, _XPHI.start] = ph * sitting[rows]                   # F.phase_input_block: the sit phase only
        x[:, _XPHI.start + 1], x[:, _XPHI.start + 2] = np.sin(ang), np.cos(ang)
        np.maximum(x, x_lo[:_XI.start], out=x)                    # rollout.clip_to_data
        np.minimum(x, x_hi[:_XI.start], out=x)
        y = posenet_rest(x, scene_code[:, k])
        y[:, _PELVIS_XY] = 0.0                                   # rollout.pelvis_on_root
        # --- to frame i+1 (rollout.apply_output)
        n_root, rot = per_frame.root[rows, i + 1], per_frame.rot[rows, i + 1]
        j = y[:, _J].reshape(a, NUM_NET_JOINTS, 12)
        pelvis = (j[:, 0, None, :3] @ np.swapaxes(rot, -1, -2))[:, 0] + n_root
        glob = rec["glob_rot"][:, i] if direct else np.empty((a, 24, 3, 3))   # the palms (22, 23) turn
        np.matmul(rot[:, None], sixd_to_matrix(j[:, :, 3:9]), out=glob[:, :NUM_NET_JOINTS])   # with the wrists
        glob[:, NUM_NET_JOINTS:] = glob[:, _WRISTS]
        phis = y[:, _PHI]
        for kk, r in enumerate(rows_a.tolist()):              # Python ints index lists and arrays faster
            ck = clocks[r]
            ck.phase, ck.sitting = phase_clock(i, phis[kk], ck, tracks[r])
            phase[r], sitting[r] = ck.phase, ck.sitting
            lift[r] = 1.0 - ck.phase if ck.sitting else 1.0
        j_new = joint_positions(glob, pelvis, offsets[rows], out=rec["joints"][:, i] if direct else None)
        shift = (floor_foot[rows] - np.minimum.reduce(j_new[:, _FEET, 2], axis=1)) * lift[rows]
        j_new[..., 2] += shift[:, None]
        nj = y[:, _J]
        nj.reshape(a, NUM_NET_JOINTS, 12)[:, :, 2] += shift.astype(np.float32)[:, None]
        joints[rows] = j_new
        net_j[rows] = nj
        if not direct:
            rec["joints"][rows, i], rec["glob_rot"][rows, i] = j_new, glob
        for key, v in (("phase", phase[rows]), ("hand_phase", new_phase), ("sitting", sitting[rows]),
                       ("labels", y[:, _LABELS])):
            rec[key][rows, i] = v
        if progress is not None and ((i + 1) % F.FPS == 0 or i + 1 == total):
            progress((i + 1) / total)
    glob24 = rec["glob_rot"]
    rec["glob_rot"] = glob24[:, :, :NUM_NET_JOINTS]
    out = [{key: np.ascontiguousarray(v[k, :f]) for key, v in rec.items()} for k, f in enumerate(frame_l)]
    for o, g, f in zip(out, glob24, frame_l, strict=True):
        o["local_rot"] = global_to_local(g[:f])                    # all frames at once (apply_output)
    for o, t in zip(out, tracks, strict=True):
        o["events"] = np.array([t.sit_start, t.seated, t.stand_start or -1, t.stood or -1])
    return out


def _posenet_rest(models: Models) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """PoseNet on X's entries before the sensors (A, 518) and the sensors' code: `forward_rest`
    where the gating reads no sensor, else the full call with the sensors' entries zero (the same
    numbers either way; `nets.PoseNetRuntime.__call__`)."""
    net = models.posenet
    if net.gates_on_rest:
        return net.forward_rest

    def full(x: np.ndarray, scene: np.ndarray) -> np.ndarray:
        xf = np.zeros((len(x), _IN.size))
        xf[:, :_XI.start] = x
        return net(xf, scene=scene)
    return full


@dataclass
class _FrameTables:
    """What the track alone decides at every frame i, for every scene, computed before the loop:
    the root (on the track) and its yaw and rotation, which hands ControlNet drives (the root's
    distance to the goal, rollout.control_active) and the matching mask of C's 56 numbers. Index
    i + 1 is frame i's next root (rollout.apply_output)."""

    root: np.ndarray        # (N, T + 1, 3), z = 0
    yaw: np.ndarray         # (N, T + 1)
    rot: np.ndarray         # (N, T + 1, 3, 3) rot_z(yaw)
    active: np.ndarray      # (N, T + 1, 2) bool
    keep: np.ndarray        # (N, T + 1, 56) float32 1 on C's entries of the driven hands, else 0 (C * keep)
    weight: np.ndarray      # (N, T + 1) rollout.control_weight

    @classmethod
    def of(cls, tr: _Tracks, tracks: list[Track], contacts: np.ndarray, total: int) -> _FrameTables:
        n = len(tracks)
        root = np.zeros((n, total + 1, 3))
        root[..., :2] = tr.xy[:, :total + 1]
        yaw = tr.yaw[:, :total + 1].copy()
        goal = _Tracks.of_goal(tracks, tr.xy.shape[1])[:, :total + 1]      # Track.control_goal
        dist = np.linalg.norm((goal - root)[..., :2], axis=-1)
        near = dist < F.CONTROL_RADIUS
        stand = np.array([t.stand_start if t.stand_start is not None else -1 for t in tracks])
        frame = np.arange(total + 1)
        seat_goal = (stand[:, None] < 0) | (frame[None] < stand[:, None] + CONTROL_FADE)
        weight = control_weight(frame[None], dist, stand[:, None])
        active = ~np.isnan(contacts[:, None, :, 0]) & (near & seat_goal)[..., None]
        hand = np.zeros((2, F.CONTROL_SIZE), bool)
        for h in range(2):
            hand[h, h * 21:(h + 1) * 21] = hand[h, 42 + h * _KEYS:42 + (h + 1) * _KEYS] = True
        mask = (active[..., :, None] & hand).any(-2)
        return cls(root, yaw, rot_z(yaw), active, mask.astype(np.float32), weight)


def _clip_bounds(models: Models) -> tuple[np.ndarray, np.ndarray]:
    """rollout.clip_to_data's bounds, computed once: x_mean -/+ INPUT_CLIP standard deviations."""
    nrm = models.posenet.norm
    std = 1.0 / nrm.x_inv_std
    lo, hi = nrm.x_mean - INPUT_CLIP * std, nrm.x_mean + INPUT_CLIP * std
    return lo.astype(np.float64), hi.astype(np.float64)     # exact; X is float64 (no mixed-type loop)


def _static_inputs(models: Models, tr: _Tracks, scenes: list[Scene], groups: list[list[int]], rows: np.ndarray,
                   i0: int, i1: int, x_lo: np.ndarray, x_hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The parts of the PoseNet inputs of frames i0..i1-1 that depend only on the track (the root
    is on it), computed for many frames at once: X's entries before the sensors, (A, i1 - i0, 518),
    with T and G filled in, and PoseNet's encoding of the sensors I and E (clipped as
    rollout.clip_to_data clips them; `nets.PoseNetRuntime.encode_scene`), (A, i1 - i0, 96)."""
    a, m = len(rows), i1 - i0
    frames = np.arange(i0, i1)
    x = np.empty((a, m, _XI.start))
    scene_code = np.empty((a, m, models.posenet.scene_size), np.float32)
    keys = np.maximum(frames[:, None] + F.TRAJ_OFFSETS[None], 0)                  # (m, 13)
    r = rows[:, None, None]
    k_root = np.concatenate([tr.xy[r, keys], np.zeros((a, m, len(F.TRAJ_OFFSETS), 1))], -1)   # (A, m, 13, 3)
    p_root = np.concatenate([tr.xy[rows[:, None], frames], np.zeros((a, m, 1))], -1).reshape(a * m, 3)
    p_yaw = tr.yaw[rows[:, None], frames].reshape(-1)
    k_root = k_root.reshape(a * m, len(F.TRAJ_OFFSETS), 3)
    t_pos = F.to_root(k_root, p_root, p_yaw)[..., :2]
    t_dir = F.dirs_to_root(facing_direction(tr.yaw[r, keys].reshape(a * m, -1)), p_yaw)
    x[:, :, _XT] = np.concatenate([t_pos, t_dir, tr.action[r, keys].reshape(a * m, -1, 3)], -1).reshape(a, m, -1)
    g_rel = np.einsum("fji,fkj->fki", rot_z(p_yaw), tr.goal_pos[r, keys].reshape(a * m, -1, 3) - k_root)
    g_dir = F.dirs_to_root(tr.goal_dir[r, keys].reshape(a * m, -1, 2), p_yaw)
    x[:, :, _XG] = np.concatenate([g_rel, g_dir, tr.goal_action[r, keys].reshape(a * m, -1, 3)], -1).reshape(a, m, -1)
    where = {int(s): k for k, s in enumerate(rows)}
    for g in groups:
        ids = [where[s] for s in g if s in where]
        if ids:
            sc = scenes[g[0]]
            # Seated (and standing still) the root does not move, and variants share their seat:
            # each distinct root and yaw is sensed once (a frame's I and E depend on nothing else).
            pose_rows = np.concatenate([p_root.reshape(a, m, 3)[ids].reshape(-1, 3),
                                        p_yaw.reshape(a, m)[ids].reshape(-1, 1)], 1)
            distinct, back = _distinct_rows(pose_rows)
            sensed = np.empty((len(distinct), _IN.size - _XI.start))       # X's tail: I then E
            ni = _XI.stop - _XI.start
            sensed[:, :ni], sensed[:, ni:] = sensors.sense(sc.field, sc.bounds, sc.chair_pose, distinct[:, :3],
                                                           distinct[:, 3])
            np.clip(sensed, x_lo[_XI.start:], x_hi[_XI.start:], out=sensed)
            code = models.posenet.encode_sensors(sensed)
            scene_code[ids] = code[back].reshape(len(ids), m, -1)
    return x, scene_code


def _distinct_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct rows of (K, W) float rows, first seen first, and each row's index among them:
    `np.unique(rows, axis=0, return_inverse=True)` but for the order (which no caller reads) and
    -0.0 against 0.0 (told apart here, sensed alike), by the rows' bytes in a dict (np.unique
    sorts a structured view, ~0.3 ms for a chunk's 32 rows)."""
    raw, width = np.ascontiguousarray(rows).tobytes(), rows.shape[1] * rows.itemsize
    index: dict[bytes, int] = {}
    first: list[int] = []
    back = []
    for k in range(len(rows)):
        key = raw[k * width:(k + 1) * width]
        d = index.get(key)
        if d is None:
            d = index[key] = len(first)
            first.append(k)
        back.append(d)
    return rows[first], np.array(back)


def _anchor(c: np.ndarray, hands: np.ndarray, contacts: np.ndarray, rot: np.ndarray, active: np.ndarray,
            float32: np.ndarray | bool, all_active: bool) -> None:
    """rollout._anchor_control for rows, in place on C (A, 56) float64 (C's key 0 on the palm now;
    `rot` is rot_z of the root's yaw); `float32` marks the rows whose C came from ControlNet (float32,
    so the corrected keys are rounded to float32 as there) rather than the float64 zeros (True: all
    rows). Hands that are not driven (`active`; `all_active`: none such) keep their (masked, zero)
    keys; the caller skips rows where no hand is driven."""
    keys = c[:, :42].reshape(len(c), 2, _KEYS, 3)                          # a view into c
    if len(c) == 1 and not all_active:
        # One scene, one hand driven (the common single bake): that hand's keys alone.
        h = 0 if active[0, 0] else 1
        rel = (hands[:, h] - contacts[:, h]) @ rot[0]                        # (1, 3) in the root frame
        moved = keys[:, h] + (rel[:, None, :] - keys[:, h, :1]) * _FADE
        rounded = float32 if isinstance(float32, bool) else bool(float32[0])
        keys[:, h] = moved.astype(np.float32) if rounded else moved
        return
    rel = (hands - contacts) @ rot                                         # (A, 2, 3) in the root frame
    moved = keys + (rel[:, :, None, :] - keys[:, :, :1]) * _FADE
    if float32 is True or float32.all():
        moved = moved.astype(np.float32).astype(np.float64)
    elif float32.any():
        moved = np.where(float32[:, None, None, None], moved.astype(np.float32).astype(np.float64), moved)
    if all_active:
        keys[:] = moved
    else:
        np.copyto(keys, moved, where=active[:, :, None, None])


# ---------------------------------------------------------------- variants (the add-on's "Bake variants")

def synthesize_variants(models: Models, bodies: Body | Sequence[Body], scenes: Sequence[Scene],
                        starts: np.ndarray | Sequence[np.ndarray], yaws: float | Sequence[float], *,
                        seconds: float = 16.0, stand_up: bool | Sequence[bool] = False, contact_lock: bool = True,
                        styles: str | Sequence[str] = "idle",
                        progress: Callable[[float], None] | None = None) -> list[Motion]:
    """`rollout.synthesize` for N scenes in one batched rollout: one Motion per scene, each with the
    same post-processing (seated style, contact lock) as `synthesize` gives it alone."""
    from .rollout import finish_motion

    scenes = list(scenes)
    n = len(scenes)
    style_l = _per_scene(styles, n, "styles")
    for s in style_l:
        if s not in SEATED_STYLES:
            raise ValueError(f"unknown seated style {s!r}; one of {', '.join(SEATED_STYLES)}")
    if models.posenet is None:
        raise ValueError(f"{models.path} holds no PoseNet")
    frames = int(round(seconds * F.FPS))
    if frames < 1:
        raise ValueError("seconds must be positive")
    starts_a = np.asarray(starts, float)
    starts_a = np.repeat(starts_a[None, :2], n, 0) if starts_a.ndim == 1 else starts_a[:, :2]
    body_l = _per_scene(bodies, n, "bodies")
    outs = rollout_batch(models, body_l, scenes, starts_a, yaws, frames, stand_up, progress)
    return [finish_motion(o, b, s, frames, contact_lock, st)
            for o, b, s, st in zip(outs, body_l, scenes, style_l, strict=True)]
