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
