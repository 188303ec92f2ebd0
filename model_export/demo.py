"""The main demo job: make a small capture set and show it.

    python -m model_export.demo --out out/demo

Writes a capture folder (``capture/``), a strip of frames and a top-view trajectory for a few of
its sequences, a side-by-side plot of sitting down against the CMU reference take, a BVH export
of one sequence, and the capture report (``report.txt``). Until the bake lands (issue 5) this is
what the README's main command runs.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
from pathlib import Path

import numpy as np

from couch_addon.core.metrics import trunk_lean_deg
from couch_addon.core.skeleton import JOINT_INDEX
from model_export import capture_report
from model_export.capture_format import events, iter_sequences
from model_export.render_strip import render_compare_sit, render_strip, render_trajectory
from model_export.synth.__main__ import synthesize
from model_export.to_bvh import sequence_to_bvh


def sit_curve(pelvis: np.ndarray, neck: np.ndarray, fps: float) -> dict[str, np.ndarray]:
    """Pelvis height over its standing height and trunk lean against time, for the comparison plot."""
    standing = float(np.median(pelvis[: max(3, int(0.3 * fps)), 2]))
    joints = np.zeros((len(pelvis), 24, 3))
    joints[:, JOINT_INDEX["Pelvis"]] = pelvis
    joints[:, JOINT_INDEX["Neck"]] = neck
    return {"t": np.arange(len(pelvis)) / fps, "pelvis_height_ratio": pelvis[:, 2] / standing,
            "trunk_lean_deg": trunk_lean_deg(joints)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/demo")
    ap.add_argument("--sequences", type=int, default=24)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = Path(args.out)
    capture = out / "capture"
    print(f"1/4 synthesising {args.sequences} sequences into {capture}")
    synthesize(capture, args.sequences, args.seed)

    print("2/4 rendering strips and trajectories")
    curves: dict[str, dict[str, np.ndarray]] = {}
    shown = 0
    for entry, seq in iter_sequences(capture):
        ev = events(seq)
        subject = int(seq["subject_id"])
        if shown < 3:
            frames = np.linspace(max(0, ev["walk_end"] - 45), min(len(seq["joints"]) - 1,
                                 ev["seated"] + 60), 8).astype(int).tolist()
            render_strip(seq, out / f"{entry['sequence_id']}_sit.png", frames=frames)
            render_strip(seq, out / f"{entry['sequence_id']}_whole.png")
            render_trajectory(seq, out / f"{entry['sequence_id']}_traj.png")
            shown += 1
        name = f"synthetic subject {subject}"
        if name not in curves:
            a, b = max(0, ev["sit_start"] - 15), min(len(seq["joints"]), ev["seated"] + 45)
            j = seq["joints"].astype(np.float64)
            c = sit_curve(j[:, 0], j[:, JOINT_INDEX["Neck"]], 30.0)
            curves[name] = {k: v[a:b] for k, v in c.items()}
    try:
        from model_export.reference_mocap import load_reference_take

        ref = load_reference_take()
        curves["CMU 143_18 (real)"] = sit_curve(ref["joints"]["Pelvis"], ref["joints"]["Neck"], ref["fps"])
    except (OSError, ValueError) as exc:
        print(f"   (reference take not available: {exc})")
    render_compare_sit(curves, out / "sit_vs_reference.png")

    print("3/4 exporting a BVH")
    first = sorted(capture.glob("seq_*.npz"))[0]
    sequence_to_bvh(first, out / f"{first.stem}.bvh")

    print("4/4 capture report")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = capture_report.main([str(capture), "--json", str(out / "report.json")])
    (out / "report.txt").write_text(buf.getvalue())
    print(buf.getvalue())
    print(f"done: pictures, BVH and report in {out}/")
    return code


if __name__ == "__main__":
    sys.exit(main())
