"""Train ContactNet, ControlNet and PoseNet on a capture folder and export them to one model file.

    python -m model_export.training.train all --capture data/capture --out runs/main
    python -m model_export.training.train posenet --capture data/capture --out runs/main --epochs 20
    torchrun --nproc_per_node 4 -m model_export.training.train posenet --capture ... --out ...

The features are built once into ``OUT/features.npz`` (reused by later runs), every network writes
a resumable checkpoint and a loss-curve PNG into OUT, and ``OUT/couch_models.npz`` is (re)exported
from the best checkpoints after each network finishes. ``--ship`` also copies it to
``couch_addon/weights/``. ``--tiny`` trains small networks for a few epochs (tests, smoke runs).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from couch_addon.core import features as F
from model_export.training.contactnet import ContactNetLoss
from model_export.training.controlnet import ControlNetLoss
from model_export.training.dataset import build, contactnet_samples, new_chair_contactnet_samples
from model_export.training.export import export_models, load_networks, make_model
from model_export.training.posenet import posenet_loss
from model_export.training.trainer import fit

NETWORKS = ("contactnet", "controlnet", "posenet")
SHIPPED = Path(__file__).resolve().parents[2] / "couch_addon" / "weights" / "couch_models.npz"
# Epochs and batch sizes of the shipped models (sized to train in under an hour on 2 CPU cores).
DEFAULTS: dict[str, dict[str, Any]] = {
    "posenet": {"epochs": 30, "batch_size": 512, "lr": 1e-3, "weight_decay": 1e-4},
    "controlnet": {"epochs": 30, "batch_size": 32, "lr": 2e-3, "weight_decay": 1e-4},
    "contactnet": {"epochs": 310, "batch_size": 64, "lr": 1e-3, "weight_decay": 1e-4},
}
TINY: dict[str, dict[str, Any]] = {
    "posenet": {"epochs": 3, "batch_size": 64, "lr": 1e-3, "weight_decay": 1e-4},
    "controlnet": {"epochs": 3, "batch_size": 8, "lr": 3e-3, "weight_decay": 1e-4},
    "contactnet": {"epochs": 20, "batch_size": 16, "lr": 3e-3, "weight_decay": 1e-4},
}


def norm_stats(x: np.ndarray, axis: tuple[int, ...] = (0,), floor: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature mean and std over samples; near-constant features get std 1 (left as they are)."""
    x64 = x.astype(np.float64)
    mean = x64.mean(axis)
    std = x64.std(axis)
    std = np.where(std < floor, 1.0, std)
    return mean.astype(np.float32), std.astype(np.float32)


def mix_in(data: dict[str, np.ndarray], extra: dict[str, np.ndarray], weight: float, seed: int = 0,
           ) -> dict[str, np.ndarray]:
    """Add another capture's training samples (real takes) with a weight: each sample appears
    `weight` times on average (whole repeats plus a seeded random share). Validation stays as is."""
    out = dict(data)
    for key, arr in extra.items():
        if not key.startswith("train_") or key not in data:
            continue
        reps = int(np.floor(weight))
        parts = [arr] * reps
        frac = weight - reps
        if frac > 0 and len(arr):
            # Seeded by the sample count, so arrays of one dataset (same count) keep the same samples.
            keep = np.random.default_rng([seed, len(arr)]).random(len(arr)) < frac
            parts.append(arr[keep])
        if parts:
            out[key] = np.concatenate([data[key], *parts])
    return out


def load_features(capture: str | Path, out: Path, stride: int, limit: int | None = None,
                  name: str = "features") -> dict[str, np.ndarray]:
    path = out / f"{name}.npz"
    if path.exists():
        with np.load(path) as data:
            return {k: data[k] for k in data.files}
    arrays = build(capture, stride=stride, limit=limit)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / f"{name}.tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return arrays


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a))


def prepare(net: str, data: dict[str, np.ndarray], contact_shift: float = 0.0, palm_noise: float = 0.0
            ) -> tuple[dict, dict, dict[str, np.ndarray], Any]:
    """Normalised train/val tensors, the norm stats to export, and the loss for one network."""
    if net == "posenet":
        xm, xs = norm_stats(data["train_posenet_x"])
        ym, ys = norm_stats(data["train_posenet_y"])
        sets = [{"x": _t((data[f"{s}_posenet_x"] - xm) / xs), "y": _t((data[f"{s}_posenet_y"] - ym) / ys)}
                for s in ("train", "val")]
        return sets[0], sets[1], {"posenet/x_mean": xm, "posenet/x_std": xs, "posenet/y_mean": ym,
                                  "posenet/y_std": ys}, posenet_loss
    if net == "controlnet":
        xm, xs = norm_stats(data["train_controlnet_x"], (0, 1))
        ym, ys = norm_stats(data["train_controlnet_y"], (0, 1))
        sets = [{"x": _t((data[f"{s}_controlnet_x"] - xm) / xs), "y": _t((data[f"{s}_controlnet_y"] - ym) / ys),
                 "mask": _t(data[f"{s}_controlnet_mask"].astype(np.float32))} for s in ("train", "val")]
        loss = ControlNetLoss(x_mean=_t(xm), x_std=_t(xs), y_mean=_t(ym), y_std=_t(ys), contact_shift=contact_shift,
                              palm_noise=palm_noise)
        return sets[0], sets[1], {"controlnet/x_mean": xm, "controlnet/x_std": xs, "controlnet/y_mean": ym,
                                  "controlnet/y_std": ys}, loss
    if net == "contactnet":
        cm, cs = norm_stats(data["train_contactnet_condition"])
        contacts = data["train_contactnet_contacts"]
        present = np.repeat(contacts[:, 6:], 3, axis=1) > 0.5
        coords = np.where(present, contacts[:, :6], np.nan)
        ym = np.nanmean(coords, 0).astype(np.float32)
        ys = np.maximum(np.nanstd(coords, 0), 1e-3).astype(np.float32)

        def norm(s: str) -> dict[str, torch.Tensor]:
            c = data[f"{s}_contactnet_contacts"].copy()
            c[:, :6] = (c[:, :6] - ym) / ys * np.repeat(c[:, 6:], 3, axis=1)
            return {"condition": _t((data[f"{s}_contactnet_condition"] - cm) / cs), "contacts": _t(c)}

        return norm("train"), norm("val"), {"contactnet/x_mean": cm, "contactnet/x_std": cs,
                                            "contactnet/y_mean": ym, "contactnet/y_std": ys}, ContactNetLoss()
    raise ValueError(f"unknown network {net!r}; expected one of {NETWORKS} or 'all'")


def noisy_j_loss(sigma: float) -> Any:
    """PoseNet's loss with Gaussian noise (in normalised units) on the J input while training: a
    cheap stand-in for scheduled sampling, so the network learns to correct a drifting pose."""
    j = F.POSENET_INPUT.slice("J")

    def loss(model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        x = batch["x"]
        if model.training:
            x = x.clone()
            x[:, j] += sigma * torch.randn_like(x[:, j])
        return posenet_loss(model, {"x": x, "y": batch["y"]})

    return loss


def contactnet_new_chairs(out: Path, count: int, seed: int, progress: bool = True) -> dict[str, np.ndarray]:
    """ContactNet rows from `count` new chairs, cached in OUT (a resumed run reads them back)."""
    path = out / f"contactnet_new_chairs_{count}_{seed}.npz"
    if path.exists():
        with np.load(path) as f:
            return {k: f[k] for k in f.files}
    out.mkdir(parents=True, exist_ok=True)
    rows = new_chair_contactnet_samples(count, seed, progress=progress)
    np.savez(path, **rows)
    return rows


def train_one(net: str, data: dict[str, np.ndarray], out: Path, *, tiny: bool, seed: int,
              overrides: dict[str, Any], progress: bool = True, init: Path | None = None,
              j_noise: float = 0.0, contact_shift: float = 0.0, palm_noise: float = 0.0) -> dict[str, Any]:
    """Train one network (resuming its checkpoint if there is one; `init` starts from another run's
    final weights, e.g. to fine-tune); returns a summary."""
    on = net == "controlnet"
    train, val, norm, loss = prepare(net, data, contact_shift if on else 0.0, palm_noise if on else 0.0)
    if j_noise > 0:
        if net != "posenet":
            raise ValueError("--j-noise applies to PoseNet only")
        loss = noisy_j_loss(j_noise)
    model = make_model(net, tiny)
    if init is not None and init.suffix == ".npz":        # an exported model file (e.g. the shipped one)
        model.load_state_dict(load_networks(init, tiny)[0][net].state_dict())
    elif init is not None:
        model.load_state_dict(torch.load(init, map_location="cpu", weights_only=False)["model"])
    settings = {**(TINY if tiny else DEFAULTS)[net], **{k: v for k, v in overrides.items() if v is not None}}
    t0 = time.time()
    history = fit(model, loss, train, val, seed=seed, out_dir=out, name=net, progress=progress,
                  sequence_batches=net == "controlnet", plot=True, **settings)
    best = torch.load(out / f"{net}.best.pt", map_location="cpu", weights_only=True)
    model.load_state_dict(best if isinstance(best, dict) and "model" not in best else best["model"])
    model.eval()
    summary = {"network": net, "seconds": round(time.time() - t0, 1), "epochs": settings["epochs"],
               "train_samples": int(next(iter(train.values())).shape[0]),
               "val_samples": int(next(iter(val.values())).shape[0]),
               "first_val_loss": history["val_loss"][0], "best_val_loss": min(history["val_loss"]),
               "last_val_loss": history["val_loss"][-1]}
    torch.save({"model": model.state_dict(), "config": model.config}, out / f"{net}.final.pt")
    np.savez(out / f"{net}.norm.npz", **{k.split("/")[1]: v for k, v in norm.items()})
    (out / f"{net}.summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def to_baseline(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The NSM+Control baseline's features: the same PoseNet samples with C replaced by the contacts
    seen directly (`features.baseline_control_from_control`); done in place."""
    c = F.POSENET_INPUT.slice("C")
    for s in ("train", "val"):
        x = data[f"{s}_posenet_x"]
        for a in range(0, len(x), 65536):
            x[a:a + 65536, c] = F.baseline_control_from_control(x[a:a + 65536, c]).astype(x.dtype)
    return data


def export_run(out: Path, tiny: bool, float16: bool = False, control: str = "couch") -> Path | None:
    """Export every network that has finished training in `out` to OUT/couch_models.npz."""
    models: dict[str, torch.nn.Module | None] = {}
    norm: dict[str, np.ndarray] = {}
    for net in NETWORKS:
        final = out / f"{net}.final.pt"
        if not final.exists():
            models[net] = None
            continue
        saved = torch.load(final, map_location="cpu", weights_only=False)
        model = make_model(net, tiny)
        model.load_state_dict(saved["model"])
        models[net] = model.eval()
        with np.load(out / f"{net}.norm.npz") as stats:
            norm.update({f"{net}/{k}": stats[k] for k in stats.files})
    if not any(models.values()):
        return None
    summaries = {net: json.loads((out / f"{net}.summary.json").read_text())
                 for net in NETWORKS if (out / f"{net}.summary.json").exists()}
    return export_models(out / "couch_models.npz", models["posenet"], models["controlnet"], models["contactnet"],
                         norm, {"trained_on": str(out), "summaries": summaries, "tiny": tiny, "control": control},
                         float16=float16)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.training.train", description=__doc__.splitlines()[0])
    ap.add_argument("network", choices=[*NETWORKS, "all"])
    ap.add_argument("--capture", required=True, help="capture folder (model_export.data.synth output)")
    ap.add_argument("--out", required=True, help="run folder for features, checkpoints, curves, export")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stride", type=int, default=3, help="PoseNet uses every n-th frame")
    ap.add_argument("--limit", type=int, default=None, help="use only the first N sequences")
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--real", default=None, help="capture folder of imported real takes to mix in")
    ap.add_argument("--real-weight", type=float, default=1.0, help="how often each real sample is seen")
    ap.add_argument("--features", default=None, help="features.npz to reuse (default OUT/features.npz)")
    ap.add_argument("--control", choices=("couch", "baseline"), default="couch",
                    help="baseline: PoseNet sees the contacts directly, no ControlNet (NSM+Control)")
    ap.add_argument("--init", default=None,
                    help="start from this <net>.final.pt or model file (fine-tuning; one network)")
    ap.add_argument("--j-noise", type=float, default=0.0, help="PoseNet: noise on the J input while training")
    ap.add_argument("--new-chairs", type=int, default=0,
                    help="ContactNet: also learn from contacts on this many chairs the capture never used")
    ap.add_argument("--contact-shift", type=float, default=0.15,
                    help="ControlNet: move each window's contacts up to this many metres (0: off)")
    ap.add_argument("--palm-noise", type=float, default=0.0,
                    help="ControlNet: displace the palm in half the windows by up to this many metres (0: off)")
    ap.add_argument("--tiny", action="store_true", help="small networks, few epochs")
    ap.add_argument("--float16", action="store_true", help="store exported weights as float16")
    ap.add_argument("--ship", action="store_true", help=f"copy the export to {SHIPPED}")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out)
    nets = NETWORKS if args.network == "all" else (args.network,)
    data: dict[str, np.ndarray] = {}
    if args.init and len(nets) != 1:
        ap.error("--init fine-tunes one network: name it instead of `all`")
    if args.control == "baseline" and nets != ("posenet",):
        ap.error("--control baseline trains the baseline PoseNet only: use `train posenet --control baseline`")
    if set(nets) - {"contactnet"}:
        if args.features:
            with np.load(args.features) as f:
                data.update({k: f[k] for k in f.files if "posenet" in k or args.control == "couch"})
        else:
            data.update(load_features(args.capture, out, args.stride, args.limit))
    if args.control == "baseline":
        data = to_baseline(data)
    if "contactnet" in nets:
        data.update(contactnet_samples(args.capture))
        if args.new_chairs:
            extra = contactnet_new_chairs(out, args.new_chairs, args.seed, not args.no_progress)
            for k, v in extra.items():
                data[k] = np.concatenate([data[k], v])
    if args.real:
        real: dict[str, np.ndarray] = {}
        if set(nets) - {"contactnet"}:
            real.update(load_features(args.real, out, args.stride, name="features_real"))
        if "contactnet" in nets:
            real.update(contactnet_samples(args.real, mirror=False))
        data = mix_in(data, real, args.real_weight, args.seed)
    overrides = {"epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr}
    rank = int(os.environ.get("RANK", "0"))
    for net in nets:
        summary = train_one(net, data, out, tiny=args.tiny, seed=args.seed, overrides=overrides,
                            progress=not args.no_progress, init=Path(args.init) if args.init else None,
                            j_noise=args.j_noise, contact_shift=args.contact_shift,
                            palm_noise=args.palm_noise)
        if rank == 0:
            print(f"{net}: {summary['seconds']} s, val loss {summary['first_val_loss']:.4f} -> "
                  f"{summary['best_val_loss']:.4f} (best)")
            path = export_run(out, args.tiny, args.float16, args.control)
            print(f"exported {path} ({path.stat().st_size / 1e6:.1f} MB)" if path else "nothing exported")
    if args.ship and rank == 0:
        SHIPPED.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(out / "couch_models.npz", SHIPPED)
        print(f"shipped {SHIPPED}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
