"""The synthetic capture set: file contents, internal consistency, physical plausibility, determinism.

These are the properties the training code and the capture report take for granted: joints are
the FK of the stored rotations, labelled contacts are really met, feet are planted while labelled,
soft labels are distributions, and a capture folder is reproducible byte for byte.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from couch_addon.core.metrics import foot_skating
from couch_addon.core.procedural_chairs import chair_by_id, world_to_chair
from couch_addon.core.skeleton import (
    JOINT_INDEX,
    PELVIS_SEAT_CLEARANCE_FRACTION,
    forward_kinematics,
    quat_to_matrix,
)
from model_export.data.capture_format import (
    ACTION_NAMES,
    CONTACT_TYPES,
    FPS,
    REQUIRED_KEYS,
    SCHEMA_VERSION,
    SEATED_STYLES,
    CaptureFormatError,
    events,
    load_sequence,
    read_index,
    save_sequence,
    write_npz,
)
from model_export.data.capture_report import BOUNDS
from model_export.data.synth.sequence import VARIANTS, generate
from model_export.data.synth.subjects import SUBJECTS

J = JOINT_INDEX
REPO = Path(__file__).resolve().parents[3]
INDICES = range(8)
SEED = 3
HANDS = (J["L_Hand"], J["R_Hand"])
FEET = (J["L_Foot"], J["R_Foot"])


@pytest.fixture(scope="session")
def sequences() -> dict[int, dict[str, Any]]:
    """A handful of generated sequences, shared by the tests below (generation is ~30 ms each)."""
    return {i: generate(i, SEED) for i in INDICES}


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) frame ranges where a boolean mask is on."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def _seated_frames(seq: dict[str, Any]) -> slice:
    ev = events(seq)
    return slice(ev["seated"] + int(0.5 * FPS), ev["interaction_end"])


def test_required_keys_shapes_and_dtypes(sequences: dict[int, dict[str, Any]]) -> None:
    """The loader checks keys and dtype kinds; shapes are what the dataset code indexes."""
    for i, seq in sequences.items():
        for key, kind in REQUIRED_KEYS.items():
            if key == "schema_version":  # added by save_sequence
                continue
            assert key in seq, key
            assert np.asarray(seq[key]).dtype.kind == kind, (key, np.asarray(seq[key]).dtype)
        t = len(seq["joints"])
        assert t > 3 * FPS
        shapes = {
            "rest_offsets": (24, 3), "chair_pose": (4,), "local_rot": (t, 24, 4), "root_pos": (t, 3),
            "joints": (t, 24, 3), "action": (t, len(ACTION_NAMES)), "phase": (t,), "hand_phase": (t, 2),
            "contact_labels": (t, 5), "contact_points": (2, 3), "contact_mask": (2,), "sit_target": (3,),
        }
        for key, shape in shapes.items():
            assert np.shape(seq[key]) == shape, (key, np.shape(seq[key]))
        for key in ("fps", "subject_id", "subject_height", "sequence_id", "chair_id", "contact_type", "style"):
            assert np.ndim(seq[key]) == 0, key
        assert len(seq["event_names"]) == len(seq["event_frames"])
        assert int(seq["fps"]) == FPS
        assert seq["sequence_id"] == f"seq_{i:05d}"
        assert seq["contact_type"] in CONTACT_TYPES and seq["style"] in SEATED_STYLES
        assert set(np.unique(seq["contact_labels"]).tolist()) <= {0, 1}
        for key in ("local_rot", "root_pos", "joints", "action", "phase", "hand_phase"):
            assert np.isfinite(seq[key]).all(), key


def test_subject_and_chair_are_consistent(sequences: dict[int, dict[str, Any]]) -> None:
    """Sequences name their subject and chair; the stored body and family must match them."""
    for i, seq in sequences.items():
        subject = SUBJECTS[int(seq["subject_id"])]
        assert int(seq["subject_id"]) == (i // VARIANTS) % len(SUBJECTS)   # a group of variants shares one
        assert float(seq["subject_height"]) == pytest.approx(subject.height, abs=1e-6)
        np.testing.assert_allclose(seq["rest_offsets"], subject.body().offsets, atol=1e-6)
        chair = chair_by_id(str(seq["chair_id"]))
        assert chair.spec.family == seq["chair_family"]
        assert seq["chair_pose"][2] == 0.0  # chairs stand on the floor


def test_joints_are_fk_of_local_rotations(sequences: dict[int, dict[str, Any]]) -> None:
    """The training code re-derives joints from rotations; they must agree with the stored joints."""
    for seq in sequences.values():
        q = seq["local_rot"].astype(np.float64)
        np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-5)
        _, joints = forward_kinematics(quat_to_matrix(q), seq["root_pos"].astype(np.float64),
                                       seq["rest_offsets"].astype(np.float64))
        np.testing.assert_allclose(joints, seq["joints"], atol=1e-4)
        np.testing.assert_allclose(seq["joints"][:, 0], seq["root_pos"], atol=1e-6)


def test_events_are_ordered(sequences: dict[int, dict[str, Any]]) -> None:
    """Events slice sequences into walk / sit / seated / stand phases for training and the report."""
    for seq in sequences.values():
        ev = events(seq)
        t = len(seq["joints"])
        assert ev["end"] == t - 1
        assert 0 <= ev["walk_start"] < ev["walk_end"] < ev["seated"]
        assert ev["walk_start"] < ev["sit_start"] < ev["seated"] < ev["interaction_end"] <= ev["end"]
        # event_names are sorted by frame
        assert np.all(np.diff(seq["event_frames"]) >= 0)
        if seq["stands_up"]:
            assert ev["interaction_end"] <= ev["stand_start"] < ev["stood"] < ev["leave_start"] < ev["leave_end"]
            assert ev["leave_end"] <= ev["end"]
        else:
            assert "stand_start" not in ev
    assert any(bool(s["stands_up"]) for s in sequences.values())
    assert not all(bool(s["stands_up"]) for s in sequences.values())


def test_palms_reach_their_contacts(sequences: dict[int, dict[str, Any]]) -> None:
    """Hand contacts are what the networks learn to reach: while hand_phase is 1 the palm is on the point."""
    seen_contact = 0
    for seq in sequences.values():
        mask = seq["contact_mask"]
        pts = seq["contact_points"]
        np.testing.assert_array_equal(np.isnan(pts).any(-1), ~mask)
        hp = seq["hand_phase"]
        for side in range(2):
            if not mask[side]:
                assert hp[:, side].max() == 0.0
                continue
            seen_contact += 1
            d = np.linalg.norm(seq["joints"][:, HANDS[side]] - pts[side], axis=-1)
            assert d.min() < 0.01
            held = hp[:, side] >= 1.0 - 1e-6
            assert held.sum() >= int(0.2 * FPS)  # held for a moment, not touched in passing
            assert d[held].max() < 0.025     # near the arm's reach the IK palm lags up to 2 cm (capture_report)
            # The contact point is on the chair's surface.
            chair = chair_by_id(str(seq["chair_id"]))
            assert abs(chair.sdf(world_to_chair(pts[side].astype(np.float64), seq["chair_pose"]))) < 0.01
    assert seen_contact >= 4


def test_contact_mask_matches_contact_type(sequences: dict[int, dict[str, Any]]) -> None:
    """The realised contact type and the per-hand mask are two views of the same fact."""
    expected = {"none": (False, False), "left_armrest": (True, False), "right_armrest": (False, True),
                "both_armrests": (True, True), "left_seat": (True, False), "right_seat": (False, True),
                "both_seat": (True, True), "seat_edge": (True, True)}
    for seq in sequences.values():
        assert tuple(seq["contact_mask"].tolist()) == expected[str(seq["contact_type"])]


def test_feet_do_not_slide_while_labelled_in_contact(sequences: dict[int, dict[str, Any]]) -> None:
    """Planted feet must stay put, or the networks learn foot skating from the data itself."""
    all_skate = []
    planted_frames = 0
    for seq in sequences.values():
        labels = seq["contact_labels"].astype(bool)
        joints = seq["joints"].astype(np.float64)
        for k, foot in zip((3, 4), FEET, strict=True):
            for a, b in _runs(labels[:, k]):
                xy = joints[a:b, foot, :2]
                assert np.linalg.norm(xy - xy[0], axis=-1).max() < 0.02, (seq["sequence_id"], k, a, b)
                planted_frames += b - a
        all_skate.append(foot_skating(joints, labels[:, 3:5], FPS))
        # No foot goes through the floor.
        assert joints[:, FEET, 2].min() > 0.9 * 0.014 * float(seq["subject_height"])
    skate = np.concatenate(all_skate) * 100
    assert planted_frames > 1000
    assert skate.mean() < BOUNDS["foot_skate_mean_cms"][1]
    assert np.percentile(skate, 95) < BOUNDS["foot_skate_p95_cms"][1]


def test_pelvis_sits_on_the_seat(sequences: dict[int, dict[str, Any]]) -> None:
    """Seated, the pelvis rides at the seated clearance above the seat, over the seat, at sit_target."""
    for seq in sequences.values():
        chair = chair_by_id(str(seq["chair_id"]))
        sl = _seated_frames(seq)
        pelvis = world_to_chair(seq["joints"][sl, 0].astype(np.float64), seq["chair_pose"])
        assert len(pelvis) > FPS
        clearance = PELVIS_SEAT_CLEARANCE_FRACTION * float(seq["subject_height"])
        np.testing.assert_allclose(pelvis[:, 2], chair.seat_top + clearance, atol=0.01)
        ext = chair.seat_extent()
        assert np.all((pelvis[:, :2] > ext[0]) & (pelvis[:, :2] < ext[1]))
        np.testing.assert_allclose(seq["joints"][sl, 0], np.broadcast_to(seq["sit_target"], (len(pelvis), 3)),
                                   atol=0.03)
        # The pelvis contact label is on while seated.
        assert seq["contact_labels"][sl, 0].all()
        # Those who stand up end up standing, clear of the seat.
        if seq["stands_up"]:
            assert seq["joints"][-1, 0, 2] > chair.seat_top + 0.3
            assert not seq["contact_labels"][-1, 0]


def test_action_phase_and_hand_phase_ranges(sequences: dict[int, dict[str, Any]]) -> None:
    """Soft labels are the networks' targets: distributions, phases in [0, 1], matching the story."""
    for seq in sequences.values():
        action = seq["action"].astype(np.float64)
        assert action.min() >= 0.0 and action.max() <= 1.0 + 1e-6
        np.testing.assert_allclose(action.sum(-1), 1.0, atol=1e-5)
        ev = events(seq)
        sit = ACTION_NAMES.index("sit")
        walk = ACTION_NAMES.index("walk")
        assert np.all(action[_seated_frames(seq)].argmax(-1) == sit)
        mid_walk = (ev["walk_start"] + ev["walk_end"]) // 2
        assert action[mid_walk].argmax() == walk
        assert action[0].argmax() == ACTION_NAMES.index("idle")  # everyone stands still first
        phase = seq["phase"]
        assert phase.min() >= 0.0 and phase.max() <= 1.0
        # Sitting progress reaches 1 once seated.
        assert phase[ev["seated"] + 2] == pytest.approx(1.0, abs=0.05)
        hp = seq["hand_phase"]
        assert hp.min() >= 0.0 and hp.max() <= 1.0
        for side in range(2):
            if seq["contact_mask"][side]:
                assert hp[:, side].max() == pytest.approx(1.0)
                assert hp[0, side] == 0.0  # no hand is on its contact while still walking


def test_generation_is_deterministic(sequences: dict[int, dict[str, Any]]) -> None:
    """Sequence i of seed s must be reproducible in-process, and the seed must matter."""
    again = generate(5, SEED)
    for key, value in sequences[5].items():
        np.testing.assert_array_equal(np.asarray(again[key]), np.asarray(value), err_msg=key)
    other = generate(5, SEED + 1)
    assert not np.array_equal(other["joints"][:10], sequences[5]["joints"][:10]) or len(other["joints"]) != len(
        sequences[5]["joints"])


def test_save_load_round_trip(tmp_path: Path, sequences: dict[int, dict[str, Any]]) -> None:
    """Files must load back exactly, with the same dtypes and Python scalars, and save reproducibly."""
    seq = sequences[2]
    path = tmp_path / "seq.npz"
    save_sequence(path, seq)
    back = load_sequence(path)
    assert back["schema_version"] == SCHEMA_VERSION
    assert set(back) == set(seq) | {"schema_version"}
    for key, value in seq.items():
        v = np.asarray(value)
        if v.ndim == 0:
            assert back[key] == v.item() and type(back[key]) is type(v.item()), key
        else:
            assert back[key].dtype == v.dtype, key
            np.testing.assert_array_equal(back[key], v, err_msg=key)
    # Same data -> same bytes (fixed zip timestamps).
    save_sequence(tmp_path / "again.npz", seq)
    assert (tmp_path / "again.npz").read_bytes() == path.read_bytes()
    with pytest.raises(CaptureFormatError, match="missing"):
        save_sequence(tmp_path / "bad.npz", {k: v for k, v in seq.items() if k != "joints"})


def test_wrong_schema_version_is_refused_naming_both_versions(tmp_path: Path,
                                                              sequences: dict[int, dict[str, Any]]) -> None:
    """Stale captures must be refused with a message that says which version was found and which is read."""
    bad_version = SCHEMA_VERSION + 41
    arrays = {k: np.asarray(v) for k, v in sequences[0].items()}
    arrays["schema_version"] = np.asarray(bad_version, dtype=np.int32)
    path = tmp_path / "old.npz"
    write_npz(path, arrays)
    with pytest.raises(CaptureFormatError) as err:
        load_sequence(path)
    msg = str(err.value)
    assert str(bad_version) in msg
    assert f"version {SCHEMA_VERSION}" in msg
    # A file without some required key is refused too.
    del arrays["hand_phase"]
    arrays["schema_version"] = np.asarray(SCHEMA_VERSION, dtype=np.int32)
    write_npz(tmp_path / "short.npz", arrays)
    with pytest.raises(CaptureFormatError, match="hand_phase"):
        load_sequence(tmp_path / "short.npz")


def _synth_cli(out: Path, workers: int) -> None:
    cmd = [sys.executable, "-m", "model_export.data.synth", "--out", str(out), "--sequences", "4", "--seed", "5",
           "--workers", str(workers)]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "wrote 4 sequences" in res.stdout


def test_cli_output_is_byte_identical_whatever_the_worker_count(tmp_path: Path) -> None:
    """Capture folders are shared and cached by content, so worker count must not change a byte."""
    a, b = tmp_path / "A", tmp_path / "B"
    _synth_cli(a, 1)
    _synth_cli(b, 2)
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert files_a == files_b
    names = {str(p) for p in files_a}
    assert "index.json" in names and {f"seq_{i:05d}.npz" for i in range(4)} <= names
    assert sum(n.startswith("chairs/") for n in names) == 50
    assert not any(n.endswith(".tmp") for n in names)
    for rel in files_a:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    index = read_index(a)
    assert index["seed"] == 5 and [e["sequence_id"] for e in index["sequences"]] == [f"seq_{i:05d}" for i in range(4)]
    for entry in index["sequences"]:
        seq = load_sequence(a / entry["file"])
        assert entry["frames"] == len(seq["joints"])
        assert entry["contact_type"] == seq["contact_type"] and entry["chair_id"] == seq["chair_id"]
    # The CLI writes what generate() makes.
    np.testing.assert_array_equal(load_sequence(a / "seq_00002.npz")["joints"], generate(2, 5)["joints"])
