"""BVH import: round trip through model_export.data.to_bvh, other skeletons' names, units, axes and
frame rates, user name maps, and the real CMU take."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from couch_addon.core.labels import auto_labels
from couch_addon.core.skeleton import JOINT_NAMES, PARENTS, matrix_to_quat, quat_to_matrix
from model_export.data.bvh import ZUP_TO_YUP, write_bvh
from model_export.data.capture_format import FPS, save_sequence
from model_export.data.reference_mocap import reference_file
from model_export.data.retarget import MIXAMO_MAP, RetargetError, resample, retarget_bvh
from model_export.data.synth.sequence import generate
from model_export.data.to_bvh import sequence_to_bvh


@pytest.fixture(scope="module")
def seq() -> dict:
    return generate(3, 0)


def test_round_trip_through_to_bvh(seq: dict, tmp_path: Path) -> None:
    save_sequence(tmp_path / "s.npz", seq)
    sequence_to_bvh(tmp_path / "s.npz", tmp_path / "s.bvh")
    take = retarget_bvh(tmp_path / "s.bvh")
    assert take.info["name_map"] == "smpl" and take.info["unit"] == "m" and take.info["up"] == "y"
    err = np.linalg.norm(take.joints - seq["joints"], axis=-1)
    assert err.max() < 0.01
    assert take.height == pytest.approx(float(seq["subject_height"]), abs=0.01)
    lab = auto_labels(take.joints, FPS, take.height)
    assert len(lab["sits"]) == 1


def _write_foreign(seq: dict, path: Path, names: list[str], unit: float, fps: float, z_up: bool) -> None:
    """The capture as another tool would write it: other names, units, up axis and frame rate."""
    rot = quat_to_matrix(seq["local_rot"].astype(np.float64))
    root = seq["root_pos"].astype(np.float64)
    root_r, rot_r = resample(root, rot, FPS, fps)
    offsets = seq["rest_offsets"].astype(np.float64) / unit
    root_r = root_r / unit
    if z_up:  # undo write_bvh's turn to Y up, so the file keeps Z up
        a = ZUP_TO_YUP.T
        offsets, root_r, rot_r = offsets @ a.T, root_r @ a.T, a @ rot_r @ a.T
    write_bvh(path, matrix_to_quat(rot_r), root_r, offsets, names, PARENTS, fps=fps)


def test_mixamo_names_cm_z_up_60fps(seq: dict, tmp_path: Path) -> None:
    names = ["mixamorig:" + MIXAMO_MAP[n] for n in JOINT_NAMES]
    _write_foreign(seq, tmp_path / "m.bvh", names, 0.01, 60.0, z_up=True)
    take = retarget_bvh(tmp_path / "m.bvh")
    assert (take.info["name_map"], take.info["unit"], take.info["up"]) == ("mixamo", "cm", "z")
    assert take.info["source_fps"] == pytest.approx(60.0)
    n = min(len(take.joints), len(seq["joints"]))
    assert abs(len(take.joints) - len(seq["joints"])) <= 1
    assert np.linalg.norm(take.joints[:n] - seq["joints"][:n], axis=-1).max() < 0.01


def test_user_name_map(seq: dict, tmp_path: Path) -> None:
    names = [f"bone{i:02d}" for i in range(len(JOINT_NAMES))]
    _write_foreign(seq, tmp_path / "u.bvh", names, 0.0254, 30.0, z_up=False)
    with pytest.raises(RetargetError, match="no name map"):
        retarget_bvh(tmp_path / "u.bvh")
    (tmp_path / "map.json").write_text(json.dumps({"studio": dict(zip(JOINT_NAMES, names, strict=True))}))
    take = retarget_bvh(tmp_path / "u.bvh", tmp_path / "map.json")
    assert (take.info["name_map"], take.info["unit"]) == ("studio", "inch")
    assert np.linalg.norm(take.joints - seq["joints"], axis=-1).max() < 0.01


def test_cmu_reference_take() -> None:
    path = reference_file()
    if not path.is_file():
        pytest.skip(f"{path} not present")
    take = retarget_bvh(path)
    assert (take.info["name_map"], take.info["unit"], take.info["up"]) == ("cmu", "cmu", "y")
    assert 1.45 < take.height < 1.95
    assert take.info["fit_error_mean_m"] < 0.02
    lab = auto_labels(take.joints, FPS, take.height)
    assert len(lab["sits"]) in (1, 2)
    assert (lab["action"].argmax(1) == 2).mean() > 0.4
