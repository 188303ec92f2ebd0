"""Root paths on the floor: a polyline around the chair's footprint and a timed root track along
it (idle, accelerate, cruise, slow down, then a turn / back-up segment). Shared by the capture
synthesis (which plants footsteps along the track) and the rollout (which steers PoseNet along
it), so both walk up to a chair the same way. Ground plane, metres, 30 fps."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .skeleton import facing_direction, yaw_of_direction

FPS = 30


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
              margin: float = 0.15, rounded: bool = True) -> np.ndarray:
    """Shortest polyline from start to goal around an obstacle rectangle, corners rounded (unless
    `rounded` is False: `approach_path` rounds it once with its last leg).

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
    return round_corners(poly) if rounded else poly


MIN_LAST_LEG = 0.4     # m: the shortest last leg towards the chair worth walking (`approach_path`)


def approach_path(start: np.ndarray, approach_far: np.ndarray, approach: np.ndarray, rect_lo: np.ndarray,
                  rect_hi: np.ndarray) -> np.ndarray:
    """The walk to a chair: around the footprint to `approach_far` (clear in front of it), then on
    towards it to `approach` where that is further on, every corner rounded. The last leg used to
    be appended after the rounding: a start beside or behind the chair met it at a 90 degree
    corner, the root turned in one frame (up to 27 m/s², a shoulder pop; issue 12). A leg shorter
    than MIN_LAST_LEG that turns off the walk by over 20 degrees is left out: 0.1 m (the usual
    case) cannot round a 50-110 degree corner, and the turn segment after the walk (`walk_track`)
    curves onto the stand point smoothly instead; a straight-on leg is kept (without it a start in
    front crossed its feet in the turn for 14 frames)."""
    poly = plan_path(start, approach_far, rect_lo, rect_hi, rounded=False)
    leg = np.asarray(approach, float) - np.asarray(approach_far, float)
    last = poly[-1] - poly[-2]
    cos = float(leg @ last) / max(float(np.linalg.norm(leg) * np.linalg.norm(last)), 1e-12)
    if leg[1] > 0.05 and (leg[1] > MIN_LAST_LEG or cos > np.cos(np.radians(20.0))):    # a long or straight-on leg
        poly = np.vstack([poly, approach])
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


def unwrap_to(angle: float, reference: float) -> float:
    return reference + (angle - reference + np.pi) % (2 * np.pi) - np.pi


TURN_TIE = 0.01   # rad: turns within this of a half turn go counter-clockwise


def turn_to(angle: float, reference: float, tie: float = TURN_TIE) -> float:
    """`angle` unwrapped next to `reference` the shorter way round; a turn within `tie` of a half
    turn, where neither way is shorter, always goes counter-clockwise (+), so a start exactly in
    front of the seat does not flip between +180 and -180 degrees on rounding noise."""
    delta = (angle - reference + np.pi) % (2 * np.pi) - np.pi
    if abs(delta) > np.pi - tie:
        delta = abs(delta)
    return reference + delta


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
    s_list, s = [0.0], 0.0
    while s < length - 1e-4 and len(s_list) < 10 * FPS * 60:
        v = min(speed, np.sqrt(0.05 + 2 * accel * s), np.sqrt(v_end**2 + 2 * accel * max(length - s, 0.0)))
        s += max(v, 0.05) / FPS
        s_list.append(s)
    # The last step overshoots the end: the whole profile is scaled onto the path (a fraction of a
    # per cent of speed), where clamping it made the last step a stub (speed 0.4 -> 0.07 -> 0.35
    # m/s into the turn, a jerk in the root; issue 12).
    s_arr = np.array(s_list) * (length / max(s_list[-1], 1e-9))
    walk_xy = np.stack([np.interp(s_arr, arc, pts[:, i]) for i in range(2)], -1)
    walk_yaw = np.interp(s_arr, arc, yaw_path)

    n_idle = int(round(idle_before * FPS))
    if start_yaw is None:
        start_yaw = float(walk_yaw[0])
    start_yaw = turn_to(start_yaw, float(walk_yaw[0]))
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
        # The turn starts with the walk's last velocity and turning rate (its direction from the
        # path's last step, not the smoothed heading, which lags it at a corner): the root and the
        # heading carry on without a kink (the heading's rate used to drop from ~110 deg/s to 0).
        last = walk_xy[-1] - walk_xy[-2] if len(walk_xy) > 1 else facing_direction(walk_yaw[-1])
        m0 = last / max(np.linalg.norm(last), 1e-9) * v_end * turn_time
        h00, h10, h01 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2
        xy.append(h00[:, None] * p0 + h10[:, None] * m0 + h01[:, None] * p1)
        y1 = turn_to(end_yaw, float(walk_yaw[-1]))
        rate = float(walk_yaw[-1] - walk_yaw[-2]) * FPS if len(walk_yaw) > 1 else 0.0
        yaw.append(h00 * walk_yaw[-1] + h10 * rate * turn_time + h01 * y1)
    xy_all, yaw_all = np.concatenate(xy), np.concatenate(yaw)
    return RootTrack(xy_all, yaw_all, n_idle, len(xy_all) - 1)
