"""How long the Workbench playblast of a baked take takes in the bpy module.

    python -m model_export.evaluation.bench_playblast [--seconds 16] [--out DIR] [--resolution 480 360]

Builds the demo scene (`couch_addon.blender.demo_scene.build_demo_scene`: a held-out armchair, the
add-on's body with its mannequin mesh, ContactNet contacts), bakes `--seconds` of motion at 30 fps
and times `bpy.ops.couch.playblast` to an MP4 (a PNG sequence where this bpy has no FFmpeg) at
`--resolution`. Prints ``name: value`` lines: ``frames``, ``playblast_seconds``,
``seconds_per_frame``, ``extrapolated_480_frames_seconds`` and ``output``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=16.0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--resolution", type=int, nargs=2, default=(480, 360))
    args = ap.parse_args(argv)

    import bpy

    from couch_addon.blender.demo_scene import build_demo_scene
    from couch_addon.blender.preview import ffmpeg_available

    out = args.out or Path(tempfile.mkdtemp(prefix="couch_playblast_"))
    out.mkdir(parents=True, exist_ok=True)
    build_demo_scene()
    s = bpy.context.scene.couch
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 30, 1.0
    s.seconds = float(args.seconds)
    assert bpy.ops.couch.bake() == {"FINISHED"}
    action = s.armature.animation_data.action
    scene.frame_start, scene.frame_end = (int(round(f)) for f in action.frame_range)
    frames = scene.frame_end - scene.frame_start + 1
    s.playblast_path = str(out / ("playblast.mp4" if ffmpeg_available() else "playblast_"))
    s.preview_resolution = tuple(args.resolution)
    t0 = time.perf_counter()
    assert bpy.ops.couch.playblast() == {"FINISHED"}
    seconds = time.perf_counter() - t0
    print(f"frames: {frames}")
    print(f"playblast_seconds: {seconds:.2f}")
    print(f"seconds_per_frame: {seconds / frames:.4f}")
    print(f"extrapolated_480_frames_seconds: {seconds / frames * 480:.1f}")
    print(f"output: {s.playblast_path}")


if __name__ == "__main__":
    main()
