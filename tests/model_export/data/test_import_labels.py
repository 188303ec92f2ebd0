"""auto_labels on synthetic sequences agrees with the generator's own labels."""

from __future__ import annotations

import numpy as np
import pytest

from couch_addon.core.labels import auto_labels, contact_labels, detect_sits, soft_actions
from couch_addon.core.procedural_chairs import chair_by_id, world_to_chair
from model_export.data.capture_format import FPS, events
from model_export.data.synth.sequence import generate

INDICES = (0, 1, 2, 6, 11, 14, 31)  # none, both_seat, right_seat + stands up, armrest, edge, ...


@pytest.fixture(scope="module")
def labelled() -> list[tuple[dict, dict]]:
    out = []
    for i in INDICES:
        seq = generate(i, 0)
        chair, pose = chair_by_id(seq["chair_id"]), seq["chair_pose"]
        lab = auto_labels(seq["joints"], FPS, float(seq["subject_height"]),
                          distance_fn=lambda p, c=chair, q=pose: c.sdf(world_to_chair(p, q)), walk_phase_zero="first")
        out.append((seq, lab))
    return out


def test_contacts_are_the_generators(labelled) -> None:
    for seq, lab in labelled:
        np.testing.assert_array_equal(lab["contact_labels"], seq["contact_labels"])


def test_actions_agree(labelled) -> None:
    for seq, lab in labelled:
        agree = (lab["action"].argmax(1) == seq["action"].argmax(1)).mean()
        assert agree > 0.97, (seq["sequence_id"], agree)
        assert np.abs(lab["action"] - seq["action"]).mean() < 0.03


def test_phases_agree(labelled) -> None:
    for seq, lab in labelled:
        walk = seq["action"].argmax(1) == 1
        d = np.abs(lab["phase"] - seq["phase"])
        circ = np.minimum(d, 1 - d)
        assert circ[walk].mean() < 0.08, (seq["sequence_id"], circ[walk].mean())
        assert d[~walk].mean() < 0.03, (seq["sequence_id"], d[~walk].mean())
        # Holds are longer since issue 11, so the ramps where the two differ weigh a little more.
        assert np.abs(lab["hand_phase"] - seq["hand_phase"]).mean() < 0.035, seq["sequence_id"]


def test_events_agree(labelled) -> None:
    for seq, lab in labelled:
        ev = events(seq)
        for name in ("walk_start", "walk_end", "sit_start", "seated", "stand_start", "stood"):
            if name in ev:
                assert abs(lab["events"][name] - ev[name]) <= 4, (seq["sequence_id"], name, lab["events"], ev)
        assert len(lab["sits"]) == 1


def test_left_landing_is_phase_zero() -> None:
    """The alternative convention: with walk_phase_zero='left' phase is ~0 at left-foot landings."""
    seq = generate(0, 0)
    chair, pose = chair_by_id(seq["chair_id"]), seq["chair_pose"]
    lab = auto_labels(seq["joints"], FPS, float(seq["subject_height"]),
                      distance_fn=lambda p: chair.sdf(world_to_chair(p, pose)), walk_phase_zero="left")
    feet = lab["contact_labels"][:, 3].astype(bool)
    walk = lab["action"].argmax(1) == 1
    lands = [f for f in range(1, len(feet)) if feet[f] and not feet[f - 1] and walk[f]]
    assert lands
    assert np.all(np.minimum(lab["phase"][lands], 1 - lab["phase"][lands]) < 0.02)


def test_known_motion() -> None:
    """A pelvis that stands, drops 0.35 m in 0.6 s, stays, and rises again: one sit, timed."""
    t = np.arange(300) / FPS
    joints = np.zeros((300, 24, 3))
    z = 0.95 - 0.35 * np.clip((t - 3.0) / 0.6, 0, 1) + 0.35 * np.clip((t - 6.0) / 0.6, 0, 1)
    joints[:, :, 2] = 0.024  # feet (and everything else) on the floor, still
    joints[:, 0, 2] = z
    sits = detect_sits(z, FPS, 1.7)
    assert len(sits) == 1
    assert abs(sits[0]["descent_start"] - 90) <= 1 and abs(sits[0]["seated"] - 108) <= 1
    assert abs(sits[0]["rise_start"] - 180) <= 1 and abs(sits[0]["stood"] - 198) <= 1
    lab = auto_labels(joints, FPS, 1.7)
    assert lab["phase"][110:165].min() == 1.0 and lab["phase"][:70].max() == 0.0
    assert (lab["action"].argmax(1)[110:165] == 2).all() and (lab["action"].argmax(1)[:70] == 0).all()
    np.testing.assert_array_equal(lab["contact_labels"], contact_labels(joints, None, 1.7, FPS))
    assert soft_actions(np.eye(3)[[0] * 5 + [2] * 5], FPS).sum(1) == pytest.approx(1.0)
