"""COUCH release layout: a sequence the test writes itself in that layout (Y-up world, SMPL-H
poses, a scanned chair template and its pose) imports into the capture schema."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from couch_addon.core.procedural_chairs import chair_by_id, chair_to_world
from couch_addon.core.skeleton import axis_angle_to_matrix, matrix_to_axis_angle, rot_z
from model_export.data.amass import SMPL_PELVIS_REST, to_amass_arrays
from model_export.data.bvh import YUP_TO_ZUP
from model_export.data.capture_format import load_sequence, read_index
from model_export.data.couch_release import CouchReleaseError, load_couch_sequence
from model_export.data.import_captures import main as import_main
from model_export.data.synth.sequence import generate


def _write_obj(path: Path, verts: np.ndarray, faces: np.ndarray) -> None:
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="module")
def release(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    seq = next(s for s in (generate(i, 9) for i in range(20)) if s["contact_type"] != "none")
    root = tmp_path_factory.mktemp("couch")
    seq_dir, objects = root / "Date01_Sub01_chair07_sit", root / "objects"
    seq_dir.mkdir()
    (objects / "chair07").mkdir(parents=True)
    a = YUP_TO_ZUP
    arr = to_amass_arrays(seq["local_rot"], seq["root_pos"].astype(np.float64))  # Z-up world
    t = len(arr["poses"])
    root_y = a.T @ axis_angle_to_matrix(arr["poses"][:, :3])                   # the same motion, Y-up world
    poses = np.zeros((t, 156))
    poses[:, :66] = arr["poses"][:, :66]
    poses[:, :3] = matrix_to_axis_angle(root_y)
    trans = (arr["trans"] + SMPL_PELVIS_REST) @ a - SMPL_PELVIS_REST
    np.savez(seq_dir / "smpl_fit_all.npz", poses=poses, betas=np.zeros((t, 10)), trans=trans,
             frame_times=np.arange(t) / 30.0)
    chair = chair_by_id(str(seq["chair_id"]))
    v, f, _ = chair.mesh()
    _write_obj(objects / "chair07" / "chair07.obj", v, f)
    pose = seq["chair_pose"]
    obj_rot = a.T @ rot_z(pose[3])
    np.savez(seq_dir / "object_fit_all.npz", angles=np.tile(matrix_to_axis_angle(obj_rot), (t, 1)),
             trans=np.tile(a.T @ pose[:3], (t, 1)), frame_times=np.arange(t) / 30.0)
    (seq_dir / "info.json").write_text(json.dumps({"cat": "chair07", "gender": "male"}))
    return seq_dir, objects, seq


def test_couch_sequence_imports_with_its_scanned_chair(release: tuple[Path, Path, dict], tmp_path: Path) -> None:
    seq_dir, objects, seq = release
    out = tmp_path / "capture"
    assert import_main([str(seq_dir.parent), "--out", str(out), "--objects", str(objects),
                        "--height", f"{float(seq['subject_height']):.3f}"]) == 0
    entries = read_index(out)["sequences"]
    assert len(entries) == 1
    got = load_sequence(out / entries[0]["file"])
    report = json.loads((out / "report.json").read_text())
    assert report["sequences"][0]["world_up"] == "y" and report["sequences"][0]["chair"] == "scanned"
    # The pelvis path comes back in the Z-up world (the template body differs a little in proportions).
    err = np.linalg.norm(got["root_pos"] - seq["root_pos"], axis=-1)
    assert np.median(err) < 0.03, np.median(err)
    # The scanned chair lands where the generator put it.
    with np.load(out / "chairs" / f"{got['chair_id']}.npz") as mesh:
        placed = mesh["vertices"]
    v, _, _ = chair_by_id(str(seq["chair_id"])).mesh()
    np.testing.assert_allclose(placed, chair_to_world(v, seq["chair_pose"]) + [0, 0, placed[:, 2].min()], atol=2e-3)
    ev = {str(n): int(f) for n, f in zip(got["event_names"], got["event_frames"], strict=True)}
    assert "seated" in ev and got["contact_labels"][ev["seated"] + 15, 0] == 1  # pelvis on the scanned seat


def test_clear_errors_for_what_cannot_be_read(release: tuple[Path, Path, dict], tmp_path: Path) -> None:
    seq_dir, objects, _ = release
    with pytest.raises(CouchReleaseError, match="not found"):
        load_couch_sequence(seq_dir, tmp_path / "no_objects")
    frames_only = tmp_path / "frames_only"
    (frames_only / "t0000.000" / "person" / "fit02").mkdir(parents=True)
    (frames_only / "info.json").write_text(json.dumps({"cat": "chair07"}))
    with open(frames_only / "t0000.000" / "person" / "fit02" / "person_fit.pkl", "wb") as f:
        pickle.dump({"pose": np.zeros(156), "trans": np.zeros(3), "betas": np.zeros(10)}, f)
    with pytest.raises(CouchReleaseError, match="allow-pickle"):
        load_couch_sequence(frames_only)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "info.json").write_text("{}")
    with pytest.raises(CouchReleaseError, match="no body fits"):
        load_couch_sequence(empty)
