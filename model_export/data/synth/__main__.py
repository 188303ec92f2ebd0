"""Generate the synthetic capture set: ``python -m model_export.data.synth --out DIR --sequences N --seed S``.

Sequences are independent (each has its own generator seeded by (seed, index)), so they are made
in parallel worker processes and the files are identical whatever the worker count.
"""

from __future__ import annotations

import argparse
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from couch_addon.core.procedural_chairs import catalogue
from model_export.data.capture_format import save_sequence, write_index, write_npz
from model_export.data.synth.sequence import generate


def _make_one(args: tuple[int, int, str]) -> dict:
    index, seed, out = args
    seq = generate(index, seed)
    name = f"{seq['sequence_id']}.npz"
    save_sequence(Path(out) / name, seq)
    return {
        "sequence_id": seq["sequence_id"], "file": name, "frames": int(len(seq["joints"])),
        "subject_id": int(seq["subject_id"]), "chair_id": seq["chair_id"], "chair_family": seq["chair_family"],
        "contact_type": seq["contact_type"], "style": seq["style"], "stands_up": bool(seq["stands_up"]),
        "start_angle_deg": round(float(np.degrees(np.arctan2(seq["start_xy_chair"][0],
                                                             -seq["start_xy_chair"][1]))), 1),
        "start_distance_m": round(float(np.linalg.norm(seq["start_xy_chair"])), 3),
    }


def write_chairs(out: Path) -> None:
    """The catalogue's meshes as .npz (vertices, faces, face part labels) for people and tools."""
    chair_dir = out / "chairs"
    chair_dir.mkdir(parents=True, exist_ok=True)
    for split in ("train", "heldout"):
        for chair in catalogue(split):
            v, f, lab = chair.mesh()
            path = chair_dir / f"{chair.chair_id}.npz"
            save_arrays = {"vertices": v.astype(np.float32), "faces": f.astype(np.int32),
                           "face_labels": lab.astype(np.int8)}
            write_npz(path, save_arrays)


def synthesize(out: str | Path, sequences: int, seed: int, workers: int | None = None,
               progress: bool = True) -> list[dict]:
    """Generate `sequences` sequences into `out` with an index; returns the index entries."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    workers = workers or min(os.cpu_count() or 1, 8)
    jobs = [(i, seed, str(out)) for i in range(sequences)]
    entries: list[dict] = []
    bar = tqdm(total=sequences, desc="sequences", unit="seq", disable=not progress)
    if workers == 1:
        for job in jobs:
            entries.append(_make_one(job))
            bar.update()
    else:
        with ProcessPoolExecutor(workers) as pool:
            for entry in pool.map(_make_one, jobs, chunksize=4):
                entries.append(entry)
                bar.update()
    bar.close()
    write_chairs(out)
    write_index(out, entries, {"seed": seed, "generator": "model_export.data.synth"})
    return entries


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.data.synth", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output folder (created)")
    ap.add_argument("--sequences", type=int, default=600, help="number of sequences (600 is about 3 h)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    args = ap.parse_args(argv)
    if args.sequences < 1:
        ap.error("--sequences must be at least 1")
    entries = synthesize(args.out, args.sequences, args.seed, args.workers)
    frames = sum(e["frames"] for e in entries)
    print(f"wrote {len(entries)} sequences, {frames} frames ({frames / 30 / 3600:.2f} h at 30 fps) to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
