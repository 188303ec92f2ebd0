"""The main demo job: make a small capture set and show it, then bake a walk-up-and-sit in Blender.

    python -m model_export.demo --out out/demo [--no-bake | --bake-only]

Writes a capture folder (``capture/``), a strip of frames and a top-view trajectory for a few of
its sequences, a side-by-side plot of sitting down against the CMU reference take, a BVH export
of one sequence, and the capture report (``report.txt``). Then, in the bpy module, the add-on's
demo bake (`couch_addon.blender.demo_scene.bake_demo`): a held-out armchair, the add-on's body,
ContactNet contacts, a 16 s bake, a Cycles still of a seated frame (``couch_demo_seated.png``),
the contact heatmap (``couch_demo_heatmap.png``) and the scene saved as ``couch_demo.blend``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from couch_addon.core.metrics import trunk_lean_deg
from couch_addon.core.skeleton import JOINT_INDEX
from model_export.data import capture_report
from model_export.data.capture_format import events, iter_sequences
from model_export.data.render_strip import render_compare_sit, render_strip, render_trajectory
from model_export.data.synth.__main__ import synthesize
from model_export.data.to_bvh import sequence_to_bvh


def sit_curve(pelvis: np.ndarray, neck: np.ndarray, fps: float) -> dict[str, np.ndarray]:
    """Pelvis height over its standing height and trunk lean against time, for the comparison plot."""
    standing = float(np.median(pelvis[: max(3, int(0.3 * fps)), 2]))
    joints = np.zeros((len(pelvis), 24, 3))
    joints[:, JOINT_INDEX["Pelvis"]] = pelvis
    joints[:, JOINT_INDEX["Neck"]] = neck
    return {"t": np.arange(len(pelvis)) / fps, "pelvis_height_ratio": pelvis[:, 2] / standing,
            "trunk_lean_deg": trunk_lean_deg(joints)}


def bake_in_blender(out: Path, seed: int = 0, seconds: float = 16.0, resolution: tuple[int, int] = (480, 360),
                    samples: int = 16) -> dict:
    """The add-on's demo bake in the bpy module (Blender's user folder redirected to a temporary
    one, so nothing is read from or written to the home folder). Returns `bake_demo`'s result."""
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="couch_demo_blender_"))
    try:
        import bpy  # noqa: F401
    except ImportError as exc:
        raise RuntimeError("the bake demo needs the bpy module: ./scripts/setup.sh installs it "
                           "(pip install -e '.[blender]')") from exc
    from couch_addon.blender.demo_scene import bake_demo

    return bake_demo(out, seed=seed, seconds=seconds, resolution=resolution, samples=samples)


def print_bake(result: dict) -> None:
    t = result["timings"]
    print(f"   baked {result['frames']} frames ({result['frames'] / 30:.0f} s) on {result['chair_id']} in "
          f"{t['bake']:.1f} s (action {result['action']!r}); seated frame {result['seated_frame']}")
    print(f"   blend file:     {result['blend']}")
    print(f"   seated preview: {result['preview']}")
    if "heatmap" in result:
        print(f"   heatmap:        {result['heatmap']}")
    print("   timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in t.items()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/demo")
    ap.add_argument("--sequences", type=int, default=24)
    ap.add_argument("--seed", type=int, default=0)
    group = ap.add_mutually_exclusive_group()
    group.add_argument("--no-bake", action="store_true", help="only the capture part (no bpy needed)")
    group.add_argument("--bake-only", action="store_true", help="only the Blender bake")
    ap.add_argument("--samples", type=int, default=16, help="Cycles samples of the bake demo's renders")
    ap.add_argument("--resolution", type=int, nargs=2, default=(480, 360), metavar=("W", "H"),
                    help="size of the bake demo's renders")
    ap.add_argument("--bake-seconds", type=float, default=16.0, help="length of the baked motion")
    args = ap.parse_args(argv)
    bake_args = {"seed": args.seed, "seconds": args.bake_seconds, "resolution": tuple(args.resolution),
                 "samples": args.samples}
    out = Path(args.out)
    if args.bake_only:
        print("baking the demo in Blender (bpy)")
        t0 = time.perf_counter()
        print_bake(bake_in_blender(out, **bake_args))
        print(f"done in {time.perf_counter() - t0:.0f} s: {out}/couch_demo.blend")
        return 0
    steps = 4 if args.no_bake else 5
    capture = out / "capture"
    print(f"1/{steps} synthesising {args.sequences} sequences into {capture}")
    synthesize(capture, args.sequences, args.seed)

    print(f"2/{steps} rendering strips and trajectories")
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
        from model_export.data.reference_mocap import load_reference_take

        ref = load_reference_take()
        curves["CMU 143_18 (real)"] = sit_curve(ref["joints"]["Pelvis"], ref["joints"]["Neck"], ref["fps"])
    except (OSError, ValueError) as exc:
        print(f"   (reference take not available: {exc})")
    render_compare_sit(curves, out / "sit_vs_reference.png")

    print(f"3/{steps} exporting a BVH")
    first = sorted(capture.glob("seq_*.npz"))[0]
    sequence_to_bvh(first, out / f"{first.stem}.bvh")

    print(f"4/{steps} capture report")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = capture_report.main([str(capture), "--json", str(out / "report.json")])
    (out / "report.txt").write_text(buf.getvalue())
    print(buf.getvalue())
    if not args.no_bake:
        print(f"5/{steps} baking the demo in Blender (bpy): chair, body, contacts, {args.bake_seconds:g} s bake, "
              "Cycles preview")
        print_bake(bake_in_blender(out, **bake_args))
    print(f"done: pictures, BVH and report in {out}/" + ("" if args.no_bake else
                                                          f"; the baked scene is {out}/couch_demo.blend"))
    return code


if __name__ == "__main__":
    sys.exit(main())
