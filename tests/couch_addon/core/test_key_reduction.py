"""Key reduction (numpy): the kept keys reproduce every sample within the tolerance, and fewer are kept
the smoother the curve is."""

from __future__ import annotations

import math

import numpy as np

from couch_addon.core.key_reduction import channel_tolerance, keep_constant, keep_linear


def test_linear_reduction_is_within_the_tolerance_at_every_sample() -> None:
    rng = np.random.default_rng(0)
    x = np.arange(480.0)
    for y in (np.sin(x / 40.0), np.cumsum(rng.normal(0, 0.01, 480)), np.where(x < 200, 0.0, 1.0)):
        for tol in (1e-4, 1e-3, 1e-2):
            keep = keep_linear(x, y, tol)
            assert keep[0] and keep[-1]
            approx = np.interp(x, x[keep], y[keep])
            assert np.abs(approx - y).max() <= tol + 1e-12
    smooth = keep_linear(x, np.sin(x / 40.0), 1e-2).mean()
    assert smooth < 0.15, smooth          # a key every ~11 frames: the chord error h^2 k / 8 at curvature k
    assert keep_linear(x, np.full(480, 0.3), 1e-6).sum() == 2    # a constant: its two ends


def test_constant_reduction_holds_within_the_tolerance() -> None:
    x = np.arange(300.0)
    y = np.sin(x / 30.0)
    keep = keep_constant(y, 0.01)
    held = y[keep][np.searchsorted(np.flatnonzero(keep), np.arange(len(x)), side="right") - 1]
    assert np.abs(held - y).max() <= 0.01 and keep[0] and keep[-1] and keep.sum() < len(x)


def test_channel_tolerances_bound_the_rotation() -> None:
    """A quaternion with each component off by the per-component bound is within the angle bound."""
    angle = math.radians(0.1)
    e = channel_tolerance("rotation_quaternion", angle, 0.001)
    rng = np.random.default_rng(1)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        p = q + rng.choice([-e, e], 4)
        p /= np.linalg.norm(p)
        if q @ p < 0:
            p = -p
        assert 4 * math.atan2(np.linalg.norm(q - p), np.linalg.norm(q + p)) <= angle
    assert math.isclose(channel_tolerance("location", angle, 0.001, scale=0.01), 0.1 / math.sqrt(3))
    assert channel_tolerance("scale", angle, 0.001) == 0.0
