"""Fine-tune PoseNet on its own rollouts (scheduled sampling, as SAMP trains over rollouts).

    python -m model_export.training.scheduled --capture data/capture --base runs/main --out runs/scheduled \\
        [--steps 12] [--epochs 3] [--sequences 200]

The rollout feeds PoseNet its own J back every frame (`core/rollout.py`) while the root, the goal,
the sensors and the control come from the track; teacher-forced training never showed the network
its own drift. Here each sample is a run of `--steps` consecutive frames (stride-1 features of the
first `--sequences` sequences): the first frame's input is the data's, every later frame's J is the
network's previous output (gradients flow through it), everything else the data's. Starts from
BASE/posenet.final.pt with BASE's normalisation, and exports OUT/couch_models.npz with BASE's
ControlNet and ContactNet, so it is a drop-in model file.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from couch_addon.core import features as F
from model_export.training.dataset import build
from model_export.training.export import export_models
from model_export.training.train import NETWORKS, make_model

J_IN, J_OUT = F.POSENET_INPUT.slice("J"), F.POSENET_OUTPUT.slice("J")


def window_starts(x: np.ndarray, y: np.ndarray, steps: int) -> np.ndarray:
    """Indices i where samples i .. i+steps-1 are consecutive frames of one sequence (sample k+1's
    J input is sample k's J target, which holds exactly inside a sequence)."""
    follows = np.all(np.abs(y[:-1, J_OUT] - x[1:, J_IN]) < 1e-4, axis=1)
    run = np.zeros(len(x), np.int64)
    for i in range(len(follows) - 1, -1, -1):
        run[i] = run[i + 1] + 1 if follows[i] else 0
    return np.flatnonzero(run >= steps - 1)


def rollout_loss(model: torch.nn.Module, xn: torch.Tensor, yn: torch.Tensor, starts: torch.Tensor, steps: int,
                 stats: dict[str, torch.Tensor]) -> torch.Tensor:
    """Mean MSE over `steps` frames with PoseNet's own J fed back (normalised units)."""
    x = xn[starts].clone()
    loss = torch.zeros(())
    for k in range(steps):
        pred = model(x)
        loss = loss + torch.nn.functional.mse_loss(pred, yn[starts + k])
        if k + 1 < steps:
            j = pred[:, J_OUT] * stats["y_std"][J_OUT] + stats["y_mean"][J_OUT]
            x = xn[starts + k + 1].clone()
            x[:, J_IN] = (j - stats["x_mean"][J_IN]) / stats["x_std"][J_IN]
    return loss / steps


def fine_tune(capture: Path, base: Path, out: Path, steps: int = 12, epochs: int = 3, sequences: int = 200,
              lr: float = 2e-4, batch: int = 128, seed: int = 0, tiny: bool = False, log=print) -> Path:
    torch.manual_seed(seed)
    out.mkdir(parents=True, exist_ok=True)
    norm: dict[str, np.ndarray] = {}
    for net in NETWORKS:
        with np.load(base / f"{net}.norm.npz") as st:
            norm.update({f"{net}/{k}": st[k] for k in st.files})
    data = build(capture, stride=1, limit=sequences, progress=False)
    x, y = data["train_posenet_x"], data["train_posenet_y"]
    starts = window_starts(x, y, steps)
    if not len(starts):
        raise SystemExit(f"no runs of {steps} consecutive frames in {capture}")
    stats = {k: torch.from_numpy(norm[f"posenet/{k}"]) for k in ("x_mean", "x_std", "y_mean", "y_std")}
    xn = torch.from_numpy((x - norm["posenet/x_mean"]) / norm["posenet/x_std"])
    yn = torch.from_numpy((y - norm["posenet/y_mean"]) / norm["posenet/y_std"])
    del data, x, y
    model = make_model("posenet", tiny)
    model.load_state_dict(torch.load(base / "posenet.final.pt", map_location="cpu", weights_only=False)["model"])
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    history = []
    for epoch in range(epochs):
        t0, total, n = time.time(), 0.0, 0
        model.train()
        order = torch.from_numpy(np.random.default_rng([seed, epoch]).permutation(starts))
        for b in range(0, len(order), batch):
            loss = rollout_loss(model, xn, yn, order[b:b + batch], steps, stats)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total, n = total + float(loss.detach()), n + 1
        history.append(total / n)
        log(f"epoch {epoch}: rollout loss {total / n:.4f} over {len(starts)} windows of {steps} "
            f"({time.time() - t0:.0f} s)")
    model.eval()
    torch.save({"model": model.state_dict(), "config": model.config}, out / "posenet.final.pt")
    others = {}
    for net in ("controlnet", "contactnet"):
        m = make_model(net, tiny)
        m.load_state_dict(torch.load(base / f"{net}.final.pt", map_location="cpu", weights_only=False)["model"])
        others[net] = m.eval()
    summary = {"base": str(base), "steps": steps, "epochs": epochs, "sequences": sequences, "rollout_loss": history}
    (out / "scheduled.summary.json").write_text(json.dumps(summary, indent=1))
    return export_models(out / "couch_models.npz", model, others["controlnet"], others["contactnet"], norm,
                         {"trained_on": str(capture), "fine_tuned": summary, "tiny": tiny})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model_export.training.scheduled", description=__doc__.splitlines()[0])
    ap.add_argument("--capture", required=True)
    ap.add_argument("--base", required=True, help="run folder with the three networks' .final.pt and .norm.npz")
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--sequences", type=int, default=200)
    ap.add_argument("--lr", type=float, default=2e-4)
    ap.add_argument("--tiny", action="store_true", help="the base run was trained with --tiny")
    args = ap.parse_args(argv)
    path = fine_tune(Path(args.capture), Path(args.base), Path(args.out), args.steps, args.epochs, args.sequences,
                     args.lr, tiny=args.tiny)
    print(f"exported {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
