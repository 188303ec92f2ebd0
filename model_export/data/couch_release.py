"""Sequences in the COUCH release layout (BEHAVE-style, as the paper's dataset README describes it),
as far as can be read without the data or the SMPL model files.

    <sequence>/info.json                       gender, the object's name ("cat" or "obj_name")
    <sequence>/smpl_fit_all.npz                poses (T, 156) SMPL-H axis-angle, trans (T, 3), frame_times (T,)
    <sequence>/object_fit_all.npz              angles (T, 3) axis-angle, trans (T, 3), frame_times (T,)
    <sequence>/t0000.000/person/fit02/person_fit.pkl      per-frame fits (pickle: only with allow_pickle)
    <sequence>/t0000.000/<object>/fit01/<object>_fit.pkl  per-frame object pose (pickle: only with allow_pickle)
    <objects>/<object>/<object>.obj            the scanned object's template mesh

The body plays on the project's skeleton like an AMASS take (`amass.smpl_take`; betas need the SMPL
model and are not used). The world's up axis is found from the body (head above pelvis). The chair
is the template mesh placed by the median object pose, returned in world coordinates (chair pose
identity: the canonical front of a scanned chair is not known here). Everything that cannot be
read raises `CouchReleaseError` naming the file and what to do.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np

from couch_addon.core.skeleton import JOINT_INDEX, axis_angle_to_matrix
from model_export.data.amass import smpl_take
from model_export.data.bvh import YUP_TO_ZUP
from model_export.data.capture_format import FPS
from model_export.data.mesh_file import read_mesh
from model_export.data.retarget import Retargeted

BODY_FILE = "smpl_fit_all.npz"
OBJECT_FILE = "object_fit_all.npz"


class CouchReleaseError(ValueError):
    """A COUCH-layout sequence that cannot be read, with the reason and the fix."""


def is_couch_sequence(path: Path) -> bool:
    return path.is_dir() and (path / "info.json").is_file()


def _frame_dirs(seq: Path) -> list[Path]:
    return sorted(p for p in seq.iterdir() if p.is_dir() and p.name.startswith("t") and "." in p.name)


def _load_pickle(path: Path, allow_pickle: bool) -> dict:
    if not allow_pickle:
        raise CouchReleaseError(
            f"{path}: per-frame fits are pickle files, which can run code when loaded; pass "
            f"allow_pickle=True (import_captures --allow-pickle) for files you trust, or convert the "
            f"sequence to {BODY_FILE} / {OBJECT_FILE}")
    with open(path, "rb") as f:
        return pickle.load(f)  # noqa: S301 - only with the user's explicit allow_pickle


def _fps(frame_times: np.ndarray | None) -> float:
    if frame_times is None or len(frame_times) < 2:
        return float(FPS)
    step = float(np.median(np.diff(np.asarray(frame_times, dtype=np.float64))))
    return 1.0 / step if step > 0 else float(FPS)


def _body_arrays(seq: Path, allow_pickle: bool) -> tuple[np.ndarray, np.ndarray, float]:
    if (seq / BODY_FILE).is_file():
        with np.load(seq / BODY_FILE, allow_pickle=False) as d:
            if "poses" not in d.files or "trans" not in d.files:
                raise CouchReleaseError(f"{seq / BODY_FILE}: needs 'poses' and 'trans' (has {sorted(d.files)})")
            times = d["frame_times"] if "frame_times" in d.files else None
            return np.asarray(d["poses"], float), np.asarray(d["trans"], float), _fps(times)
    fits = [f / "person" / "fit02" / "person_fit.pkl" for f in _frame_dirs(seq)]
    fits = [f for f in fits if f.is_file()]
    if not fits:
        raise CouchReleaseError(f"{seq}: no body fits: looked for {BODY_FILE} and t*/person/fit02/person_fit.pkl")
    data = [_load_pickle(f, allow_pickle) for f in fits]
    times = [float(f.parent.parent.parent.name[1:]) for f in fits]
    return (np.stack([np.asarray(d["pose"], float) for d in data]),
            np.stack([np.asarray(d["trans"], float) for d in data]), _fps(np.array(times)))


def _object_pose(seq: Path, name: str, allow_pickle: bool) -> tuple[np.ndarray, np.ndarray] | None:
    """Median rotation (3, 3) and translation (3,) of the object in the source world, or None."""
    if (seq / OBJECT_FILE).is_file():
        with np.load(seq / OBJECT_FILE, allow_pickle=False) as d:
            angles, trans = np.asarray(d["angles"], float), np.asarray(d["trans"], float)
    else:
        fits = [f / name / "fit01" / f"{name}_fit.pkl" for f in _frame_dirs(seq)]
        fits = [f for f in fits if f.is_file()]
        if not fits:
            return None
        data = [_load_pickle(f, allow_pickle) for f in fits]
        angles = np.stack([np.asarray(d["angle"], float) for d in data])
        trans = np.stack([np.asarray(d["trans"], float) for d in data])
    i = int(np.argmin(np.linalg.norm(trans - np.median(trans, 0), axis=1)))  # the most typical frame
    return axis_angle_to_matrix(angles[i]), trans[i]


def _world_up(poses: np.ndarray, trans: np.ndarray, fps: float, height: float) -> tuple[str, Retargeted]:
    """Try each up convention; keep the one that stands the body up (head above pelvis)."""
    best = None
    for up in ("z", "y", "-y"):
        take = smpl_take(poses, trans, fps, height, up, floor=True)
        rise = float(np.median(take.joints[:, JOINT_INDEX["Head"], 2] - take.joints[:, 0, 2]))
        if best is None or rise > best[0]:
            best = (rise, up, take)
    assert best is not None
    return best[1], best[2]


def load_couch_sequence(seq: str | Path, objects_dir: str | Path | None = None, height: float = 1.70,
                        allow_pickle: bool = False) -> tuple[Retargeted, tuple[np.ndarray, np.ndarray] | None]:
    """The take and, when its template mesh is found, the chair mesh (vertices in the take's
    Z-up world, faces); without a mesh the importer fits a procedural chair."""
    seq = Path(seq)
    if not is_couch_sequence(seq):
        raise CouchReleaseError(f"{seq}: not a COUCH-layout sequence (no info.json)")
    try:
        info = json.loads((seq / "info.json").read_text())
    except json.JSONDecodeError as exc:
        raise CouchReleaseError(f"{seq / 'info.json'}: not JSON ({exc})") from exc
    poses, trans, fps = _body_arrays(seq, allow_pickle)
    if poses.ndim != 2 or poses.shape[1] < 66:
        raise CouchReleaseError(f"{seq}: poses must be (T, 156) SMPL-H or (T, 72) SMPL, got {poses.shape}")
    up, take = _world_up(poses, trans, fps, height)
    take.info.update({"format": "couch", "world_up": up, "object": info.get("cat", info.get("obj_name"))})
    name = info.get("cat", info.get("obj_name"))
    if not name or objects_dir is None:
        return take, None
    mesh_path = Path(objects_dir) / name / f"{name}.obj"
    if not mesh_path.is_file():
        raise CouchReleaseError(f"{seq}: object template {mesh_path} not found (give the release's objects folder)")
    pose = _object_pose(seq, name, allow_pickle)
    if pose is None:
        raise CouchReleaseError(f"{seq}: no object pose: looked for {OBJECT_FILE} and t*/{name}/fit01/{name}_fit.pkl")
    verts, faces = read_mesh(mesh_path)
    rot, t = pose
    world = verts @ rot.T + t
    a = YUP_TO_ZUP
    w = {"z": np.eye(3), "y": a, "-y": a @ np.diag([1.0, -1.0, -1.0])}[up]
    shift = float(take.info.get("floor_shift_m", 0.0))
    return take, (world @ w.T + np.array([0.0, 0.0, shift]), faces)
