"""The chair's front on plain box armchairs at many yaws, and a seat triangulated unevenly."""

from __future__ import annotations

import numpy as np
import pytest

from couch_addon.core.chair import estimate_chair
from couch_addon.core.procedural_chairs import _BOX_CORNERS, _BOX_FACES


def boxes(spec: list[tuple[tuple[float, ...], tuple[float, ...]]]) -> tuple[np.ndarray, np.ndarray]:
    v: list[np.ndarray] = []
    f = []
    for lo, hi in spec:
        lo_a, hi_a = np.array(lo, float), np.array(hi, float)
        f.append(_BOX_FACES + len(v))
        v.extend((lo_a + hi_a) / 2 + _BOX_CORNERS * (hi_a - lo_a) / 2)
    return np.array(v), np.concatenate(f)


ARMCHAIRS = {
    # a seat block with the backrest (0.55 m above the seat) and the arms standing on it
    "on_block": [((-0.35, -0.3, 0.0), (0.35, 0.3, 0.45)), ((-0.35, 0.18, 0.45), (0.35, 0.3, 1.0)),
                 ((-0.35, -0.3, 0.45), (-0.25, 0.18, 0.65)), ((0.25, -0.3, 0.45), (0.35, 0.18, 0.65))],
    # back and arms from the floor around a narrower seat block
    "from_floor": [((-0.25, -0.3, 0.0), (0.25, 0.25, 0.45)), ((-0.35, 0.25, 0.0), (0.35, 0.37, 1.0)),
                   ((-0.35, -0.3, 0.0), (-0.25, 0.25, 0.65)), ((0.25, -0.3, 0.0), (0.35, 0.25, 0.65))],
}


def _fan_seat_on_front_edge(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Replace the seat block's top by a fan from many vertices along its front edge (a dense front)."""
    top = [i for i, tri in enumerate(f) if np.allclose(v[tri, 2], 0.45) and np.all(np.abs(v[tri, 0]) <= 0.35 + 1e-9)
           and np.all(v[tri, 1] <= 0.3 + 1e-9) and i < 12]
    keep = np.delete(f, top, axis=0)
    xs = np.linspace(-0.35, 0.35, 41)
    front = [np.array([x, -0.3, 0.45]) for x in xs]
    back_l, back_r = np.array([-0.35, 0.3, 0.45]), np.array([0.35, 0.3, 0.45])
    base = len(v)
    extra = np.array(front + [back_l, back_r])
    tris = [(base + i + 1, base + i, base + 41) for i in range(20)]
    tris += [(base + i + 1, base + i, base + 42) for i in range(20, 40)]
    tris += [(base + 20, base + 41, base + 42)]
    tris = [(a, c, b) for a, b, c in tris]   # wound upwards
    return np.concatenate([v, extra]), np.concatenate([keep, np.array(tris)])


@pytest.mark.parametrize("kind", [*ARMCHAIRS, "fan_seat"])
@pytest.mark.parametrize("yaw_deg", [0, 37, 90, 120, 180, 250])
def test_front_of_a_box_armchair_within_10_degrees(kind: str, yaw_deg: float) -> None:
    v, f = boxes(ARMCHAIRS["on_block" if kind == "fan_seat" else kind])
    if kind == "fan_seat":
        v, f = _fan_seat_on_front_edge(v, f)
    a = np.radians(yaw_deg)
    r = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    est = estimate_chair(v @ r.T + np.array([1.0, -2.0, 0.0]), f)
    err = abs((np.degrees(est.yaw) - yaw_deg + 180.0) % 360.0 - 180.0)
    assert est.has_back and err < 10.0, (kind, yaw_deg, np.degrees(est.yaw))
