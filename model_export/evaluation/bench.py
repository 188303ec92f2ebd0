"""Run-time speed of the add-on's synthesis on one core: the rollout, the networks, the Blender bake.

    python -m model_export.evaluation.bench [--model couch_addon/weights/couch_models.npz] [--chair heldout_003]
                                 [--seconds 16] [--repeats 3] [--blender]

Prints ``name: value`` lines:

- ``rollout_fps``: frames per second of `rollout.synthesize` (sensors, PoseNet and ControlNet every
  frame, contact lock off) for a `--seconds` clip on a held-out chair with ContactNet contacts,
  after a warm-up; best of `--repeats`. Also ``rollout_16s_seconds`` (the clip's wall time) and
  ``field_build_seconds`` (the chair's MeshField, once per chair).
- ``variants8_seconds``: 8 variants (ContactNet samples 0-7, starts 0.25 m apart) of a 16 s clip in
  one batched rollout (`batched_rollout.synthesize_variants`, contact lock off), best of
  `--repeats`, beside ``single16_seconds``, one such clip alone, from the same run; their ratio is
  ``variants8_ratio`` (sequential takes would be 8). ``rollout_to_nets`` is the rollout's speed over
  the networks' (nets_fps's loop): the median, over `4 * --repeats - 1` pairs, of the networks' time
  for the clip's frame count divided by the rollout's, each pair timed back to back so that both
  halves see the same load (the best rollout_fps over the best nets_fps, timed seconds apart, moved
  0.61-0.74 between three runs on a shared machine). The rollout runs PoseNet's sensor encoders
  once per distinct root and yaw, outside the per-frame call that nets_fps times, so this can
  approach or pass 1 without the rollout cheating on math.
- ``chair_100k_ready_seconds`` (and ``_cpu_seconds``): Estimate chair and the chair's field for a
  catalogue chair subdivided to 147k triangles (`bench_dense_chair`).
- ``nets_fps``: one PoseNet call plus one ControlNet step, batch 1 (`model_export.evaluation.bench_nets`),
  with ``posenet_fps`` and ``controlnet_fps``.
- with ``--blender``: ``bake_16s_seconds``, the wall time from contacts to keys inside the bpy
  module (Sample contacts, then Bake: chair estimate, rollout, keying the action), through the
  operators `bpy.ops.couch.sample_contacts` and `bpy.ops.couch.bake` when the add-on registers,
  else the same steps called directly (`sample_contacts`, `synthesize`, `bake.bake_action`); warm
  (the model file and the chair's field cached by a first bake), best of `--repeats`. Beside it
  ``bake_16s_cold_seconds``: the same Sample contacts and Bake as the first thing a fresh bpy
  process does after setting the scene up (the add-on registered, the demo chair estimated, a
  start and a body added: nothing has loaded the model file or built the chair's field yet), so
  model load, field build and first-call costs are in it (run by ``--cold-child`` in a child
  process; on the direct path, the first of the direct bakes). ``bake_path`` says which path ran.
- ``*_cpu_seconds`` and ``variants8_ratio_cpu``: the same runs' CPU time (`time.process_time`) of
  this process (for the cold bake, of the child): on a machine shared with other jobs the wall time
  also holds the time the process waited for a core, the CPU time does not.

One thread: OMP/OpenBLAS/MKL are limited to one thread through their environment variables,
set here before numpy is imported (so run this as its own process, as above).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
             "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported: BLAS reads these once

import argparse  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from couch_addon.core.batched_rollout import synthesize_variants  # noqa: E402
from couch_addon.core.mesh_field import MeshField  # noqa: E402
from couch_addon.core.nets import Models, load_models  # noqa: E402
from couch_addon.core.procedural_chairs import Chair, chair_by_id, chair_to_world  # noqa: E402
from couch_addon.core.rollout import make_scene, sample_contacts, synthesize  # noqa: E402
from couch_addon.core.skeleton import PELVIS_SEAT_CLEARANCE_FRACTION, make_body  # noqa: E402
from model_export.evaluation import bench_nets  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_MODEL = ROOT / "couch_addon" / "weights" / "couch_models.npz"
DEFAULT_CHAIR = "heldout_003"
POSE = np.array([0.0, 0.0, 0.0, 0.0])
START, START_YAW = np.array([0.5, -3.0]), np.pi     # 3 m in front of the chair, facing it
BODY_HEIGHT = 1.75


def _seat_goal(chair: Chair, height: float) -> np.ndarray:
    """The seated pelvis target in the world: 5 cm behind the seat centre (as the rollout tests)."""
    local = np.array([[0.0, 0.05, chair.seat_top + PELVIS_SEAT_CLEARANCE_FRACTION * height]])
    return chair_to_world(local, POSE)[0]


def bench_rollout(models: Models, chair: Chair, seconds: float, repeats: int) -> dict[str, float]:
    """rollout_fps and friends for one held-out chair (see the module docstring)."""
    v, f, _ = chair.mesh()
    t0 = time.perf_counter()
    field = MeshField(v, f)
    build = time.perf_counter() - t0
    body = make_body(BODY_HEIGHT)
    contacts = sample_contacts(models, field, POSE, n=1, seed=0)[0]
    scene = make_scene(field, POSE, _seat_goal(chair, body.height), contacts)
    synthesize(models, body, scene, START, START_YAW, seconds=2.0, contact_lock=False)  # warm-up
    nets_frame = bench_nets.frame_steps(models)[0]
    best, frames, ratios = float("inf"), 0, []
    for _ in range(4 * max(1, repeats) - 1):
        # Each rollout is followed at once by the networks alone for as many frames: a pair sees the
        # same load, so the pairs' ratios hold still on a machine shared with other jobs.
        t0 = time.perf_counter()
        motion = synthesize(models, body, scene, START, START_YAW, seconds=seconds, contact_lock=False)
        took = time.perf_counter() - t0
        frames = motion.frames
        t0 = time.perf_counter()
        for _ in range(frames):
            nets_frame()
        ratios.append((time.perf_counter() - t0) / took)
        best = min(best, took)
    result = {"rollout_fps": frames / best, "rollout_16s_seconds": best * 16.0 / seconds,
              "field_build_seconds": build, "rollout_to_nets": float(np.median(ratios))}
    return result | bench_variants(models, body, field, chair, repeats)


def bench_variants(models: Models, body: object, field: MeshField, chair: Chair, repeats: int, n: int = 8,
                   seconds: float = 16.0) -> dict[str, float]:
    """variants8_seconds and single16_seconds (see the module docstring), timed back to back."""
    contacts = sample_contacts(models, field, POSE, n=n, seed=0)
    goal = _seat_goal(chair, body.height)
    scenes = [make_scene(field, POSE, goal, c) for c in contacts]
    starts = START[None] + np.array([[0.25 * (k - n / 2), 0.0] for k in range(n)])
    single = variants = single_cpu = variants_cpu = float("inf")
    for _ in range(max(1, repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        synthesize(models, body, scenes[0], starts[0], START_YAW, seconds=seconds, contact_lock=False)
        single, single_cpu = min(single, time.perf_counter() - t0), min(single_cpu, time.process_time() - c0)
        t0, c0 = time.perf_counter(), time.process_time()
        synthesize_variants(models, body, scenes, starts, START_YAW, seconds=seconds, contact_lock=False)
        variants, variants_cpu = min(variants, time.perf_counter() - t0), min(variants_cpu, time.process_time() - c0)
    return {f"variants{n}_seconds": variants, "single16_seconds": single, f"variants{n}_ratio": variants / single,
            f"variants{n}_cpu_seconds": variants_cpu, "single16_cpu_seconds": single_cpu,
            f"variants{n}_ratio_cpu": variants_cpu / single_cpu}


def bench_dense_chair(repeats: int) -> dict[str, float]:
    """chair_100k_* (issue 13's "a 100k-triangle chair ready in 3 s"): a catalogue chair subdivided to
    over 100,000 triangles, Estimate chair plus its MeshField (clustered, then the grid), wall and
    CPU seconds (the grid build shares its batches between threads), best of `repeats`."""
    import trimesh

    from couch_addon.core.chair import chair_field, estimate_chair

    v, f, _ = chair_by_id("heldout_004").mesh()
    mesh = trimesh.Trimesh(v, f, process=False)
    while len(mesh.faces) < 100_000:
        mesh = mesh.subdivide()
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    best = (float("inf"), float("inf"))
    for _ in range(max(1, repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        chair_field(estimate_chair(v, f))
        best = min(best, (time.perf_counter() - t0, time.process_time() - c0))
    return {"chair_100k_ready_seconds": best[0], "chair_100k_ready_cpu_seconds": best[1],
            "chair_100k_triangles": float(len(f))}


# ---------------------------------------------------------------- inside Blender

def _operators_ready() -> bool:
    import bpy

    return hasattr(bpy.types.Scene, "couch") and hasattr(bpy.types, "COUCH_OT_bake")


def bench_blender(chair_id: str, seconds: float, repeats: int, model: Path) -> dict[str, float | str]:
    """bake_16s_seconds (warm, best of `repeats`) in the bpy module."""
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="couch_bench_blender_"))
    import bpy

    from couch_addon.blender.demo_scene import build_demo_scene, ensure_registered

    try:
        ensure_registered()
    except Exception as exc:  # noqa: BLE001 - the direct path still measures the same work
        print(f"(add-on not registered: {exc}; timing the direct calls)")
    if _operators_ready() and model == DEFAULT_MODEL:
        build_demo_scene(chair_id=chair_id)
        s = bpy.context.scene.couch
        s.seconds = seconds

        def run() -> None:
            s.contact_sample = 0
            if bpy.ops.couch.sample_contacts() != {"FINISHED"} or bpy.ops.couch.bake() != {"FINISHED"}:
                raise RuntimeError("bpy.ops.couch.sample_contacts / bake did not finish (see the report above)")
        path = "operators"
    else:
        from couch_addon.blender.bake import bake_action
        from couch_addon.blender.rig import create_smpl_armature

        bpy.ops.wm.read_homefile(use_empty=True)
        chair = chair_by_id(chair_id)
        body = make_body(BODY_HEIGHT)
        arm = create_smpl_armature(body)
        models = load_models(model)
        v, f, _ = chair.mesh()
        cache: dict[str, MeshField] = {}

        def run() -> None:
            field = cache.get("field") or cache.setdefault("field", MeshField(v, f))
            contacts = sample_contacts(models, field, POSE, n=1, seed=0)[0]
            scene = make_scene(field, POSE, _seat_goal(chair, body.height), contacts)
            motion = synthesize(models, body, scene, START, START_YAW, seconds=seconds)
            bake_action(arm, motion.local_rot, motion.pelvis)
        path = "direct"
    times = []
    for _ in range(max(1, repeats) + 1):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    scale = 16.0 / seconds
    out: dict[str, float | str] = {"bake_16s_seconds": min(times[1:]) * scale, "bake_path": path}
    # Cold: a fresh process through the operators; on the direct path, this process's first bake.
    if path == "operators":
        out["bake_16s_cold_seconds"], out["bake_16s_cold_cpu_seconds"] = bench_blender_cold(chair_id, seconds)
    else:
        out["bake_16s_cold_seconds"] = times[0] * scale
    return out


COLD_PREFIX = "cold_bake_seconds: "


def cold_child(chair_id: str, seconds: float) -> None:
    """In a fresh process: set the demo scene up without touching the networks or the field, then
    print the wall time of Sample contacts + Bake (what a user's first bake of a session costs)."""
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="couch_bench_cold_"))
    import bpy

    from couch_addon.blender.demo_scene import build_demo_scene

    build_demo_scene(chair_id=chair_id, contacts=False)
    s = bpy.context.scene.couch
    s.seconds, s.contact_sample = seconds, 0
    t0, c0 = time.perf_counter(), time.process_time()
    if bpy.ops.couch.sample_contacts() != {"FINISHED"} or bpy.ops.couch.bake() != {"FINISHED"}:
        raise RuntimeError("bpy.ops.couch.sample_contacts / bake did not finish (see the report above)")
    print(f"{COLD_PREFIX}{time.perf_counter() - t0:.6f} {time.process_time() - c0:.6f}", flush=True)


def bench_blender_cold(chair_id: str, seconds: float) -> tuple[float, float]:
    """bake_16s_cold_seconds and its CPU time: `cold_child` in a fresh interpreter (one thread, as this one)."""
    cmd = [sys.executable, "-m", "model_export.evaluation.bench", "--cold-child", "--chair", chair_id,
           "--seconds", str(seconds)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False, cwd=ROOT, env=dict(os.environ))
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith(COLD_PREFIX)]
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"the cold bake child failed ({done.returncode}): {done.stderr[-2000:]}")
    wall, cpu = (float(v) for v in lines[-1][len(COLD_PREFIX):].split())
    return wall * 16.0 / seconds, cpu * 16.0 / seconds


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m model_export.evaluation.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--chair", default=DEFAULT_CHAIR, help="a held-out catalogue chair id")
    ap.add_argument("--seconds", type=float, default=16.0, help="clip length (timings are scaled to 16 s)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=2000, help="network steps per nets_fps loop")
    ap.add_argument("--blender", action="store_true", help="also time the bake inside the bpy module")
    ap.add_argument("--cold-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if not args.chair.startswith("heldout_"):
        ap.error("--chair must be a held-out chair (heldout_000 .. heldout_009)")
    if args.cold_child:
        cold_child(args.chair, args.seconds)
        return
    models = load_models(args.model)
    result: dict[str, float | str] = {}
    result.update(bench_rollout(models, chair_by_id(args.chair), args.seconds, args.repeats))
    result.update(bench_nets.bench(models, args.frames))
    result.update(bench_dense_chair(args.repeats))
    if args.blender:
        result.update(bench_blender(args.chair, args.seconds, args.repeats, args.model))
    for name, value in result.items():
        if isinstance(value, str):
            print(f"{name}: {value}")
        elif name.endswith("_fps"):
            print(f"{name}: {value:.0f}")
        else:
            print(f"{name}: {value:.3f}")


if __name__ == "__main__":
    main()
