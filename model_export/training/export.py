"""Export the trained networks to the one model file the add-on ships (read by `couch_addon/core/nets.py`).

One ``.npz`` (a zip of ``.npy`` arrays, no pickle, fixed zip timestamps so the same models give the
same bytes, stored uncompressed so Blender loads it fast), written atomically. Keys:

    format_version            int64 scalar, FORMAT_VERSION (the runtime refuses other versions)
    layout_fingerprint        str scalar, `features.layout_fingerprint()` at export time
    storage_dtype             str scalar, "float32" or "float16" (the weights; stats stay float32)
    networks                  str (n,), the networks present, of "posenet", "controlnet", "contactnet"
    config/export             str scalar, JSON of the caller's `config` dict (training run, data, ...)
    config/<net>              str scalar, JSON of the network's config dataclass
    weights/<net>/<name>      the network's torch state_dict entries, torch shapes (Linear: (out, in);
                              PoseNet experts: (K, out, in) and (K, out); LSTM: weight_ih_l0 (4H, in), ...)
    norm/<net>/x_mean, x_std  float32, the stats the network's inputs were normalised with
    norm/<net>/y_mean, y_std  float32, the same for its outputs (ContactNet: the 6 coordinates only;
                              presence flags and logits are never normalised)

Normalisation is x_n = (x - mean) / std for every network; std must be > 0 everywhere (replace
constant features' std by 1 before training, so training and run time agree).
"""

from __future__ import annotations

import io
import json
import os
import sys
import zipfile
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from couch_addon.core.features import layout_fingerprint
from couch_addon.core.nets import FORMAT_VERSION
from model_export.training.contactnet import NUM_COORDS, ContactNet, ContactNetConfig
from model_export.training.controlnet import ControlNet, ControlNetConfig
from model_export.training.posenet import PoseNet, PoseNetConfig

NETWORKS = ("posenet", "controlnet", "contactnet")
NORM_NAMES = ("x_mean", "x_std", "y_mean", "y_std")


def _norm_sizes(net: str, model: nn.Module) -> dict[str, int]:
    c = model.config
    x, y = (c.condition_size, NUM_COORDS) if net == "contactnet" else (c.input_size, c.output_size)
    return {"x_mean": x, "x_std": x, "y_mean": y, "y_std": y}


def export_models(path: str | Path, posenet: nn.Module | None, controlnet: nn.Module | None,
                  contactnet: nn.Module | None, norm: dict[str, np.ndarray], config: dict[str, Any], *,
                  float16: bool = False) -> Path:
    """Write every given network, its normalisation stats (`norm["<net>/x_mean"]`, ...) and `config`
    to one model file; a network given as None is left out. Returns the path written."""
    path = Path(path)
    nets = {"posenet": posenet, "controlnet": controlnet, "contactnet": contactnet}
    nets = {k: m for k, m in nets.items() if m is not None}
    if not nets:
        raise ValueError("export_models needs at least one network")
    known = {f"{k}/{n}" for k in NETWORKS for n in NORM_NAMES}
    unknown = sorted(set(norm) - known)
    if unknown:
        raise ValueError(f"unknown norm keys {unknown}; expected keys like 'posenet/x_mean'")
    wdtype = np.float16 if float16 else np.float32
    arrays: dict[str, np.ndarray] = {
        "format_version": np.asarray(FORMAT_VERSION, dtype=np.int64),
        "layout_fingerprint": np.asarray(layout_fingerprint()),
        "storage_dtype": np.asarray(np.dtype(wdtype).name),
        "networks": np.asarray(list(nets)),
        "config/export": np.asarray(json.dumps(config, sort_keys=True)),
    }
    for net, model in nets.items():
        arrays[f"config/{net}"] = np.asarray(json.dumps(asdict(model.config), sort_keys=True))
        for name, tensor in model.state_dict().items():
            arrays[f"weights/{net}/{name}"] = tensor.detach().cpu().float().numpy().astype(wdtype)
        for name, size in _norm_sizes(net, model).items():
            key = f"{net}/{name}"
            if key not in norm:
                raise ValueError(f"norm[{key!r}] is missing (shape ({size},))")
            value = np.asarray(norm[key], dtype=np.float32)
            if value.shape != (size,):
                raise ValueError(f"norm[{key!r}] has shape {value.shape}, expected ({size},)"
                                 + (" (coordinates only; presence is not normalised)" if net == "contactnet"
                                    and name.startswith("y") else ""))
            if not np.all(np.isfinite(value)):
                raise ValueError(f"norm[{key!r}] holds non-finite values")
            if name.endswith("std") and np.any(value <= 0):
                raise ValueError(f"norm[{key!r}] has {int(np.sum(value <= 0))} entries <= 0; use 1 for constant "
                                 "features (and train with the same stats)")
            arrays[f"norm/{key}"] = value
    write_npz(path, arrays)
    return path


def make_model(net: str, tiny: bool) -> nn.Module:
    """A network of the shipped sizes (or the small `tiny` ones the tests train)."""
    if net == "posenet":
        return PoseNet(PoseNetConfig(num_experts=4, expert_hidden=(64,), i_encoder=(64, 16), e_encoder=(32, 8),
                                     gating_hidden=(16,)) if tiny else PoseNetConfig())
    if net == "controlnet":
        return ControlNet(ControlNetConfig(hidden=32) if tiny else ControlNetConfig())
    return ContactNet(ContactNetConfig(hidden=(64, 64), latent=8) if tiny else ContactNetConfig())


def load_networks(source: Path, tiny: bool = False) -> tuple[dict[str, torch.nn.Module], dict[str, np.ndarray]]:
    """The torch networks and normalisation stats ("<net>/x_mean", ...) of a run folder (its
    <net>.final.pt and <net>.norm.npz) or of an exported model file (read without the layout check,
    so an older file can seed a fine-tune)."""
    models: dict[str, torch.nn.Module] = {}
    norm: dict[str, np.ndarray] = {}
    if source.is_dir():
        for net in NETWORKS:
            if not (source / f"{net}.final.pt").exists():
                continue
            m = make_model(net, tiny)
            m.load_state_dict(torch.load(source / f"{net}.final.pt", map_location="cpu", weights_only=False)["model"])
            models[net] = m.eval()
            with np.load(source / f"{net}.norm.npz") as st:
                norm.update({f"{net}/{k}": st[k] for k in st.files})
        return models, norm
    with np.load(source) as f:
        arrays = {k: f[k] for k in f.files}
    for net in (str(n) for n in arrays["networks"]):
        config = json.loads(str(arrays[f"config/{net}"]))
        m = make_model(net, tiny)
        m = type(m)(type(m.config)(**{k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}))
        prefix = f"weights/{net}/"
        m.load_state_dict({k[len(prefix):]: torch.from_numpy(v.astype(np.float32))
                           for k, v in arrays.items() if k.startswith(prefix)})
        models[net] = m.eval()
        norm.update({k[len("norm/"):]: v for k, v in arrays.items() if k.startswith(f"norm/{net}/")})
    return models, norm


def main(argv: list[str] | None = None) -> int:
    """Assemble one model file from networks trained in different runs (e.g. a fine-tuned PoseNet)."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m model_export.training.export", description=main.__doc__)
    for net in NETWORKS:
        ap.add_argument(f"--{net}", required=True, help=f"run folder or model file holding {net}")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    parts: dict[str, nn.Module] = {}
    norm: dict[str, np.ndarray] = {}
    sources = {net: Path(getattr(args, net)) for net in NETWORKS}
    for net, src in sources.items():
        models, stats = load_networks(src)
        if net not in models:
            ap.error(f"{src} holds no {net}")
        parts[net] = models[net].eval()
        norm.update({k: v for k, v in stats.items() if k.startswith(net + "/")})
    path = export_models(args.out, parts["posenet"], parts["controlnet"], parts["contactnet"], norm,
                         {"assembled_from": {k: str(v) for k, v in sources.items()}, "control": "couch"})
    print(f"wrote {path}")
    return 0


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Deterministic, uncompressed, atomic ``.npz`` writer (tmp file + os.replace)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
            for name in sorted(arrays):
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.asarray(arrays[name]), allow_pickle=False)
                zf.writestr(zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0)), buf.getvalue())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


if __name__ == "__main__":
    sys.exit(main())
