"""Fewer keys on a baked curve, within an error bound, so an animator can edit the take.

A bake keys every frame (99 F-curves x 480 keys for 16 s). `keep_linear` keeps the keys a
Douglas-Peucker split needs so that linear interpolation between the kept keys is within
`tolerance` of every original key (the vertical error, measured at every key time; between keys
both curves are linear, so the bound holds at every time). `keep_constant` keeps a key wherever a
stepped curve holding the last kept value would leave the tolerance. Both keep the first and the
last key, so a reduced take spans the same frames. Bezier curves depend on
Blender's handles, so the add-on refines a `keep_linear` start against Blender's own evaluation
(`blender/bake.py`, `edit_curves`).

Tolerances per channel: `channel_tolerance` turns a rotation bound (radians) and a distance bound
(metres) into the per-component bound of a rotation mode's values: a quaternion whose four
components are each within e of a unit quaternion is within 4 e (1 + 2 e) of its rotation, under
4.5 e for any tolerance up to 10 degrees; three Euler
angles within e make at most 3 e; an axis-angle within e (angle and axis) about 1 + 2 * sqrt(3) <
8 times e. A location within e per component is within sqrt(3) e, times the armature's scale.

numpy only (no bpy).
"""

from __future__ import annotations

import math

import numpy as np

_PER_COMPONENT = {"rotation_quaternion": 4.5, "rotation_euler": 3.0, "rotation_axis_angle": 8.0}


def keep_linear(x: np.ndarray, y: np.ndarray, tolerance: float) -> np.ndarray:
    """Boolean mask (N,) of the samples (x increasing) to keep so that the polyline through the kept
    ones is within `tolerance` of every sample; the first and last are always kept."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    n = len(y)
    keep = np.zeros(n, bool)
    if n == 0:
        return keep
    keep[[0, -1]] = True
    stack = [(0, n - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        t = (x[a + 1:b] - x[a]) / (x[b] - x[a])
        err = np.abs(y[a + 1:b] - (y[a] + t * (y[b] - y[a])))
        k = int(np.argmax(err))
        if err[k] > tolerance:
            m = a + 1 + k
            keep[m] = True
            stack += [(a, m), (m, b)]
    return keep


def keep_constant(y: np.ndarray, tolerance: float) -> np.ndarray:
    """Boolean mask (N,) of the samples a stepped (constant) curve needs: a key wherever the value
    moved more than `tolerance` from the last kept one; the first and last are always kept (the
    take keeps its length)."""
    y = np.asarray(y, float)
    keep = np.zeros(len(y), bool)
    if len(y) == 0:
        return keep
    keep[0] = True
    held = y[0]
    for i in range(1, len(y)):
        if abs(y[i] - held) > tolerance:
            keep[i] = True
            held = y[i]
    keep[-1] = True
    return keep


def channel_tolerance(prop: str, angle: float, distance: float, scale: float = 1.0) -> float:
    """The per-component bound on a channel's values (`prop`: rotation_quaternion, rotation_euler,
    rotation_axis_angle or location) that keeps its rotation within `angle` radians or its world
    position within `distance` metres (`scale`: the armature's world scale); 0 for anything else."""
    if prop in _PER_COMPONENT:
        return max(0.0, float(angle)) / _PER_COMPONENT[prop]
    if prop == "location":
        return max(0.0, float(distance)) / (math.sqrt(3.0) * max(float(scale), 1e-12))
    return 0.0
