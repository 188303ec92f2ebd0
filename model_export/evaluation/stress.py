"""Roll out many random scenes and count crashes and non-finite frames (issue 4's robustness check).

    python -m model_export.evaluation.stress --scenes 1000 [--seconds 16]

Random chairs from both catalogues at random world poses, random body heights, starts 1.5-4 m
away at any angle and heading, contacts sampled by ContactNet (or none), stand-up on or off,
contact lock on or off. Prints `scenes`, `failed`, `nonfinite`, `frames_per_second` lines and
exits 1 if any scene failed.
"""

from __future__ import annotations

import argparse
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from couch_addon.core.mesh_field import MeshField
from couch_addon.core.nets import Models, load_models
from couch_addon.core.procedural_chairs import catalogue, chair_to_world
from couch_addon.core.rollout import make_scene, sample_contacts, synthesize
from couch_addon.core.skeleton import PELVIS_SEAT_CLEARANCE_FRACTION, make_body

SHIPPED = Path(__file__).resolve().parents[2] / "couch_addon" / "weights" / "couch_models.npz"


def random_scene(models: Models, rng: np.random.Generator, fields: dict[str, tuple]) -> dict:
    chairs = catalogue("train") + catalogue("heldout")
    chair = chairs[int(rng.integers(len(chairs)))]
    if chair.chair_id not in fields:
        v, f, _ = chair.mesh()
        fields[chair.chair_id] = (chair, MeshField(v, f))
    field = fields[chair.chair_id][1]
    pose = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), 0.0, rng.uniform(-np.pi, np.pi)])
    body = make_body(float(rng.uniform(1.55, 1.95)), float(rng.uniform(0.9, 1.1)))
    spot = chair.sit_spots_x()[int(rng.integers(len(chair.sit_spots_x())))]
    goal = chair_to_world(np.array([[spot, 0.05, chair.seat_top + PELVIS_SEAT_CLEARANCE_FRACTION * body.height]]),
                          pose)[0]
    mode = rng.integers(3)
    contacts = None if mode == 0 else sample_contacts(models, field, pose, 1, int(rng.integers(1 << 30)))[0]
    ang, dist = rng.uniform(-np.pi, np.pi), rng.uniform(1.5, 4.0)
    lo, hi = chair.bounds()[:, :2]
    start_c = np.array([np.sin(ang), -np.cos(ang)]) * (dist + 0.5 * float(np.linalg.norm(hi - lo)))
    start = chair_to_world(np.array([[*start_c, 0.0]]), pose)[0, :2]
    return {"scene": make_scene(field, pose, goal, contacts, chair.bounds()), "body": body, "start": start,
            "yaw": float(rng.uniform(-np.pi, np.pi)), "stand_up": bool(rng.integers(2)),
            "lock": bool(rng.integers(2)), "chair": chair.chair_id}


def stress(scenes: int, seconds: float, seed: int = 0, model: Path = SHIPPED) -> dict[str, float]:
    models = load_models(model)
    rng = np.random.default_rng(seed)
    fields: dict[str, tuple] = {}
    failed = nonfinite = frames = 0
    t0 = time.time()
    for k in range(scenes):
        sc = random_scene(models, rng, fields)
        try:
            m = synthesize(models, sc["body"], sc["scene"], sc["start"], sc["yaw"], seconds=seconds,
                           stand_up=sc["stand_up"], contact_lock=sc["lock"])
        except Exception:  # noqa: BLE001 - counting every crash is the point
            failed += 1
            print(f"scene {k} ({sc['chair']}) failed:\n{traceback.format_exc()}", file=sys.stderr)
            continue
        frames += m.frames
        if not (np.isfinite(m.joints).all() and np.isfinite(m.local_rot).all()):
            nonfinite += 1
            print(f"scene {k} ({sc['chair']}): non-finite frames", file=sys.stderr)
        if (k + 1) % 50 == 0:
            print(f"  {k + 1}/{scenes} scenes, {failed} failed, {nonfinite} non-finite", flush=True)
    return {"scenes": scenes, "failed": failed, "nonfinite": nonfinite,
            "frames_per_second": round(frames / max(time.time() - t0, 1e-9), 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.evaluation.stress", description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=1000)
    ap.add_argument("--seconds", type=float, default=16.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--model", default=str(SHIPPED))
    args = ap.parse_args(argv)
    res = stress(args.scenes, args.seconds, args.seed, Path(args.model))
    for k, v in res.items():
        print(f"{k}: {v}")
    return 0 if res["failed"] == 0 and res["nonfinite"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
