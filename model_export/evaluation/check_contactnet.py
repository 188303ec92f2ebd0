"""Held-out check of ContactNet: do sampled contacts on unseen chairs lie on the parts people touch?

    python -m model_export.evaluation.check_contactnet [--model couch_addon/weights/couch_models.npz] [--samples 10]

For each seat of each held-out catalogue chair, draws samples with the numpy runtime (the same code
the add-on runs) and measures each sampled palm position's distance to the chair surface, the part
it lands on (nearest box), whether each hand lands on its own side of the sitter and how often a
sample lies more than 1 cm inside the chair. Prints the figures, writes them as JSON with --json,
and exits 1 when the median distance is 2 cm or more or fewer than 90 % of the samples land on a
seat or an armrest.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from couch_addon.core import metrics
from couch_addon.core.mesh_field import MeshField
from couch_addon.core.nets import load_models
from couch_addon.core.procedural_chairs import PART_LABELS, Chair, catalogue
from couch_addon.core.rollout import sample_contacts

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "couch_addon" / "weights" / "couch_models.npz"
TOUCHED_PARTS = ("seat", "armrest_left", "armrest_right")


def nearest_part(chair: Chair, points: np.ndarray) -> list[str]:
    """The part label of the box nearest to each point."""
    d = np.stack([chair.sdf(points, parts=(p,)) for p in PART_LABELS], -1)
    return [PART_LABELS[i] for i in np.argmin(np.abs(d), -1)]


def check(model_path: str | Path, samples: int = 10, seed: int = 0) -> dict[str, float]:
    models = load_models(model_path)
    if models.contactnet is None:
        raise SystemExit(f"{model_path} holds no ContactNet")
    dists, parts, spreads, own_side, inside = [], [], [], [], []
    for c, chair in enumerate(catalogue("heldout")):
        v, f, _ = chair.mesh()
        field = MeshField(v, f)
        seat_y = float(chair.seat_extent()[:, 1].mean())
        for k, spot_x in enumerate(chair.sit_spots_x()):
            pts = sample_contacts(models, field, np.zeros(4), samples, seed=seed + 100 * c + k,
                                  seat=np.array([spot_x, seat_y, chair.seat_top]))
            use = ~np.isnan(pts[..., 0])
            p = pts[use]
            if len(p):
                sd = field.signed_distance(p)
                dists.append(np.abs(sd))
                inside.append(sd < -0.01)
                parts += nearest_part(chair, p)
            for hand, sign in ((0, 1.0), (1, -1.0)):   # the sitter's left is +x in the chair frame
                own_side += list(sign * (pts[use[:, hand], hand, 0] - spot_x) > 0)
            both = pts[use.all(1)]
            if len(both) > 1:  # APD of the samples (cm), as in the paper's diversity figure
                spreads.append(metrics.mean_pairwise_distance(both.reshape(len(both), -1)) * 100)
    dist = np.concatenate(dists) * 100 if dists else np.array([np.nan])
    return {
        "chairs": len(catalogue("heldout")), "samples_per_chair": samples, "hands_sampled": int(len(dist)),
        "median_surface_distance_cm": float(np.median(dist)), "p90_surface_distance_cm": float(np.percentile(dist, 90)),
        "on_touched_parts_percent": 100.0 * float(np.mean([p in TOUCHED_PARTS for p in parts])) if parts else 0.0,
        "sample_apd_cm": float(np.mean(spreads)) if spreads else float("nan"),
        "own_side_percent": 100.0 * float(np.mean(own_side)) if own_side else float("nan"),
        "inside_chair_percent": 100.0 * float(np.mean(np.concatenate(inside))) if inside else float("nan"),
        "parts": {k: parts.count(k) for k in PART_LABELS},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.evaluation.check_contactnet",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(DEFAULT_MODEL))
    ap.add_argument("--samples", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    figures = check(args.model, args.samples, args.seed)
    for k, v in figures.items():
        print(f"{k}: {v}")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1))
    ok = figures["median_surface_distance_cm"] < 2.0 and figures["on_touched_parts_percent"] >= 90.0
    print("ContactNet held-out check:", "ok" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
