"""Resampling a 30 fps clip to other frame rates keeps its seconds and its poses."""

from __future__ import annotations

import numpy as np
import pytest

from couch_addon.core.resample import resample_motion, resampled_frames, slerp_quats
from couch_addon.core.skeleton import axis_angle_to_matrix, matrix_to_axis_angle


@pytest.mark.parametrize(("fps", "frames"), [(24, 385), (25, 401), (30, 481), (50, 801), (60, 961),
                                             (30000 / 1001, 481)])
def test_duration_in_seconds_is_kept(fps: float, frames: int) -> None:
    assert resampled_frames(481, 30, fps) == frames
    assert abs((frames - 1) / fps - 16.0) <= 1.0 / fps


def test_rotations_are_slerped_and_positions_lerped() -> None:
    t = np.arange(31) / 30.0                      # 1 s at 30 fps: a joint turning at 1 rad/s about Z
    aa = np.zeros((31, 2, 3))
    aa[:, 1, 2] = t
    rot = axis_angle_to_matrix(aa)
    pos = np.stack([t, 2 * t, np.zeros_like(t)], -1)
    r24, p24 = resample_motion(rot, pos, 30, 24)
    assert r24.shape == (25, 2, 3, 3) and p24.shape == (25, 3)
    t24 = np.arange(25) / 24.0
    np.testing.assert_allclose(matrix_to_axis_angle(r24)[:, 1, 2], t24, atol=1e-9)   # constant speed kept
    np.testing.assert_allclose(p24[:, 1], 2 * t24, atol=1e-12)
    r60, _ = resample_motion(rot, pos, 30, 60)
    np.testing.assert_allclose(matrix_to_axis_angle(r60)[1, 1, 2], 0.5 / 30, atol=1e-9)  # half-way between keys


def test_slerp_takes_the_short_way() -> None:
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    q1 = -np.array([np.cos(0.2), 0.0, 0.0, np.sin(0.2)])      # the same small turn with the sign flipped
    mid = slerp_quats(q0, q1, np.array(0.5))
    assert abs(abs(mid[0]) - np.cos(0.1)) < 1e-12
