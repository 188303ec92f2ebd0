"""Command line: turn one capture sequence (.npz) into a BVH file that Blender's importer opens.

    python -m model_export.data.to_bvh SEQUENCE_FILE OUT.bvh
"""

from __future__ import annotations

import argparse
import sys
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from couch_addon.core.skeleton import HEAD_TOP_FRACTION, JOINT_INDEX, JOINT_NAMES, PARENTS
from model_export.data.bvh import write_bvh
from model_export.data.capture_format import FPS, CaptureFormatError, load_sequence


def _scalar(value: object, default: float) -> float:
    """A stored scalar as float; capture files may hand scalars back as 1-element arrays."""
    arr = np.asarray(value if value is not None else default, dtype=np.float64).reshape(-1)
    if arr.size != 1:
        raise ValueError(f"expected a scalar, got {arr.size} values")
    return float(arr[0])


def sequence_to_bvh(sequence_file: str | Path, out_file: str | Path) -> int:
    """Convert one sequence; returns its frame count. Raises ValueError / OSError with a reason."""
    seq = load_sequence(sequence_file)
    q = np.asarray(seq["local_rot"], dtype=np.float64)
    root = np.asarray(seq["root_pos"], dtype=np.float64)
    offsets = np.asarray(seq["rest_offsets"], dtype=np.float64)
    n = len(JOINT_NAMES)
    if q.ndim != 3 or q.shape[1:] != (n, 4):
        raise ValueError(f"{sequence_file}: local_rot has shape {q.shape}, expected (T, {n}, 4)")
    if offsets.shape != (n, 3):
        raise ValueError(f"{sequence_file}: rest_offsets has shape {offsets.shape}, expected ({n}, 3)")
    fps = _scalar(seq.get("fps"), FPS)
    # The head's End Site at the top of the head gives Blender's head bone its real length.
    height = _scalar(seq.get("subject_height"), 0.0)
    end_sites = None
    if height > 0:
        end_sites = {JOINT_INDEX["Head"]: np.array([0.0, 0.0, HEAD_TOP_FRACTION * height])}
    write_bvh(out_file, q, root, offsets, JOINT_NAMES, PARENTS, fps=fps, end_sites=end_sites)
    return int(q.shape[0])


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model_export.data.to_bvh",
                                     description="Write a capture sequence (.npz) as a Y-up, metre BVH.")
    parser.add_argument("sequence_file", type=Path,
                        help="capture sequence .npz (model_export.data.capture_format)")
    parser.add_argument("out_bvh", type=Path, help="BVH file to write")
    args = parser.parse_args(argv)
    if not args.sequence_file.is_file():
        parser.error(f"sequence file {args.sequence_file} does not exist")
    if not args.out_bvh.parent.is_dir():
        parser.error(f"output folder {args.out_bvh.parent} does not exist")
    try:
        frames = sequence_to_bvh(args.sequence_file, args.out_bvh)
    except (CaptureFormatError, ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile) as exc:
        msg = f"missing key {exc}" if isinstance(exc, KeyError) else str(exc)
        if not isinstance(exc, CaptureFormatError | KeyError):
            msg = f"cannot read it as a capture sequence: {msg}"
        print(f"{parser.prog}: error: {args.sequence_file}: {msg}", file=sys.stderr)
        return 1
    print(f"wrote {args.out_bvh} ({frames} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
