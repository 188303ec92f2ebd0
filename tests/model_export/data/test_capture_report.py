"""The capture report on a real synthetic set (must pass) and on tampered copies (must fail).

The report is the gate a capture set has to pass before training, so it has to accept what the
generator makes and reject each kind of defect it claims to measure.
"""

from __future__ import annotations

import json
import shutil
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from couch_addon.core.procedural_chairs import FAMILIES, chair_to_world, world_to_chair
from couch_addon.core.skeleton import JOINT_INDEX
from model_export.data import capture_report
from model_export.data.capture_format import (
    CONTACT_TYPES,
    SEATED_STYLES,
    events,
    load_sequence,
    read_index,
    save_sequence,
    write_index,
)
from model_export.data.capture_report import BOUNDS, COVERAGE_MIN_SEQUENCES, main, report
from model_export.data.synth.__main__ import synthesize
from model_export.data.synth.sequence import VARIANTS
from model_export.data.synth.subjects import SUBJECTS

J = JOINT_INDEX
# 40 sequences leave some contact types (both_armrests, left_armrest) out for some seeds; 100 cover
# every contact type, style, family and subject, and reach COVERAGE_MIN_SEQUENCES, so the report's
# own coverage gate is active on this set.
N_SEQUENCES = 100
SEED = 0
SUBSET = 12
Baseline = tuple[dict[str, float], list[str]]


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("capture")
    synthesize(out, N_SEQUENCES, SEED, workers=2, progress=False)
    return out


@pytest.fixture(scope="module")
def report_json(capture: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[int, dict[str, Any]]:
    path = tmp_path_factory.mktemp("report") / "report.json"
    rc = main([str(capture), "--json", str(path)])
    return rc, json.loads(path.read_text())


# Figures the current generator is known to miss on this set (none at present).
KNOWN_FAILURES: set[str] = set()


def test_report_passes_on_generated_capture(report_json: tuple[int, dict[str, Any]]) -> None:
    """What the generator makes must pass the gate it is made for, coverage gate included."""
    _, doc = report_json
    assert set(doc["failed"]) <= KNOWN_FAILURES
    summary = doc["summary"]
    for figure, (lo, hi) in BOUNDS.items():
        if figure not in KNOWN_FAILURES:
            assert lo <= summary[figure] <= hi, (figure, summary[figure], (lo, hi))
    assert summary["sequences"] == N_SEQUENCES >= COVERAGE_MIN_SEQUENCES
    assert summary["sits_found"] == N_SEQUENCES  # every sequence has one detectable sit-down
    assert summary["foot_contact_frames"] > 100 * N_SEQUENCES


def test_generated_capture_passes_the_report_outright(report_json: tuple[int, dict[str, Any]]) -> None:
    """The CLI gate itself: exit code 0 and nothing failed."""
    rc, doc = report_json
    assert doc["failed"] == []
    assert doc["summary"]["joint_limit_violation_deg"] == 0.0
    assert rc == 0


def test_report_counts_match_the_index(capture: Path, report_json: tuple[int, dict[str, Any]]) -> None:
    """Coverage and totals, recounted independently from index.json and the files."""
    _, doc = report_json
    index = read_index(capture)["sequences"]
    assert doc["summary"]["frames"] == sum(e["frames"] for e in index)
    cov = doc["coverage"]
    types = Counter(e["contact_type"] for e in index)
    assert cov["contact_type"] == {k: types.get(k, 0) for k in CONTACT_TYPES}
    assert cov["style"] == {k: sum(e["style"] == k for e in index) for k in SEATED_STYLES}
    assert cov["chair_family"] == {k: sum(e["chair_family"] == k for e in index) for k in FAMILIES}
    contacts = sum(int(load_sequence(capture / e["file"])["contact_mask"].sum()) for e in index)
    assert doc["summary"]["contacts"] == contacts
    stand = 100.0 * np.mean([e["stands_up"] for e in index])
    assert doc["summary"]["stand_up_percent"] == pytest.approx(stand)


def test_coverage_is_complete(report_json: tuple[int, dict[str, Any]]) -> None:
    """A 100-sequence set covers every contact type, family, style, subject and start direction."""
    cov = report_json[1]["coverage"]
    assert all(cov["contact_type"][k] > 0 for k in CONTACT_TYPES), cov["contact_type"]
    assert set(cov["chair_family"]) == set(FAMILIES) and min(cov["chair_family"].values()) > 0
    assert all(cov["style"][k] > 0 for k in SEATED_STYLES), cov["style"]
    groups = np.arange(N_SEQUENCES) // VARIANTS          # the variants of a group share their subject
    assert cov["subject"] == {str(s.subject_id): int(np.sum(groups % len(SUBJECTS) == s.subject_id)) for s in SUBJECTS}
    assert len(cov["start_direction_deg"]) == 8
    assert sum(cov["start_direction_deg"].values()) == N_SEQUENCES


# ---------------------------------------------------------------- tampered copies


def _subset(capture: Path, dest: Path) -> Path:
    """A small capture folder holding the first SUBSET sequences (fast to report on)."""
    dest.mkdir()
    doc = read_index(capture)
    entries = doc["sequences"][:SUBSET]
    for e in entries:
        shutil.copy(capture / e["file"], dest / e["file"])
    write_index(dest, entries, {"seed": doc["seed"], "generator": doc["generator"]})
    return dest


def _tamper(folder: Path, fn: Callable[[dict[str, Any]], None]) -> None:
    for e in read_index(folder)["sequences"]:
        seq = load_sequence(folder / e["file"])
        fn(seq)
        save_sequence(folder / e["file"], seq)


def _seated_weight(seq: dict[str, Any]) -> np.ndarray:
    """0 outside the seated interaction, ramping smoothly (over 0.5 s) to 1 inside it."""
    ev = events(seq)
    t = np.arange(len(seq["joints"]), dtype=np.float64)
    a, b = ev["seated"] + 15, ev["interaction_end"]
    up = np.clip((t - a) / 15.0, 0, 1)
    down = np.clip((b - t) / 15.0, 0, 1)
    return np.minimum(up, down)


def _slide_feet(seq: dict[str, Any]) -> None:
    """Swing each foot ball about its ankle (yaw +-35 deg at 1.5 Hz) whenever it is labelled planted.

    The foot joint is a leaf and turns about its parent, so bone lengths stay exact.
    """
    joints = seq["joints"]
    t = np.arange(len(joints)) / float(seq["fps"])
    for k, (ankle, foot) in ((3, (J["L_Ankle"], J["L_Foot"])), (4, (J["R_Ankle"], J["R_Foot"]))):
        on = seq["contact_labels"][:, k].astype(bool)
        yaw = np.radians(35.0) * np.sin(2 * np.pi * 1.5 * t) * on
        c, s = np.cos(yaw), np.sin(yaw)
        rel = joints[:, foot] - joints[:, ankle]
        x = c * rel[:, 0] - s * rel[:, 1]
        y = s * rel[:, 0] + c * rel[:, 1]
        joints[:, foot, 0] = joints[:, ankle, 0] + x
        joints[:, foot, 1] = joints[:, ankle, 1] + y


def _shift_body(seq: dict[str, Any], offset_chair: np.ndarray) -> None:
    """Move the whole body rigidly by an offset given in the chair frame, during the seated part."""
    pose = seq["chair_pose"]
    offset_world = chair_to_world(offset_chair, pose) - chair_to_world(np.zeros(3), pose)
    w = _seated_weight(seq)[:, None] * offset_world
    seq["joints"] = (seq["joints"] + w[:, None]).astype(np.float32)
    seq["root_pos"] = (seq["root_pos"] + w).astype(np.float32)


@pytest.fixture(scope="module")
def subset_baseline(capture: Path, tmp_path_factory: pytest.TempPathFactory) -> Baseline:
    """Figures and failed checks of the untampered subset (coverage checks fail on so few sequences)."""
    summary, _, failed = report(_subset(capture, tmp_path_factory.mktemp("subset") / "base"), progress=False)
    return summary, failed


def _failed_after(capture: Path, tmp_path: Path, fn: Callable[[dict[str, Any]], None],
                  ) -> tuple[int, dict[str, float], list[str]]:
    """Exit code, figures and failed checks of `main` on a tampered copy of the subset."""
    bad = _subset(capture, tmp_path / "bad")
    _tamper(bad, fn)
    rc = main([str(bad), "--json", str(tmp_path / "bad.json")])
    doc = json.loads((tmp_path / "bad.json").read_text())
    return rc, doc["summary"], doc["failed"]


def test_sliding_feet_fail_the_foot_skate_figures(capture: Path, tmp_path: Path, subset_baseline: Baseline,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """Feet swinging while labelled planted must fail exactly the skating figures."""
    s0, f0 = subset_baseline
    rc, s1, f1 = _failed_after(capture, tmp_path, _slide_feet)
    capsys.readouterr()
    assert "foot_skate_mean_cms" not in f0 and "foot_skate_p95_cms" not in f0
    # Exactly the skating figures: the report does not blame anything else for sliding feet.
    assert set(f1) - set(f0) == {"foot_skate_mean_cms", "foot_skate_p95_cms"}
    assert rc == 1
    assert s1["foot_skate_mean_cms"] > 5 * s0["foot_skate_mean_cms"]
    # The feet turned about the ankles: the skeleton is still rigid, joints unchanged elsewhere.
    assert s1["bone_length_spread_mm"] == pytest.approx(s0["bone_length_spread_mm"], abs=1e-3)
    assert "bone_length_spread_mm" not in f1


def test_body_pushed_into_the_backrest_fails_penetration(capture: Path, tmp_path: Path, subset_baseline: Baseline,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """A body shifted 25 cm back into the chair while seated must fail the penetration figure."""
    s0, f0 = subset_baseline
    rc, s1, f1 = _failed_after(capture, tmp_path, lambda s: _shift_body(s, np.array([0.0, 0.25, 0.0])))
    capsys.readouterr()
    assert "penetration_mean_cm" not in f0
    assert "penetration_mean_cm" in f1
    assert rc == 1
    assert s1["penetration_max_cm"] > 5.0
    # A rigid move keeps bones rigid.
    assert "bone_length_spread_mm" not in f1


def test_body_sunk_into_the_seat_fails_the_seated_pelvis_figure(capture: Path, tmp_path: Path,
                                                                subset_baseline: Baseline,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """Sinking into the seat is not penetration (the seat is excluded for the pelvis and thighs), but
    the pelvis no longer rides at the seated clearance."""
    s0, f0 = subset_baseline
    rc, s1, f1 = _failed_after(capture, tmp_path, lambda s: _shift_body(s, np.array([0.0, 0.0, -0.08])))
    capsys.readouterr()
    assert "seated_pelvis_max_error_cm" not in f0
    assert "seated_pelvis_max_error_cm" in f1
    assert s1["seated_pelvis_max_error_cm"] == pytest.approx(8.0, abs=1.0)
    assert rc == 1


def test_coverage_holes_fail_once_the_set_is_big_enough(capture: Path, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """A subset missing some contact types, styles or families is flagged for exactly those."""
    folder = _subset(capture, tmp_path / "small")
    entries = read_index(folder)["sequences"]
    _, _, failed = report(folder, progress=False)
    assert not [f for f in failed if f.startswith("coverage:")]  # too small to judge coverage
    monkeypatch.setattr(capture_report, "COVERAGE_MIN_SEQUENCES", SUBSET)
    _, _, failed = report(folder, progress=False)
    expected = [f"coverage:contact_type:{k}" for k in CONTACT_TYPES if not any(e["contact_type"] == k for e in entries)]
    expected += [f"coverage:style:{k}" for k in SEATED_STYLES if not any(e["style"] == k for e in entries)]
    got = [f for f in failed if f.startswith(("coverage:contact_type", "coverage:style"))]
    assert expected and sorted(got) == sorted(expected)


def test_missing_chair_family_fails_coverage(capture: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A big enough set without any sofa should fail the coverage gate for that family."""
    folder = _subset(capture, tmp_path / "small")
    families = {e["chair_family"] for e in read_index(folder)["sequences"]}
    missing = sorted(set(FAMILIES) - families)
    assert missing  # the subset has no sofa
    monkeypatch.setattr(capture_report, "COVERAGE_MIN_SEQUENCES", SUBSET)
    _, _, failed = report(folder, progress=False)
    for family in missing:
        assert f"coverage:chair_family:{family}" in failed


def test_tamper_helpers_do_what_they_say(capture: Path) -> None:
    """Guard the tests above: the shift is in the chair frame and the feet really move."""
    entry = read_index(capture)["sequences"][0]
    seq = load_sequence(capture / entry["file"])
    before = seq["joints"].copy()
    _shift_body(seq, np.array([0.0, 0.25, 0.0]))
    sl = slice(events(seq)["seated"] + 30, events(seq)["interaction_end"] - 15)
    delta = world_to_chair(seq["joints"][sl, 0].astype(np.float64), seq["chair_pose"]) - world_to_chair(
        before[sl, 0].astype(np.float64), seq["chair_pose"])
    np.testing.assert_allclose(delta, np.broadcast_to([0.0, 0.25, 0.0], delta.shape), atol=1e-5)
    np.testing.assert_array_equal(seq["joints"][:5], before[:5])
    seq = load_sequence(capture / entry["file"])
    _slide_feet(seq)
    moved = np.linalg.norm(seq["joints"][:, J["L_Foot"]] - before[:, J["L_Foot"]], axis=-1)
    assert moved.max() > 0.05
    np.testing.assert_array_equal(seq["joints"][:, J["L_Ankle"]], before[:, J["L_Ankle"]])
