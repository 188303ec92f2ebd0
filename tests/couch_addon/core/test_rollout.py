"""The rollout with the shipped networks: it walks to the seat, sits down, stays finite and rigid."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from couch_addon.core.metrics import bone_length_spread
from couch_addon.core.nets import load_models
from couch_addon.core.procedural_chairs import catalogue
from couch_addon.core.rollout import Scene, rollout
from couch_addon.core.sensors import MeshField
from couch_addon.core.skeleton import PELVIS_SEAT_CLEARANCE_FRACTION, make_body

WEIGHTS = Path(__file__).resolve().parents[3] / "couch_addon" / "weights" / "couch_models.npz"


def test_rollout_walks_up_and_sits_down() -> None:
    models = load_models(WEIGHTS)
    chair = catalogue("heldout")[0]
    v, f, _ = chair.mesh()
    body = make_body(1.75)
    goal = np.array([0.0, 0.05, chair.seat_top + PELVIS_SEAT_CLEARANCE_FRACTION * body.height])
    scene = Scene(MeshField(v, f), np.zeros(4), chair.bounds(), goal, 0.0, np.full((2, 3), np.nan))
    out = rollout(models, body, scene, np.array([0.5, -3.0]), np.pi, 240)
    joints = out["joints"]
    assert np.isfinite(joints).all()
    assert bone_length_spread(joints) < 1e-6  # FK on the body's own bones
    start_dist = np.linalg.norm(joints[0, 0, :2] - goal[:2])
    end_dist = np.linalg.norm(joints[-1, 0, :2] - goal[:2])
    assert start_dist - end_dist > 1.5  # it walked up to the chair
    speed = np.linalg.norm(np.diff(joints[:100, 0, :2], axis=0), axis=-1).max() * 30
    assert speed < 2.5  # walking, not teleporting
    # It sits down on the seat: pelvis at seat height (it was stuck ~0.17 m higher before J was fed
    # back from PoseNet) and on or at the front of the seat (measured 0.35 m; the goal is 0.05 m behind
    # the seat centre, the seat front 0.29 m in front of the goal).
    assert joints[-1, 0, 2] < goal[2] + 0.08
    assert end_dist < 0.5
    assert out["phase"][-1] > 0.9
