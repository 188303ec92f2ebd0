"""The training loop shared by PoseNet, ControlNet and ContactNet (the per-network CLI builds on it).

Data interface (kept minimal so every network's data fits it):

- A dataset is a ``dict[str, torch.Tensor]``; every tensor's first dimension indexes samples (all equal).
  A batch is the same dict indexed by a list of sample ids, so ``batch["x"]`` is ``(B, ...)``.
- With ``sequence_batches=True`` a sample is a window of consecutive frames: every tensor is
  ``(N, T, ...)``. An optional ``"length"`` (N,) int tensor gives each window's valid frames;
  then each batch is cut to its longest window and gets ``batch["valid"]`` (B, T) bool.
- ``loss_fn(model, batch)`` returns the loss or ``(loss, {name: float})``; the names are logged per
  epoch as ``train/<name>`` and ``val/<name>``. It must call ``model(...)`` (forward), which under
  DDP is what synchronises gradients. Validation calls it on the unwrapped model in eval mode.

Schedule: AdamW, cosine annealing with warm restarts (NSM), the learning rate set per batch from
the fractional epoch, so it depends only on the epoch and batch, never on how often we resumed.

Files (rank 0 only) in out_dir: ``<name>.ckpt.pt`` (model, optimizer, scheduler, epoch, RNG states
of every rank, history; rewritten atomically after each epoch), ``<name>.best.pt`` (the model's
state_dict at the lowest validation loss) and ``<name>_loss.png``. A resumed run restores everything
a completed epoch leaves behind, so it ends with the same weights as an uninterrupted run.

Distributed: under ``torchrun`` (WORLD_SIZE > 1) the process group is created from the environment
(nccl on GPUs, gloo on CPU), samples are split with DistributedSampler and losses are averaged over
ranks. A single process runs without any process group.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.optim.lr_scheduler import CosineAnnealingWarmRestarts
from torch.utils.data import DistributedSampler
from tqdm import tqdm

Data = dict[str, torch.Tensor]
LossFn = Callable[[nn.Module, Data], torch.Tensor | tuple[torch.Tensor, dict[str, float]]]


class _Sized:
    """What DistributedSampler needs of a dataset: its length."""

    def __init__(self, n: int) -> None:
        self.n = n

    def __len__(self) -> int:
        return self.n


def _num_samples(data: Data, sequence: bool, what: str) -> int:
    sizes = {k: v.shape[0] for k, v in data.items()}
    if not sizes or len(set(sizes.values())) != 1:
        raise ValueError(f"{what}: every tensor needs the same first dimension, got {sizes}")
    if sequence:
        steps = {k: v.shape[1] for k, v in data.items() if k != "length" and v.dim() >= 2}
        flat = [k for k, v in data.items() if k != "length" and v.dim() < 2]
        if flat or len(set(steps.values())) > 1:
            raise ValueError(f"{what}: sequence_batches needs (N, T, ...) tensors with one T, got {steps}, {flat}")
    return next(iter(sizes.values()))


def _take(data: Data, ids: list[int], device: torch.device, sequence: bool) -> Data:
    index = torch.as_tensor(ids, dtype=torch.long)
    batch = {k: v.index_select(0, index) for k, v in data.items()}
    if sequence and "length" in batch:
        length = batch.pop("length").long()
        t = int(length.max())
        batch = {k: v[:, :t] for k, v in batch.items()}
        batch["valid"] = torch.arange(t)[None, :] < length[:, None]
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _split(out: Any) -> tuple[torch.Tensor, dict[str, float]]:
    return (out[0], dict(out[1])) if isinstance(out, tuple) else (out, {})


def _rng_state() -> dict[str, Any]:
    """torch's generators: all the randomness of training (the project uses no global numpy/random RNG)."""
    return {"torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _atomic_save(obj: Any, path: Path) -> None:
    """torch.save to a temporary name, then os.replace: a kill leaves the old file or the new, never half."""
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def plot_history(history: dict[str, list[float]], path: Path, title: str = "") -> None:
    """Train/val loss curves as a PNG (Agg canvas: no display and no change to pyplot's backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    fig = Figure(figsize=(6, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for key in ("train_loss", "val_loss"):
        values = [v for v in history.get(key, []) if math.isfinite(v)]
        if values:
            ax.plot(history["epoch"][:len(values)], values, marker="o", ms=3, label=key.replace("_", " "))
    if all(v > 0 for k in ("train_loss", "val_loss") for v in history.get(k, []) if math.isfinite(v)):
        ax.set_yscale("log")
        plain = FuncFormatter(lambda v, _: f"{v:.3g}")  # not mathtext's 10^x: faster, and no pyparsing warnings
        ax.yaxis.set_major_formatter(plain)
        ax.yaxis.set_minor_formatter(plain)
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.set_title(title)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    fig.savefig(tmp, format="png")
    os.replace(tmp, path)


def _dist_setup() -> tuple[int, int, int, bool]:
    """(rank, world size, local rank, whether fit created the process group)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if world <= 1:
        return 0, 1, 0, False
    own = not dist.is_initialized()
    if own:
        if torch.cuda.is_available():
            torch.cuda.set_device(local)
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), dist.get_world_size(), local, own


def _all_sum(values: list[float], world: int, device: torch.device) -> list[float]:
    if world == 1:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return t.tolist()


def fit(model: nn.Module, loss_fn: LossFn, train_data: Data, val_data: Data | None, *, epochs: int,
        batch_size: int, lr: float, weight_decay: float, seed: int, out_dir: str | Path, name: str,
        progress: bool = True, resume: bool = True, sequence_batches: bool = False,
        num_threads: int | None = None, device: str | torch.device | None = None, restart_period: int = 10,
        restart_mult: int = 2, grad_clip: float | None = None, plot: bool = True) -> dict[str, list[float]]:
    """Train `model` in place for `epochs` epochs (counting those of a resumed run) and return the loss
    history: lists "epoch", "train_loss", "val_loss", "lr", "seconds" and the loss_fn's named parts.

    Seeds torch's global RNG with `seed` (+ rank) for dropout and sampling; the sample order comes from
    DistributedSampler(seed) and the epoch. num_threads defaults to all cores (split between local ranks).
    plot=False skips the PNG (about 0.1-0.4 s an epoch, which only matters for tiny test runs).
    """
    rank, world, local, own_pg = _dist_setup()
    try:
        return _fit(model, loss_fn, train_data, val_data, epochs=epochs, batch_size=batch_size, lr=lr,
                    weight_decay=weight_decay, seed=seed, out_dir=Path(out_dir), name=name, progress=progress,
                    resume=resume, sequence=sequence_batches, num_threads=num_threads, device=device,
                    restart_period=restart_period, restart_mult=restart_mult, grad_clip=grad_clip, plot=plot,
                    rank=rank, world=world, local=local)
    finally:
        if own_pg:
            dist.destroy_process_group()


def _fit(model: nn.Module, loss_fn: LossFn, train_data: Data, val_data: Data | None, *, epochs: int,
         batch_size: int, lr: float, weight_decay: float, seed: int, out_dir: Path, name: str, progress: bool,
         resume: bool, sequence: bool, num_threads: int | None, device: str | torch.device | None,
         restart_period: int, restart_mult: int, grad_clip: float | None, plot: bool, rank: int, world: int,
         local: int) -> dict[str, list[float]]:
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    torch.set_num_threads(num_threads or max(1, (os.cpu_count() or 1) // local_world))
    if device is None:
        device = f"cuda:{local}" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", local)
    n_train = _num_samples(train_data, sequence, "train_data")
    n_val = _num_samples(val_data, sequence, "val_data") if val_data is not None else 0
    if 0 < n_val < world:
        raise ValueError(f"val_data has {n_val} samples, fewer than the {world} ranks")
    is_main = rank == 0
    ckpt_path, best_path = out_dir / f"{name}.ckpt.pt", out_dir / f"{name}.best.pt"
    if is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        for stale in out_dir.glob(f"{name}*.tmp*"):  # left by a run killed while writing
            stale.unlink()

    model.to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    scheduler = CosineAnnealingWarmRestarts(optimizer, T_0=restart_period, T_mult=restart_mult)
    fit_args = {"batch_size": batch_size, "lr": lr, "weight_decay": weight_decay, "seed": seed, "world": world,
                "restart_period": restart_period, "restart_mult": restart_mult, "n_train": n_train}
    history: dict[str, list[float]] = {"epoch": [], "train_loss": [], "val_loss": [], "lr": [], "seconds": []}
    start = 0
    torch.manual_seed(seed + rank)
    if resume and ckpt_path.exists():
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        history, start = ckpt["history"], int(ckpt["epoch"])
        changed = {k: (ckpt["fit_args"].get(k), v) for k, v in fit_args.items() if ckpt["fit_args"].get(k) != v}
        if changed:
            warnings.warn(f"resuming {ckpt_path} with changed settings {changed}: the result will differ from "
                          "an uninterrupted run", stacklevel=2)
        if len(ckpt["rng"]) == world:
            _set_rng_state(ckpt["rng"][rank])
        else:
            torch.manual_seed(seed + rank + 1000 * start)
        if start > epochs:
            warnings.warn(f"{ckpt_path} is at epoch {start}, past epochs={epochs}: nothing to train", stacklevel=2)
        if is_main and progress:
            tqdm.write(f"{name}: resumed from {ckpt_path} after epoch {start}")

    net: nn.Module = model
    if world > 1:
        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                      broadcast_buffers=False)
    sampler = DistributedSampler(_Sized(n_train), num_replicas=world, rank=rank, shuffle=True, seed=seed)
    val_ids = list(range(rank, n_val, world))
    best = min((v for v in history["val_loss"] if math.isfinite(v)), default=math.inf)

    for epoch in range(start, epochs):
        t0 = time.perf_counter()
        model.train()
        sampler.set_epoch(epoch)
        ids = list(sampler)
        batches = [ids[i:i + batch_size] for i in range(0, len(ids), batch_size)]
        sums: dict[str, float] = {}
        count = 0
        bar = tqdm(batches, desc=f"{name} {epoch + 1}/{epochs}", leave=False, disable=not (progress and is_main),
                   dynamic_ncols=True)
        for b, batch_ids in enumerate(bar):
            scheduler.step(epoch + b / len(batches))
            batch = _take(train_data, batch_ids, device, sequence)
            loss, logs = _split(loss_fn(net, batch))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if grad_clip is not None:
                nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
            optimizer.step()
            n = len(batch_ids)
            for key, value in {"loss": loss.item(), **logs}.items():
                sums[key] = sums.get(key, 0.0) + float(value) * n
            count += n
            if b % 10 == 0:
                bar.set_postfix(loss=f"{sums['loss'] / count:.4g}")
        bar.close()
        keys = sorted(sums)
        totals = _all_sum([sums[k] for k in keys] + [count], world, device)
        train = {k: v / totals[-1] for k, v in zip(keys, totals[:-1], strict=True)}
        val = _validate(model, loss_fn, val_data, val_ids, batch_size, device, sequence, world) if n_val else {}

        history["epoch"].append(epoch + 1)
        history["train_loss"].append(train.pop("loss"))
        history["val_loss"].append(val.pop("loss", math.nan))
        history["lr"].append(optimizer.param_groups[0]["lr"])
        history["seconds"].append(time.perf_counter() - t0)
        for prefix, parts in (("train", train), ("val", val)):
            for key, value in parts.items():
                history.setdefault(f"{prefix}/{key}", []).append(value)

        rng = [None] * world
        if world > 1:
            dist.all_gather_object(rng, _rng_state())
        else:
            rng = [_rng_state()]
        if is_main:
            score = history["val_loss"][-1] if n_val else history["train_loss"][-1]
            if score < best:
                best = score
                _atomic_save(model.state_dict(), best_path)
            _atomic_save({"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                          "scheduler": scheduler.state_dict(), "epoch": epoch + 1, "rng": rng,
                          "history": history, "fit_args": fit_args}, ckpt_path)
            if plot:
                plot_history(history, out_dir / f"{name}_loss.png", title=name)
            if progress:
                tqdm.write(f"{name} epoch {epoch + 1}/{epochs}: train {history['train_loss'][-1]:.5g}  "
                           f"val {history['val_loss'][-1]:.5g}  lr {history['lr'][-1]:.3g}  "
                           f"{history['seconds'][-1]:.1f} s")
    return history


@torch.no_grad()
def _validate(model: nn.Module, loss_fn: LossFn, data: Data, ids: list[int], batch_size: int,
              device: torch.device, sequence: bool, world: int) -> dict[str, float]:
    """Sample-weighted mean of the loss (and its parts) over this rank's share, averaged over ranks."""
    model.eval()
    sums: dict[str, float] = {}
    count = 0
    for i in range(0, len(ids), batch_size):
        batch_ids = ids[i:i + batch_size]
        loss, logs = _split(loss_fn(model, _take(data, batch_ids, device, sequence)))
        for key, value in {"loss": loss.item(), **logs}.items():
            sums[key] = sums.get(key, 0.0) + float(value) * len(batch_ids)
        count += len(batch_ids)
    model.train()
    keys = sorted(sums) if sums else ["loss"]
    totals = _all_sum([sums.get(k, 0.0) for k in keys] + [count], world, device)
    return {k: v / max(totals[-1], 1) for k, v in zip(keys, totals[:-1], strict=True)}
