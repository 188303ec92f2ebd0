"""The capture file format: one ``.npz`` per sequence plus ``index.json``; schema in CAPTURE_SCHEMA.md.

Files are written with a fixed zip timestamp so the same data gives byte-identical files (numpy's
own ``savez`` stamps the current time). Strings are stored as numpy unicode arrays: no pickle.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

SCHEMA_VERSION = 1
FPS = 30
CONTACT_LABEL_NAMES = ("Pelvis", "L_Hand", "R_Hand", "L_Foot", "R_Foot")
ACTION_NAMES = ("idle", "walk", "sit")
CONTACT_TYPES = (
    "none", "left_armrest", "right_armrest", "both_armrests", "left_seat", "right_seat", "both_seat",
    "seat_edge",
)
SEATED_STYLES = ("idle", "lean_back", "cross_legs", "lean_forward", "chin_on_hand")

# Keys every sequence file holds, with their dtype kind; checked on load.
REQUIRED_KEYS: dict[str, str] = {
    "schema_version": "i", "fps": "i", "sequence_id": "U", "subject_id": "i", "subject_height": "f",
    "rest_offsets": "f", "chair_id": "U", "chair_family": "U", "chair_pose": "f", "local_rot": "f",
    "root_pos": "f", "joints": "f", "action": "f", "phase": "f", "hand_phase": "f",
    "contact_labels": "u", "contact_points": "f", "contact_mask": "b", "contact_type": "U",
    "sit_target": "f", "style": "U", "stands_up": "b", "event_names": "U", "event_frames": "i",
}


class CaptureFormatError(ValueError):
    """A capture file that is missing keys or was written by another schema version."""


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buf.getvalue())
    os.replace(tmp, path)


def save_sequence(path: str | Path, seq: dict[str, Any]) -> None:
    """Write one sequence; `seq` must hold every key of REQUIRED_KEYS (schema_version is added)."""
    arrays = {k: np.asarray(v) for k, v in seq.items()}
    arrays["schema_version"] = np.asarray(SCHEMA_VERSION, dtype=np.int32)
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        raise CaptureFormatError(f"sequence is missing keys {missing}")
    write_npz(Path(path), arrays)


def load_sequence(path: str | Path) -> dict[str, Any]:
    """Read one sequence file, checking its schema version and keys; scalars come back as Python."""
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    version = int(arrays.get("schema_version", -1))
    if version != SCHEMA_VERSION:
        raise CaptureFormatError(
            f"{path}: capture schema version {version}, this code reads version {SCHEMA_VERSION}")
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        raise CaptureFormatError(f"{path}: missing keys {missing}")
    out: dict[str, Any] = {}
    for k, v in arrays.items():
        out[k] = v.item() if v.ndim == 0 else v
    return out


def events(seq: dict[str, Any]) -> dict[str, int]:
    """The sequence's named event frames (walk_start, sit_start, seated, ...)."""
    return {str(n): int(f) for n, f in zip(seq["event_names"], seq["event_frames"], strict=True)}


def write_index(out_dir: str | Path, entries: list[dict[str, Any]], meta: dict[str, Any]) -> None:
    """index.json: one entry per sequence (file name and summary), sorted by sequence id."""
    doc = {"schema_version": SCHEMA_VERSION, "fps": FPS, **meta,
           "sequences": sorted(entries, key=lambda e: e["sequence_id"])}
    tmp = Path(out_dir) / "index.json.tmp"
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, Path(out_dir) / "index.json")


def read_index(out_dir: str | Path) -> dict[str, Any]:
    path = Path(out_dir) / "index.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: is {out_dir} a capture folder made by model_export.data.synth?")
    doc = json.loads(path.read_text())
    if doc.get("schema_version") != SCHEMA_VERSION:
        raise CaptureFormatError(
            f"{path}: schema version {doc.get('schema_version')}, this code reads {SCHEMA_VERSION}")
    return doc


def iter_sequences(out_dir: str | Path):
    """Yield (entry, sequence) for every sequence listed in a capture folder's index."""
    doc = read_index(out_dir)
    for entry in doc["sequences"]:
        yield entry, load_sequence(Path(out_dir) / entry["file"])
