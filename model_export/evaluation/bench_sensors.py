"""Benchmark of the scene sensors: MeshField build time per chair and I + E per frame at batch 1.

    python -m model_export.evaluation.bench_sensors [--chairs 50] [--frames 2000]

Runs on one thread (the BLAS thread count is pinned before numpy loads) because the add-on's
rollout is single-threaded. Prints `sensor_build_s` (mean over the chairs, plus the max) and
`sensors_per_s` (frames per second computing both sensors for one frame, roots drawn around the
chair where the rollout spends its time).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402

from couch_addon.core import mesh_field, sensors  # noqa: E402
from couch_addon.core.procedural_chairs import catalogue, chair_to_world  # noqa: E402


def _seconds_per_frame(fn: Callable[[int], object], frames: int, repeats: int = 5) -> float:
    """Best-of-repeats seconds per call of fn(k), k = 0..frames-1 (the best run is the least disturbed
    one on a shared machine)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(frames):
            fn(k)
        best = min(best, (time.perf_counter() - t0) / frames)
    return best


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chairs", type=int, default=50, help="catalogue chairs to build (train, then heldout)")
    ap.add_argument("--frames", type=int, default=1000, help="frames per timing repeat")
    args = ap.parse_args(argv)

    chairs = (catalogue("train") + catalogue("heldout"))[:args.chairs]
    builds, fields = [], []
    for chair in chairs:
        v, f, _ = chair.mesh()
        t0 = time.perf_counter()
        fields.append(mesh_field.MeshField(v, f))
        builds.append(time.perf_counter() - t0)

    rng = np.random.default_rng(0)
    pose = np.array([0.4, -0.3, 0.0, 0.6])
    per_frame, cuboid, cylinder = [], [], []
    for chair, field in list(zip(chairs, fields, strict=True))[:: max(1, len(chairs) // 8)]:
        box = chair.bounds()
        # Roots within 1.5 m of the seat, all headings: the cylinder overlaps the chair.
        roots = chair_to_world(np.c_[rng.uniform(-1.5, 1.5, (args.frames, 2)), np.zeros(args.frames)], pose)
        yaws = rng.uniform(-np.pi, np.pi, args.frames)

        def cub(k: int, f: mesh_field.MeshField = field, b: np.ndarray = box, r: np.ndarray = roots,
                y: np.ndarray = yaws) -> np.ndarray:
            return sensors.chair_cuboid_sensor(f, pose, b, r[k], y[k])

        def cyl(k: int, f: mesh_field.MeshField = field, r: np.ndarray = roots,
                y: np.ndarray = yaws) -> np.ndarray:
            return sensors.ego_cylinder_sensor(f, pose, r[k], y[k])

        per_frame.append(_seconds_per_frame(lambda k, c=cub, e=cyl: (c(k), e(k)), args.frames))
        cuboid.append(_seconds_per_frame(cub, args.frames))
        cylinder.append(_seconds_per_frame(cyl, args.frames))

    print(f"sensor_build_s: {np.mean(builds):.3f}")
    print(f"sensor_build_max_s: {np.max(builds):.3f}  (over {len(builds)} chairs, grid spacing "
          f"{mesh_field.GRID_SPACING} m, pad {mesh_field.GRID_PAD} m)")
    print(f"sensors_per_s: {1.0 / np.mean(per_frame):.0f}")
    print(f"cuboid_us: {1e6 * np.mean(cuboid):.1f}")
    print(f"cylinder_us: {1e6 * np.mean(cylinder):.1f}")


if __name__ == "__main__":
    main()
