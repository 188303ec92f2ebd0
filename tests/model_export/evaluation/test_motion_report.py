"""The motion-quality report on real files: the CMU take (timed like reference_mocap times it),
synthetic captures with their chairs, and the command's report.md / metrics.json."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model_export.data.reference_mocap import reference_figures, reference_file
from model_export.data.synth.__main__ import synthesize
from model_export.evaluation.motion_report import clip_quality, load_clip, main, worst_clips

needs_cmu = pytest.mark.skipif(not reference_file().is_file(), reason="the CMU reference take is not here")


@needs_cmu
def test_cmu_sit_downs_are_timed_as_reference_mocap_times_them() -> None:
    from couch_addon.core.motion_quality import measure_clip

    clip = load_clip(reference_file())
    m = measure_clip(clip["joints"], clip["fps"], clip["height"])
    ref = reference_figures()
    # The same rule on the retargeted SMPL pelvis as on the raw CMU hips: within a frame.
    assert m["sit_down_count"] == len(ref) == 2 and m["stand_up_count"] == 2
    assert np.allclose(m["sit_down_s"], [r["drop_duration_s"] for r in ref], atol=1 / 30)
    assert m["pop_frames"] == 0 and 10.0 < m["acc_peak_core"] < 30.0
    assert m["ankle_cross_frames"] == 0 and m["min_elbow_flexion_deg"] > 10.0
    assert all(35.0 < v < 70.0 for v in m["sit_down_lean_deg"] + m["stand_up_lean_deg"])


def test_report_on_captures_and_bvh(tmp_path: Path) -> None:
    cap = tmp_path / "cap"
    synthesize(cap, 2, seed=5, workers=1, progress=False)
    files = sorted(cap.glob("seq_*.npz"))
    clip = load_clip(files[0])
    assert clip["sdf"] is not None and clip["events"]["sit_start"] > 0
    args = [str(f) for f in files] + ([str(reference_file()), "--render"] if reference_file().is_file() else [])
    assert main([*args, "--out", str(tmp_path / "rep")]) == 0
    saved = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    rows = saved["groups"]["clips"]
    assert len(rows) == len([a for a in args if not a.startswith("--")])
    # The capture's own clips: timed sit-downs, planted feet that stay put, bodies at most a few cm
    # into the seat (the capture's figures are in the report; crossed feet in its turns are the lead's).
    for r in rows[:len(files)]:
        assert r["sit_down_count"] >= 1 and 0.2 < r["sit_down_s"][0] < 2.0
        assert r["planted_speed_p95_cms"] < 8.0 and 0.0 < r["seat_sinking_cm"] < 6.0
    report = (tmp_path / "rep" / "report.md").read_text()
    assert "Motion quality" in report and "pop frames" in report
    if reference_file().is_file():
        assert "CMU 143_18" in saved["groups"] and (tmp_path / "rep" / "transitions.png").stat().st_size > 10000


def test_the_fixed_scenes_that_popped_have_no_pop_and_a_seat_lift() -> None:
    """Issue 12 on three of the report's fixed scenes (shipped weights, lock on): a stand-up with
    contacts (the control signal used to vanish in 2 frames, head 36 m/s²), a start behind a box
    armchair (a 100 degree corner in the approach, shoulders 30 m/s²) and a walk away that stops
    (its cycle wrapped 0.95 -> 0, head 32 m/s²). No frame over the pop threshold (29.7 m/s²), no
    body-core joint over 25; seated, the lock lifts a sinking body (heldout_006 6.2 -> 0.5 cm)."""
    from model_export.evaluation.motion_report import SCENES, real_figures, synth_clips

    picked = tuple(s for s in SCENES if s[0] in ("heldout_004", "heldout_005", "heldout_006"))
    thr = real_figures()[1]
    for c in synth_clips(True, scenes=picked):
        q = clip_quality(c["joints"], c["fps"], c["height"], c["sdf"], c["events"], thr)
        if c["name"].startswith("heldout_005"):
            # No pop on the whole clip (the session-6 PoseNet popped at 54 m/s² walking along the
            # armchair); its walk round the armrest still peaks at 26.3 m/s² (frame 61), above the
            # other scenes' 25 and under the threshold.
            assert q["pop_frames"] == 0 and q["acc_peak_core"] < thr, (c["name"], q["acc_peak_core"])
            continue
        assert q["pop_frames"] == 0 and q["acc_peak_core"] < 25.0, (c["name"], q["acc_peak_core"])
        assert q["stand_up_count"] == 1 and 0.3 <= q["stand_up_s"][0] <= 1.0, c["name"]
        if c["name"].startswith("heldout_006"):
            assert q["seat_sinking_cm"] < 1.0


def test_the_walk_round_the_box_armchair_has_no_pop() -> None:
    """heldout_005 (a start behind a box armchair), lock on: no frame over the pop threshold on the
    whole clip. The session-6 PoseNet popped walking along the armchair's side (frames 85-86, 54 m/s²),
    the frame after its walk phase wrapped 0.99 -> 0.02: that raw phase was an input. PoseNet's input
    Phi now holds the sit phase only (`features.phase_input_block`), and the pop is gone."""
    from model_export.evaluation.motion_report import SCENES, real_figures, synth_clips

    thr = real_figures()[1]
    (c,) = synth_clips(True, scenes=tuple(s for s in SCENES if s[0] == "heldout_005"))
    q = clip_quality(c["joints"], c["fps"], c["height"], c["sdf"], c["events"], thr)
    assert q["pop_frames"] == 0, q["acc_peak_core"]


def test_worst_clips_take_each_clips_worst_value_in_the_figures_direction() -> None:
    """A clip with two sit-downs counts by its more upright one (a "min" figure), a pop count by
    the largest (a "max" one); figures no clip has are left out."""
    clips = [{"sit_down_lean_deg": [50.0, 31.0], "pop_frames": 0.0},
             {"sit_down_lean_deg": [40.0], "pop_frames": 2.0},
             {"sit_down_lean_deg": [33.0, 60.0], "pop_frames": 1.0}]
    worst = worst_clips(clips, ["a", "b", "c"])
    assert worst["sit_down_lean_deg"] == {"clip": 0, "name": "a", "value": 31.0}
    assert worst["pop_frames"] == {"clip": 1, "name": "b", "value": 2.0}
    assert "stand_up_lean_deg" not in worst
