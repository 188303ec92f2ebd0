"""Run-time speed of the numpy networks, as the rollout calls them: batch 1, one thread.

    python -m model_export.evaluation.bench_nets [--model couch_addon/weights/models.npz] [--frames 2000]

Without --model it exports randomly initialised default-size networks to a temporary file (speed
does not depend on the weights). Prints ``nets_fps: N`` (one PoseNet call plus one ControlNet step
per frame), the two parts separately, and the parameter counts.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported: BLAS reads these once

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from couch_addon.core.nets import Models, load_models  # noqa: E402


def random_model_file(path: Path) -> Path:
    """Default-size networks with random weights and unit stats (torch is only needed here)."""
    import torch

    from model_export.training.contactnet import ContactNet
    from model_export.training.controlnet import ControlNet
    from model_export.training.export import export_models
    from model_export.training.posenet import PoseNet

    torch.manual_seed(0)
    nets = {"posenet": PoseNet(), "controlnet": ControlNet(), "contactnet": ContactNet()}
    norm: dict[str, np.ndarray] = {}
    for name, net in nets.items():
        c = net.config
        nx, ny = (c.condition_size, 6) if name == "contactnet" else (c.input_size, c.output_size)
        norm.update({f"{name}/x_mean": np.zeros(nx), f"{name}/x_std": np.ones(nx),
                     f"{name}/y_mean": np.zeros(ny), f"{name}/y_std": np.ones(ny)})
    return export_models(path, nets["posenet"], nets["controlnet"], nets["contactnet"], norm, {"bench": True})


def frames_per_second(step: Callable[[], object], frames: int, repeats: int = 5) -> float:
    """Best of `repeats` timed loops (the least disturbed by other processes)."""
    for _ in range(50):
        step()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(frames):
            step()
        best = min(best, time.perf_counter() - t0)
    return frames / best


def parameter_counts(path: Path) -> dict[str, int]:
    with np.load(path, allow_pickle=False) as f:
        counts: dict[str, int] = {}
        for key in f.files:
            if key.startswith("weights/"):
                net = key.split("/")[1]
                counts[net] = counts.get(net, 0) + int(f[key].size)
    return counts


def frame_steps(models: Models) -> tuple[Callable[[], None], Callable[[], None], Callable[[], None]]:
    """One frame's network work at batch 1 as three callables: PoseNet and a ControlNet step
    together (what nets_fps times), PoseNet alone, the ControlNet step alone."""
    rng = np.random.default_rng(0)
    x_pose = rng.normal(size=models.posenet.input_size).astype(np.float32)
    x_ctrl = rng.normal(size=models.controlnet.input_size).astype(np.float32)
    state = [models.controlnet.init_state(1)]

    def control() -> None:
        _, state[0] = models.controlnet.step(x_ctrl, state[0])

    def pose() -> None:
        models.posenet(x_pose)

    def both() -> None:
        pose()
        control()

    return both, pose, control


def bench(models: Models, frames: int) -> dict[str, float]:
    both, pose, control = frame_steps(models)
    return {"nets_fps": frames_per_second(both, frames), "posenet_fps": frames_per_second(pose, frames),
            "controlnet_fps": frames_per_second(control, frames)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, help="an exported model file (default: random default-size nets)")
    parser.add_argument("--frames", type=int, default=2000)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        path = args.model or random_model_file(Path(tmp) / "bench.npz")
        models = load_models(path)
        counts = parameter_counts(path)
        result = bench(models, args.frames)
    for name, value in result.items():
        print(f"{name}: {value:.0f}")
    for name, n in counts.items():
        print(f"{name}_params: {n}")
    print(f"total_params: {sum(counts.values())}")


if __name__ == "__main__":
    main()
