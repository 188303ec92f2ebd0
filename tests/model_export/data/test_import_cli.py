"""python -m model_export.data.import_captures: a folder of takes in, a capture folder and report out."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from couch_addon.core.procedural_chairs import chair_by_id
from couch_addon.core.skeleton import forward_kinematics, make_body, quat_to_matrix
from model_export.data.amass import to_amass_arrays
from model_export.data.capture_format import REQUIRED_KEYS, iter_sequences, save_sequence
from model_export.data.import_captures import main
from model_export.data.synth.sequence import generate
from model_export.data.to_bvh import sequence_to_bvh


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, dict, dict]:
    src = tmp_path_factory.mktemp("src")
    out = tmp_path_factory.mktemp("out") / "captures"
    a = generate(0, 0)  # both_seat contact
    save_sequence(src / "a.npz.tmp", a)
    sequence_to_bvh(src / "a.npz.tmp", src / "a_take.bvh")
    (src / "a.npz.tmp").unlink()
    # The same take's chair given by the user, as a mesh file and a pose.
    v, f, _ = chair_by_id(a["chair_id"]).mesh()
    np.savez(src / "chair_a.npz", vertices=v, faces=f)
    (src / "a_take.chair.json").write_text(json.dumps({"mesh": "chair_a.npz", "pose": a["chair_pose"].tolist()}))
    b = generate(24, 0)  # subject 2, stands up; as an AMASS take on the template body, chair fitted
    np.savez(src / "b_poses.npz", **to_amass_arrays(b["local_rot"], b["root_pos"], 30.0))
    c = generate(5, 0)
    sl = slice(0, 20)  # too short
    np.savez(src / "c_poses.npz", **to_amass_arrays(c["local_rot"][sl], c["root_pos"][sl], 30.0))
    d = generate(7, 0)  # walking only: no sit
    sl = slice(0, 150)
    np.savez(src / "d_poses.npz", **to_amass_arrays(d["local_rot"][sl], d["root_pos"][sl], 30.0))
    (src / "e.bvh").write_text("not a bvh\n")
    assert main([str(src), "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    return out, report, a, b


def test_report(imported) -> None:
    _, report, _, _ = imported
    assert report["takes"] == 5  # chair_a.npz is the sidecar's mesh, not a take
    assert report["imported"] == 2
    reasons = {r["source"]: r["reason"] for r in report["rejected"]}
    assert "too short" in reasons["c_poses.npz"]
    assert "no sit" in reasons["d_poses.npz"]
    assert "cannot read" in reasons["e.bvh"]
    assert report["sits"] == 2
    by_src = {s["source"]: s for s in report["sequences"]}
    assert by_src["a_take.bvh"]["chair"] == "given" and by_src["b_poses.npz"]["chair"] == "fitted"
    assert by_src["a_take.bvh"]["hand_contacts"] == [1, 1]


def test_capture_files(imported) -> None:
    out, _, a, b = imported
    seqs = {e["source"]: (e, s) for e, s in iter_sequences(out)}
    assert set(seqs) == {"a_take.bvh", "b_poses.npz"}
    for entry, s in seqs.values():
        assert set(REQUIRED_KEYS) <= set(s)
        assert (out / "chairs" / f"{entry['chair_id']}.npz").is_file()
        assert s["action"].shape == (len(s["joints"]), 3) and s["contact_labels"].dtype == np.uint8
    _, sa = seqs["a_take.bvh"]
    assert np.linalg.norm(sa["joints"] - a["joints"], axis=-1).max() < 0.01
    assert sa["contact_type"] == a["contact_type"] == "both_seat"
    assert (np.abs(sa["contact_labels"].astype(int) - a["contact_labels"]).mean(0) < 0.05).all()
    assert np.nanmax(np.linalg.norm(sa["contact_points"] - a["contact_points"], axis=-1)) < 0.05
    _, sb = seqs["b_poses.npz"]
    assert bool(sb["stands_up"]) == bool(b["stands_up"]) is True
    body = make_body(1.70)
    _, jb = forward_kinematics(quat_to_matrix(b["local_rot"].astype(np.float64)), b["root_pos"], body.offsets)
    assert np.linalg.norm(sb["joints"] - jb, axis=-1).max() < 0.01
    # The fitted seat is under the seated pelvis.
    assert sb["contact_labels"][:, 0].sum() > 0.8 * (sb["action"].argmax(1) == 2).sum() - 60
