"""The path planner's turns: the shorter way round, and a half turn always the same way."""

from __future__ import annotations

import numpy as np
import pytest

from couch_addon.core.path import TURN_TIE, turn_to, walk_track


@pytest.mark.parametrize(("angle", "ref", "turn"), [
    (0.5, 0.0, 0.5), (-0.5, 0.0, -0.5), (3.0, 0.0, 3.0), (-3.0, 0.0, -3.0), (0.2, 2 * np.pi, 0.2),   # shorter way
    (0.0, np.pi, np.pi), (0.0, -np.pi, np.pi),                                 # a half turn: counter-clockwise
    (0.0, np.pi - 1e-9, np.pi - 1e-9), (0.0, -np.pi + 1e-9, np.pi - 1e-9),     # rounding noise does not flip it
    (0.0, np.pi - 2 * TURN_TIE, -np.pi + 2 * TURN_TIE),                         # beyond the tie: shorter way again
])
def test_turn_to_takes_the_shorter_way_and_breaks_ties_counter_clockwise(angle: float, ref: float, turn: float) -> None:
    assert turn_to(angle, ref) - ref == pytest.approx(turn, abs=1e-12)


@pytest.mark.parametrize("x", [0.0, 1e-9, -1e-9, 1e-5, -1e-5])
def test_a_start_exactly_in_front_always_turns_the_same_way(x: float) -> None:
    # Walk towards +Y (towards the chair) and end facing -Y (the seat's facing): a half turn.
    path = np.array([[x, -3.0], [0.0, -1.0]])
    track = walk_track(path, 1.1, None, np.array([0.0, -0.9]), 0.0, idle_before=0.2, turn_time=1.3)
    turn = track.yaw[-1] - track.yaw[track.move_end - int(1.3 * 30)]
    assert turn == pytest.approx(np.pi, abs=0.05)


@pytest.mark.parametrize("start", [(2.6, -0.4), (-1.2, 2.4), (0.4, 2.6), (0.0, -2.8)])
def test_the_approach_and_turn_have_no_kink(start: tuple[float, float]) -> None:
    """Issue 12: the last leg towards the chair is rounded with the rest, the walk's last step is a
    full one and the turn starts with the walk's velocity and turning rate. Before, a start beside or
    behind the chair turned the root 90-110 degrees in 0.1 m (19-27 m/s², shoulder pops), its speed
    went 0.4 -> 0.07 -> 0.35 m/s into the turn and the heading's rate dropped from ~110 deg/s to 0."""
    from couch_addon.core.path import approach_path

    lo, hi = np.array([-0.6, -0.6]), np.array([0.6, 0.7])        # a chair footprint grown by the body
    stand = np.array([0.0, -0.43])
    far, near = np.array([0.0, min(lo[1] - 0.2, stand[1] - 0.6)]), stand + np.array([0.0, -0.5])
    path = approach_path(np.array(start), far, near, lo, hi)
    track = walk_track(path, 1.15, None, stand, 0.0, idle_before=0.5, turn_time=1.3)
    v = np.diff(track.xy, axis=0) * 30
    acc = np.linalg.norm(np.diff(v, axis=0), axis=1) * 30
    yaw_rate = np.diff(np.unwrap(track.yaw)) * 30
    assert acc[20:].max() < 8.0, acc.max()          # after the walk's first step (0 -> 0.22 m/s)
    assert np.abs(np.diff(yaw_rate)).max() * 30 < np.radians(1500), np.degrees(np.abs(np.diff(yaw_rate)).max() * 30)
    assert np.linalg.norm(track.xy[-1] - stand) < 1e-9
