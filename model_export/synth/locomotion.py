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

from couch_addon.core.skeleton import facing_direction, yaw_of_direction

FPS = 30
STANCE_FRACTION = 0.6   # of the gait cycle (two steps), as in normal walking
SWING_STEPS = 2 * (1 - STANCE_FRACTION)  # swing time in units of one step time


# ---------------------------------------------------------------- path planning

def _segment_hits_rect(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Does segment a-b cross the axis-aligned rectangle [lo, hi] (Liang-Barsky clipping)?"""
    d = b - a
    t0, t1 = 0.0, 1.0
    for k in range(2):
        if abs(d[k]) < 1e-12:
            if a[k] < lo[k] or a[k] > hi[k]:
                return False
            continue
        ta, tb = (lo[k] - a[k]) / d[k], (hi[k] - a[k]) / d[k]
        t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
        if t0 > t1:
            return False
    return True


def plan_path(start: np.ndarray, goal: np.ndarray, rect_lo: np.ndarray, rect_hi: np.ndarray,
              margin: float = 0.15) -> np.ndarray:
    """Shortest polyline from start to goal around an obstacle rectangle, corners rounded.

    The obstacle is the chair footprint already grown by the body radius; waypoints sit on the
    corners of a rectangle `margin` larger, so rounding the corners never cuts into the chair.
    """
    lo, hi = rect_lo - margin, rect_hi + margin
    corners = [np.array(p) for p in ((lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1]))]
    nodes = [np.asarray(start, float), *corners, np.asarray(goal, float)]
    n = len(nodes)
    dist = np.full(n, np.inf)
    prev = np.full(n, -1)
    dist[0] = 0.0
    done = np.zeros(n, bool)
    for _ in range(n):
        u = int(np.argmin(np.where(done, np.inf, dist)))
        done[u] = True
        for v in range(n):
            if done[v] or _segment_hits_rect(nodes[u], nodes[v], rect_lo, rect_hi):
                continue
            alt = dist[u] + np.linalg.norm(nodes[v] - nodes[u])
            if alt < dist[v]:
                dist[v], prev[v] = alt, u
    if not np.isfinite(dist[-1]):
        raise RuntimeError("no path around the chair")
    order = [n - 1]
    while order[-1] != 0:
        order.append(int(prev[order[-1]]))
    poly = np.array([nodes[i] for i in reversed(order)])
    return round_corners(poly)


def round_corners(poly: np.ndarray, iterations: int = 4, radius: float = 0.3) -> np.ndarray:
    """Chaikin corner cutting, keeping both end points. Each corner is first bracketed by points
    `radius` along its two segments, so a corner is rounded by at most about radius / 3 however
    long the segments are."""
    if len(poly) >= 3:
        pts = [poly[0]]
        for i in range(1, len(poly) - 1):
            for nb in (poly[i - 1], poly[i + 1]):
                seg = nb - poly[i]
                r = min(radius, 0.45 * np.linalg.norm(seg))
                pts.append(poly[i] + seg / max(np.linalg.norm(seg), 1e-9) * r)
            pts[-2:] = [pts[-2], poly[i], pts[-1]]
        pts.append(poly[-1])
        poly = np.array(pts)
    for _ in range(iterations):
        if len(poly) < 3:
            break
        q = 0.75 * poly[:-1] + 0.25 * poly[1:]
        r = 0.25 * poly[:-1] + 0.75 * poly[1:]
        mid = np.empty((2 * (len(poly) - 1), 2))
        mid[0::2], mid[1::2] = q, r
        poly = np.vstack([poly[:1], mid[1:-1], poly[-1:]])
    return poly


def resample(poly: np.ndarray, spacing: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Points every `spacing` metres along a polyline, with their arc lengths."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    arc = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / spacing)) + 1))
    pts = np.stack([np.interp(arc, s, poly[:, k]) for k in range(2)], -1)
    return pts, arc


# ---------------------------------------------------------------- root trajectory

@dataclass
class RootTrack:
    """Ground position (T, 2) and yaw (T,) of the pelvis at 30 fps, plus when it moves."""

    xy: np.ndarray
    yaw: np.ndarray
    move_start: int
    move_end: int


def _unwrap_to(angle: float, reference: float) -> float:
    return reference + (angle - reference + np.pi) % (2 * np.pi) - np.pi


def walk_track(path: np.ndarray, speed: float, start_yaw: float | None, end_xy: np.ndarray | None,
               end_yaw: float | None, idle_before: float, turn_time: float = 0.0,
               accel: float = 1.1, arrive_speed: float = 0.35) -> RootTrack:
    """Idle, accelerate along `path`, cruise, slow down, then optionally a Hermite turn/back-up
    segment of `turn_time` seconds from the path's end to (end_xy, end_yaw).

    Speed follows constant acceleration at both ends (v^2 = 2 a s); the turn segment starts with
    the walk's final velocity so the pelvis velocity is continuous.
    """
    pts, arc = resample(path)
    length = arc[-1]
    tangent = np.gradient(pts, arc, axis=0)
    # Heading along the path, smoothed over +-0.3 m so corners turn gradually.
    yaw_path = np.unwrap(yaw_of_direction(tangent))
    k = max(1, int(0.3 / 0.02))
    kernel = np.hanning(2 * k + 1)
    kernel /= kernel.sum()
    yaw_path = np.convolve(np.pad(yaw_path, k, mode="edge"), kernel, mode="valid")

    v_end = arrive_speed if turn_time > 0 else 0.0
    s_list, s = [], 0.0
    while s < length - 1e-4 and len(s_list) < 10 * FPS * 60:
        s_list.append(s)
        v = min(speed, np.sqrt(0.05 + 2 * accel * s), np.sqrt(v_end**2 + 2 * accel * (length - s)))
        s = min(length, s + max(v, 0.05) / FPS)
    s_list.append(length)
    s_arr = np.array(s_list)
    walk_xy = np.stack([np.interp(s_arr, arc, pts[:, i]) for i in range(2)], -1)
    walk_yaw = np.interp(s_arr, arc, yaw_path)

    n_idle = int(round(idle_before * FPS))
    if start_yaw is None:
        start_yaw = float(walk_yaw[0])
    start_yaw = _unwrap_to(start_yaw, float(walk_yaw[0]))
    # Turn from the standing heading onto the path over the first 0.6 s of walking.
    blend = np.clip(np.arange(len(walk_yaw)) / (0.6 * FPS), 0, 1)
    blend = blend * blend * (3 - 2 * blend)
    walk_yaw = start_yaw + (walk_yaw - start_yaw) * blend

    xy = [np.repeat(walk_xy[:1], n_idle, 0), walk_xy]
    yaw = [np.full(n_idle, start_yaw), walk_yaw]
    if turn_time > 0 and end_xy is not None and end_yaw is not None:
        n = max(2, int(round(turn_time * FPS)))
        u = np.arange(1, n + 1) / n
        p0, p1 = walk_xy[-1], np.asarray(end_xy, float)
        m0 = facing_direction(walk_yaw[-1]) * v_end * turn_time
        h00, h10, h01 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2
        xy.append(h00[:, None] * p0 + h10[:, None] * m0 + h01[:, None] * p1)
        y1 = _unwrap_to(end_yaw, float(walk_yaw[-1]))
        w = u * u * (3 - 2 * u)
        yaw.append(walk_yaw[-1] + (y1 - walk_yaw[-1]) * w)
    xy_all, yaw_all = np.concatenate(xy), np.concatenate(yaw)
    return RootTrack(xy_all, yaw_all, n_idle, len(xy_all) - 1)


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
        if np.linalg.norm(target - start_xy) < 0.03 and abs(_unwrap_to(tyaw, start_yaw) - start_yaw) < 0.1:
            continue  # no real step: keep the foot where it is
        tyaw = _unwrap_to(tyaw, start_yaw)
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
