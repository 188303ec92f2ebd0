"""The motion-quality report on real files: the CMU take (timed like reference_mocap times it),
synthetic captures with their chairs, and the command's report.md / metrics.json."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model_export.data.reference_mocap import reference_figures, reference_file
from model_export.data.synth.__main__ import synthesize
from model_export.evaluation.motion_report import load_clip, main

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
