"""Walking: a path around the chair, a root trajectory along it, and footsteps planted on the floor.

Everything here works in the chair's canonical frame (sitter faces -Y) on the ground plane.
A footstep lands every `60 / cadence` seconds; each planted foot is placed where the pelvis will
be at that foot's mid-stance (plus half the step width to its side), so the same rule gives
straight walking, curves, turning on the spot and backing up to the seat. A planted foot does not
move until it lifts: that is what keeps the capture free of foot skating.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from couch_addon.core.path import RootTrack, plan_path, resample, round_corners, unwrap_to, walk_track  # noqa: F401
from couch_addon.core.skeleton import facing_direction

FPS = 30
STANCE_FRACTION = 0.6   # of the gait cycle (two steps), as in normal walking
SWING_STEPS = 2 * (1 - STANCE_FRACTION)  # swing time in units of one step time


# ---------------------------------------------------------------- footsteps

@dataclass
class Footsteps:
    """Per-frame foot ground positions (T, 2, 2), yaw (T, 2), lift height (T, 2), heel pitch (T, 2)
    and planted flags (T, 2) for the left (0) and right (1) foot; the ball of the foot is the point
    planted on the floor. `lands` lists (frame, foot) of every landing."""

    xy: np.ndarray
    yaw: np.ndarray
    lift: np.ndarray
    pitch: np.ndarray
    planted: np.ndarray
    lands: list[tuple[int, int]]
    first_lift: int
    last_land: int


def at_final_step(target: np.ndarray, final_feet: np.ndarray) -> bool:
    return bool(np.min(np.linalg.norm(final_feet - target, axis=-1)) < 1e-9)


def _keep_apart(target: np.ndarray, other: np.ndarray, min_dist: float) -> np.ndarray:
    """Move a landing spot away from the other (planted) foot if the two would overlap."""
    d = target - other
    dist = float(np.linalg.norm(d))
    if dist >= min_dist or dist < 1e-9:
        return target
    return other + d / dist * min_dist


def left_of(yaw: np.ndarray | float) -> np.ndarray:
    """The character's left on the ground for a yaw (+X when facing -Y)."""
    fwd = facing_direction(yaw)
    return np.stack([-fwd[..., 1], fwd[..., 0]], -1)


def plan_footsteps(track: RootTrack, cadence: float, width: float, ball_forward: float,
                   clearance: float, final_feet: np.ndarray | None = None,
                   final_yaw: np.ndarray | None = None, first_foot: int = 0,
                   initial_feet: np.ndarray | None = None, initial_yaw: np.ndarray | None = None,
                   ball_side: float = 0.0, min_separation: float = 0.11) -> Footsteps:
    """Alternate footsteps at the cadence while the root moves; the last two land on `final_feet`."""
    n = len(track.xy)
    step_t = 60.0 / cadence
    fwd_off = facing_direction(track.yaw) * ball_forward
    side = left_of(track.yaw)
    # The ball of the foot sits `ball_side` outside the ankle, so the ankles end up `width` apart.
    lateral = width / 2 + ball_side
    stance = np.stack([track.xy + side * lateral + fwd_off, track.xy - side * lateral + fwd_off], 1)
    cur_xy = stance[0].copy() if initial_feet is None else np.asarray(initial_feet, float)
    cur_yaw = np.array([track.yaw[0]] * 2) if initial_yaw is None else np.asarray(initial_yaw, float)
    if final_feet is None:
        end = track.move_end
        final_feet = stance[end]
        final_yaw = np.array([track.yaw[end]] * 2)
    assert final_yaw is not None
    steps: list[tuple[int, float, float, np.ndarray, float]] = []  # foot, lift t, land t, xy, yaw
    t_move = track.move_start / FPS
    t_end = track.move_end / FPS
    foot = first_foot
    k = 0
    at_final = [False, False]
    while True:
        land = t_move + SWING_STEPS * step_t + k * step_t
        lift = land - SWING_STEPS * step_t
        mid = land + STANCE_FRACTION * step_t
        if mid >= t_end - 0.3 * step_t:
            target, tyaw = final_feet[foot], float(final_yaw[foot])
            at_final[foot] = True
        else:
            i = min(n - 1, int(round(mid * FPS)))
            target, tyaw = stance[i, foot], float(track.yaw[i])
        steps.append((foot, lift, land, target, tyaw))
        if all(at_final) or k > 400:
            break
        foot = 1 - foot
        k += 1
    last_land_t = steps[-1][2]
    total = max(n, int(np.ceil(last_land_t * FPS)) + 2)
    xy = np.zeros((total, 2, 2))
    yaw = np.zeros((total, 2))
    lift_h = np.zeros((total, 2))
    pitch = np.zeros((total, 2))
    planted = np.ones((total, 2), bool)
    t = np.arange(total) / FPS
    for f in range(2):
        xy[:, f] = cur_xy[f]
        yaw[:, f] = cur_yaw[f]
    lands = []
    first_lift = total
    for f_id, t_lift, t_land, target, tyaw in steps:
        start_xy = xy[min(total - 1, int(np.floor(t_lift * FPS))), f_id].copy()
        start_yaw = yaw[min(total - 1, int(np.floor(t_lift * FPS))), f_id]
        if np.linalg.norm(target - start_xy) < 0.03 and abs(unwrap_to(tyaw, start_yaw) - start_yaw) < 0.1:
            continue  # no real step: keep the foot where it is
        tyaw = unwrap_to(tyaw, start_yaw)
        swing = (t > t_lift) & (t < t_land)
        u = (t[swing] - t_lift) / (t_land - t_lift)
        s = 10 * u**3 - 15 * u**4 + 6 * u**5  # minimum jerk
        i_land = min(total - 1, int(round(t_land * FPS)))
        other = xy[i_land, 1 - f_id]  # the other foot is planted all through this swing
        if not at_final_step(target, final_feet):
            target = _keep_apart(target, other, min_separation * 0.8)
        path = start_xy + (target - start_xy) * s[:, None]
        # Swing around the standing foot rather than through it (turns, backing up).
        seg = target - start_xy
        seg_len = max(float(np.linalg.norm(seg)), 1e-6)
        along = float(np.clip(np.dot(other - start_xy, seg) / seg_len**2, 0, 1))
        closest = start_xy + seg * along
        gap = float(np.linalg.norm(other - closest))
        if gap < min_separation:
            away = closest - other
            away = away / gap if gap > 1e-6 else np.array([-seg[1], seg[0]]) / seg_len
            path = path + away * (min_separation - gap) * np.sin(np.pi * u)[:, None]
        xy[swing, f_id] = path
        yaw[swing, f_id] = start_yaw + (tyaw - start_yaw) * s
        step_len = np.linalg.norm(target - start_xy)
        lift_h[swing, f_id] = clearance * min(1.0, 0.3 + step_len / 0.5) * np.sin(np.pi * u) ** 1.5
        # Toes point down as the foot leaves, come level before it lands.
        pitch[swing, f_id] = np.radians(25.0) * np.clip(1 - u / 0.5, 0, 1) ** 2
        planted[swing, f_id] = False
        after = t >= t_land
        xy[after, f_id] = target
        yaw[after, f_id] = tyaw
        # Heel rises over the last quarter step of stance before the lift, pivoting on the ball.
        heel = (t > t_lift - 0.25 * step_t) & (t <= t_lift)
        pitch[heel, f_id] = np.radians(25.0) * ((t[heel] - (t_lift - 0.25 * step_t)) / (0.25 * step_t)) ** 2
        lands.append((int(round(t_land * FPS)), f_id))
        first_lift = min(first_lift, int(np.floor(t_lift * FPS)))
    last_land = max((f for f, _ in lands), default=0)
    return Footsteps(xy, yaw, lift_h, pitch, planted, lands, first_lift, last_land)
