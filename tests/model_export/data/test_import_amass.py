"""AMASS-style npz takes: SMPL / SMPL-H poses at another frame rate, played on our skeleton."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from couch_addon.core.labels import auto_labels
from couch_addon.core.skeleton import forward_kinematics, make_body, matrix_to_quat, quat_to_matrix
from model_export.data.amass import AmassError, load_amass, to_amass_arrays
from model_export.data.capture_format import FPS
from model_export.data.retarget import resample
from model_export.data.synth.sequence import generate


def test_smplh_120fps(tmp_path: Path) -> None:
    seq = generate(6, 0)          # subject 2 (1.72 m): sequences come in groups of three per subject
    body = make_body(1.70)
    rot = quat_to_matrix(seq["local_rot"].astype(np.float64))
    _, joints = forward_kinematics(rot, seq["root_pos"].astype(np.float64), body.offsets)
    root_r, rot_r = resample(seq["root_pos"].astype(np.float64), rot, FPS, 120.0)
    arr = to_amass_arrays(matrix_to_quat(rot_r), root_r, 120.0)
    # SMPL-H: 52 joints (the 30 finger joints after the 22 body joints); AMASS standing is +90 deg about X.
    poses = np.zeros((len(root_r), 156))
    poses[:, :66] = arr["poses"][:, :66]
    np.savez(tmp_path / "take_poses.npz", poses=poses, trans=arr["trans"], mocap_framerate=120.0,
             betas=np.zeros(16), gender="neutral")
    take = load_amass(tmp_path / "take_poses.npz")
    assert take.info["source_fps"] == 120.0 and take.info["pose_joints"] == 52
    n = min(len(take.joints), len(joints))
    err = np.linalg.norm(take.joints[:n, :22] - joints[:n, :22], axis=-1)
    assert err.max() < 0.01
    lab = auto_labels(take.joints, FPS, take.height)
    assert len(lab["sits"]) == 1


def test_rejects_non_amass(tmp_path: Path) -> None:
    np.savez(tmp_path / "x.npz", vertices=np.zeros((3, 3)))
    with pytest.raises(AmassError, match="poses"):
        load_amass(tmp_path / "x.npz")
    np.savez(tmp_path / "y.npz", poses=np.zeros((5, 30)), trans=np.zeros((5, 3)))
    with pytest.raises(AmassError, match="22"):
        load_amass(tmp_path / "y.npz")


def test_standing_is_amass_root_convention() -> None:
    """Our rest pose (identity) is AMASS's standing root orientation, +90 degrees about X."""
    q = np.zeros((1, 24, 4))
    q[..., 0] = 1.0
    arr = to_amass_arrays(q, np.zeros((1, 3)))
    np.testing.assert_allclose(arr["poses"][0, :3], [np.pi / 2, 0, 0], atol=1e-9)
    np.testing.assert_allclose(arr["poses"][0, 3:], 0, atol=1e-9)
