"""Numpy inference of the exported networks (PoseNet, ControlNet, ContactNet) inside Blender.

The model file is written by `model_export/training/export.py` (its docstring lists the keys); this module
must compute the same functions as the torch modules in `model_export/{posenet,controlnet,contactnet}.py`
(tests check 1e-5). Everything runs in float32 with weights transposed once at load, so each layer
is one ``h @ W`` call. PoseNet blends expert *outputs* per layer, Σ_k α_k (h W_k + b_k), with all
experts in one GEMM: the same function as blending the weights first, but faster at batch 1
(DESIGN.md, speed notes). Callers pass raw (unnormalised) features and get raw features back.
"""

from __future__ import annotations

import json
import re
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .features import layout_fingerprint

FORMAT_VERSION = 1
_F32 = np.float32


class ModelFileError(RuntimeError):
    """The model file is missing, corrupt, or was written for another format or feature layout."""


def _elu(x: np.ndarray) -> np.ndarray:
    """ELU in place (x is a fresh temporary): max(x, 0) + expm1(min(x, 0))."""
    neg = np.minimum(x, 0.0)
    np.expm1(neg, out=neg)
    np.maximum(x, 0.0, out=x)
    x += neg
    return x


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # no overflow warnings for large |x|


def _as_batch(x: Any, size: int, what: str) -> tuple[np.ndarray, bool]:
    x = np.asarray(x, dtype=_F32)
    single = x.ndim == 1
    if single:
        x = x[None]
    if x.ndim != 2 or x.shape[1] != size:
        raise ValueError(f"{what} expects shape ({size},) or (B, {size}), got {np.shape(x)}")
    return x, single


def _linears(w: dict[str, np.ndarray], prefix: str, sizes: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The Linear layers of an nn.Sequential, in order, as (W^T (in, out), b (out,)), checked against the
    widths `sizes` (input first); other layers (ELU, Dropout) have no weights and only shift the indices."""
    pat = re.compile(re.escape(prefix) + r"\.(\d+)\.weight$")
    idx = sorted(int(m.group(1)) for k in w if (m := pat.match(k)))
    layers = [(np.ascontiguousarray(w[f"{prefix}.{i}.weight"].T), w[f"{prefix}.{i}.bias"]) for i in idx]
    shapes = [wt.shape for wt, _ in layers]
    if shapes != list(zip(sizes[:-1], sizes[1:], strict=True)):
        raise ValueError(f"{prefix} has layers {shapes}, its config says widths {sizes}")
    return layers


# Up to this many rows, `_matmul` runs one BLAS gemv per row (numpy's stacked matmul) instead of one
# gemm: OpenBLAS's gemm copies (packs) the whole weight matrix on every call, which at 2-16 rows costs
# several times the arithmetic (measured here: 614 x 2048 weights, 8 rows: gemm 1.46 ms, 8 gemv 0.86
# ms, 1 row 0.10 ms). Row by row, every row's result is also bit-identical to a batch-1 call, so a
# batched rollout gives exactly the motion of single rollouts.
ROWS_BY_GEMV = 32


def _matmul(h: np.ndarray, wt: np.ndarray, by_row: bool = True) -> np.ndarray:
    """h (B, in) @ wt (in, out): one gemv per row for 2 <= B <= ROWS_BY_GEMV (see above)."""
    if by_row and 1 < len(h) <= ROWS_BY_GEMV:
        return np.matmul(np.ascontiguousarray(h)[:, None, :], wt)[:, 0]
    return h @ wt


def _mlp(h: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]], final_elu: bool,
         by_row: bool = True) -> np.ndarray:
    for k, (wt, b) in enumerate(layers):
        h = _matmul(h, wt, by_row)
        h += b
        if final_elu or k < len(layers) - 1:
            h = _elu(h)
    return h


class _Norm:
    def __init__(self, norm: dict[str, np.ndarray]) -> None:
        self.x_mean, self.y_mean, self.y_std = norm["x_mean"], norm["y_mean"], norm["y_std"]
        self.x_inv_std = (1.0 / norm["x_std"]).astype(_F32)


class PoseNetRuntime:
    """x_raw (D_in,) or (B, D_in) unnormalised -> y_raw (D_out,) or (B, D_out) unnormalised."""

    def __init__(self, config: dict[str, Any], w: dict[str, np.ndarray], norm: dict[str, np.ndarray]) -> None:
        self.config = config
        self.input_size, self.output_size = int(config["input_size"]), int(config["output_size"])
        self.norm = _Norm(norm)
        (i0, i1), (e0, e1) = config["i_range"], config["e_range"]
        self.i_slice, self.e_slice = slice(i0, i1), slice(e0, e1)
        rest = [k for k in range(self.input_size) if not (i0 <= k < i1 or e0 <= k < e1)]
        # The pass-through block is contiguous in the shipped layout: a slice is a view, not a copy.
        contiguous = rest == list(range(rest[0], rest[-1] + 1)) if rest else True
        self.rest: slice | np.ndarray = slice(rest[0], rest[-1] + 1) if rest and contiguous else np.asarray(rest)
        self.gating_index = np.asarray(config["gating_indices"], dtype=np.intp)
        # Where the gating inputs sit among the pass-through entries (None: some are sensors).
        pos = {k: j for j, k in enumerate(rest)}
        self._gate_in_rest = (np.array([pos[int(k)] for k in self.gating_index], np.intp)
                              if all(int(k) in pos for k in self.gating_index) else None)
        c = config
        self.gating = _linears(w, "gating", [len(self.gating_index), *c["gating_hidden"], c["num_experts"]])
        self.i_encoder = _linears(w, "i_encoder", [i1 - i0, *c["i_encoder"]])
        self.e_encoder = _linears(w, "e_encoder", [e1 - e0, *c["e_encoder"]])
        self.num_experts = int(c["num_experts"])
        sizes = [len(rest) + c["i_encoder"][-1] + c["e_encoder"][-1], *c["expert_hidden"], self.output_size]
        self.experts: list[tuple[np.ndarray, np.ndarray, int]] = []
        for k, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            wk, bk = w[f"experts.{k}.weight"], w[f"experts.{k}.bias"]  # (K, out, in), (K, out)
            if wk.shape != (self.num_experts, n_out, n_in) or bk.shape != (self.num_experts, n_out):
                raise ValueError(f"experts.{k} has shape {wk.shape}, its config says {(self.num_experts, n_out, n_in)}")
            # (in, K*out): column block k*out:(k+1)*out is expert k's W^T.
            self.experts.append((np.ascontiguousarray(wk.reshape(-1, n_in).T), bk, n_out))

    def gate(self, xn: np.ndarray) -> np.ndarray:
        """Expert weights α (B, K) from a normalised input."""
        return self._softmax(_mlp(xn[:, self.gating_index], self.gating, final_elu=False))

    @staticmethod
    def _softmax(logits: np.ndarray) -> np.ndarray:
        logits -= logits.max(axis=1, keepdims=True)
        np.exp(logits, out=logits)
        logits /= logits.sum(axis=1, keepdims=True)
        return logits

    def encode_scene(self, x_raw: Any) -> np.ndarray:
        """The I and E encoders' outputs (B, i_out + e_out) for raw inputs (B, D_in) (only their I
        and E entries are read), row by row as a batch-1 call computes them, so
        `__call__(x, scene=encode_scene(x))` is bit for bit `__call__(x)`. The rollout encodes the
        sensors of many frames at once (their I and E follow from the track), and a seated root's
        once."""
        x = np.asarray(x_raw, dtype=_F32).reshape(-1, self.input_size)
        return self._encode(x[:, self.i_slice], x[:, self.e_slice])

    def encode_sensors(self, sensors_raw: Any) -> np.ndarray:
        """`encode_scene` of rows holding only the sensors, (B, I + E) raw (X's tail when I is
        followed by E, as in the shipped layout): the same numbers, without the rest of X."""
        if self.i_slice.stop != self.e_slice.start:
            raise ValueError("encode_sensors needs PoseNet's I block followed by its E block")
        x = np.asarray(sensors_raw, dtype=_F32)
        ni = self.i_slice.stop - self.i_slice.start
        x = x.reshape(-1, ni + self.e_slice.stop - self.e_slice.start)
        return self._encode(x[:, :ni], x[:, ni:])

    def _encode(self, xi_raw: np.ndarray, xe_raw: np.ndarray) -> np.ndarray:
        n = self.norm
        mi, si = n.x_mean[self.i_slice], n.x_inv_std[self.i_slice]
        me, se = n.x_mean[self.e_slice], n.x_inv_std[self.e_slice]
        out = np.empty((len(xi_raw), self.scene_size), _F32)
        ni = self.i_encoder[-1][0].shape[1]
        for s in range(0, len(xi_raw), ROWS_BY_GEMV):                # row-exact: one gemv per row
            xi = (xi_raw[s:s + ROWS_BY_GEMV] - mi) * si
            xe = (xe_raw[s:s + ROWS_BY_GEMV] - me) * se
            out[s:s + ROWS_BY_GEMV, :ni] = _mlp(xi, self.i_encoder, final_elu=True)
            out[s:s + ROWS_BY_GEMV, ni:] = _mlp(xe, self.e_encoder, final_elu=True)
        return out

    @property
    def scene_size(self) -> int:
        return self.i_encoder[-1][0].shape[1] + self.e_encoder[-1][0].shape[1]

    def __call__(self, x_raw: Any, scene: np.ndarray | None = None) -> np.ndarray:
        """`scene`: `encode_scene` of the same rows (then their I and E entries are not read)."""
        x, single = _as_batch(x_raw, self.input_size, "PoseNet")
        n = self.norm
        if scene is None:
            xn = (x - n.x_mean) * n.x_inv_std
            scene = np.concatenate([_mlp(xn[:, self.i_slice], self.i_encoder, final_elu=True),
                                    _mlp(xn[:, self.e_slice], self.e_encoder, final_elu=True)], axis=1)
            y = self._experts(xn[:, self.rest], self.gate(xn), scene)
        elif self._gate_in_rest is not None:
            y = self.forward_rest(x[:, self.rest], scene)
        else:
            rest = self.rest
            xn = np.zeros_like(x)
            xn[:, rest] = (x[:, rest] - n.x_mean[rest]) * n.x_inv_std[rest]
            y = self._experts(xn[:, rest], self.gate(xn), scene)
        return y[0] if single else y

    @property
    def gates_on_rest(self) -> bool:
        """Whether every gating input lies outside the sensors (then `forward_rest` applies)."""
        return self._gate_in_rest is not None

    @property
    def rest_size(self) -> int:
        """How many of X's entries are not sensors (I, E): what `forward_rest` reads."""
        return self.input_size - (self.i_slice.stop - self.i_slice.start) - (self.e_slice.stop - self.e_slice.start)

    def forward_rest(self, x_rest: Any, scene: np.ndarray) -> np.ndarray:
        """`__call__(x, scene)` (B rows) from X's entries other than the sensors, (B, rest_size) raw
        in X's order, and their `encode_scene`: the same numbers, without building the sensors' part
        of X (the rollout's inputs per frame). Needs the gating inputs among those entries."""
        if self._gate_in_rest is None:
            raise ValueError("forward_rest needs PoseNet's gating inputs outside I and E")
        n, rest = self.norm, self.rest
        x = np.asarray(x_rest, dtype=_F32).reshape(-1, self.rest_size)
        xr = (x - n.x_mean[rest]) * n.x_inv_std[rest]
        return self._experts(xr, self._softmax(_mlp(xr[:, self._gate_in_rest], self.gating, final_elu=False)), scene)

    def _experts(self, xr: np.ndarray, alpha: np.ndarray, scene: np.ndarray) -> np.ndarray:
        """The expert layers on the normalised pass-through entries and the scene code -> y raw."""
        h = np.concatenate([xr, np.asarray(scene, _F32).reshape(len(xr), -1)], axis=1)
        b = len(h)
        for k, (wt, bias, n_out) in enumerate(self.experts):
            y = _matmul(h, wt).reshape(b, self.num_experts, n_out)
            h = (alpha[:, None, :] @ y)[:, 0] if b > 1 else alpha @ y[0]
            h += _matmul(alpha, bias)
            if k < len(self.experts) - 1:
                h = _elu(h)
        n = self.norm
        return h * n.y_std + n.y_mean


class ControlState(NamedTuple):
    """LSTM state, h and c each (layers, B, hidden), as torch's nn.LSTM."""

    h: np.ndarray
    c: np.ndarray


class ControlNetRuntime:
    """One LSTM step per frame: step(x_raw (68,) or (B, 68), state) -> (y_raw (56,) or (B, 56), state)."""

    def __init__(self, config: dict[str, Any], w: dict[str, np.ndarray], norm: dict[str, np.ndarray]) -> None:
        self.config = config
        self.input_size, self.output_size = int(config["input_size"]), int(config["output_size"])
        self.hidden, self.layers = int(config["hidden"]), int(config["layers"])
        self.norm = _Norm(norm)
        # Per layer: [x, h] @ W (in + H, 4H) + b, gates in torch's order i, f, g, o.
        self.cells = []
        for layer in range(self.layers):
            w_ih, w_hh = w[f"lstm.weight_ih_l{layer}"], w[f"lstm.weight_hh_l{layer}"]
            b = w[f"lstm.bias_ih_l{layer}"] + w[f"lstm.bias_hh_l{layer}"]
            self.cells.append((np.ascontiguousarray(np.concatenate([w_ih, w_hh], axis=1).T), b))
        self.head = (np.ascontiguousarray(w["head.weight"].T), w["head.bias"])
        shapes = [wt.shape for wt, _ in self.cells] + [self.head[0].shape]
        ins = [self.input_size] + [self.hidden] * (self.layers - 1)
        expect = [(n_in + self.hidden, 4 * self.hidden) for n_in in ins] + [(self.hidden, self.output_size)]
        if shapes != expect:
            raise ValueError(f"ControlNet has layers {shapes}, its config says {expect}")

    def init_state(self, batch: int = 1) -> ControlState:
        """Zero state, as at the start of every training window: call when the control switches on."""
        z = np.zeros((self.layers, batch, self.hidden), dtype=_F32)
        return ControlState(z, z.copy())

    def step(self, x_raw: Any, state: ControlState | None = None) -> tuple[np.ndarray, ControlState]:
        x, single = _as_batch(x_raw, self.input_size, "ControlNet")
        if state is None:
            state = self.init_state(len(x))
        n, hs, cs = self.norm, [], []
        inp = (x - n.x_mean) * n.x_inv_std
        hd = self.hidden
        for layer, (wt, b) in enumerate(self.cells):
            g = _matmul(np.concatenate([inp, state.h[layer]], axis=1), wt)
            g += b
            i, f, o = _sigmoid(g[:, :hd]), _sigmoid(g[:, hd:2 * hd]), _sigmoid(g[:, 3 * hd:])
            c = f * state.c[layer] + i * np.tanh(g[:, 2 * hd:3 * hd])
            inp = o * np.tanh(c)
            hs.append(inp)
            cs.append(c)
        y = _matmul(inp, self.head[0])
        y += self.head[1]
        y = y * n.y_std + n.y_mean
        return (y[0] if single else y), ControlState(np.stack(hs), np.stack(cs))


class ContactNetRuntime:
    """The cVAE decoder: chair condition (515 raw) + z ~ N(0, I) -> contacts in the chair frame."""

    def __init__(self, config: dict[str, Any], w: dict[str, np.ndarray], norm: dict[str, np.ndarray]) -> None:
        self.config = config
        self.condition_size, self.latent = int(config["condition_size"]), int(config["latent"])
        self.norm = _Norm(norm)
        c = config
        self.decoder = _linears(w, "decoder", [self.condition_size + self.latent, *c["hidden"], c["contacts_size"]])

    def decode(self, condition_raw: Any, z: Any) -> tuple[np.ndarray, np.ndarray]:
        """condition (515,) or (n, 515), z (n, latent) -> (contacts (n, 6) raw, present_prob (n, 2))."""
        z = np.asarray(z, dtype=_F32).reshape(-1, self.latent)
        cond, _ = _as_batch(condition_raw, self.condition_size, "ContactNet")
        n = self.norm
        cond = np.broadcast_to((cond - n.x_mean) * n.x_inv_std, (len(z), self.condition_size))
        out = _mlp(np.concatenate([cond, z], axis=1), self.decoder, final_elu=False, by_row=False)
        return out[:, :6] * n.y_std + n.y_mean, _sigmoid(out[:, 6:8])

    def sample(self, condition_raw: Any, n: int, rng: np.random.Generator | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """n proposals: (contacts (n, 6) raw, hand-major xyz; present_prob (n, 2))."""
        rng = rng if rng is not None else np.random.default_rng()
        return self.decode(condition_raw, rng.standard_normal((n, self.latent)).astype(_F32))


@dataclass
class Models:
    """The networks of one model file; a network the file does not hold is None."""

    path: Path
    posenet: PoseNetRuntime | None
    controlnet: ControlNetRuntime | None
    contactnet: ContactNetRuntime | None
    config: dict[str, Any] = field(default_factory=dict)   # the exporter's config/export
    storage_dtype: str = "float32"


_RUNTIMES = {"posenet": PoseNetRuntime, "controlnet": ControlNetRuntime, "contactnet": ContactNetRuntime}
_FIX = ("export the models with model_export.training.export.export_models, or reinstall the add-on "
        "(its couch_addon/weights/ folder ships the model file)")


def _read(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise ModelFileError(f"model file {path} does not exist; {_FIX}")
    try:
        with np.load(path, allow_pickle=False) as f:
            if not hasattr(f, "files"):
                raise ValueError("a single .npy array, not a model .npz")
            return {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        raise ModelFileError(f"model file {path} is corrupt or not a model file ({type(e).__name__}: {e}); "
                             f"{_FIX}") from e


def load_models(path: str | Path) -> Models:
    """Read a model file and check that it was written for this code's format and feature layout."""
    path = Path(path)
    data = _read(path)
    if "format_version" not in data:
        raise ModelFileError(f"model file {path} has no format_version: not a COUCH model file; {_FIX}")
    version = int(data["format_version"])
    if version != FORMAT_VERSION:
        raise ModelFileError(f"model file {path} has format_version {version}, this code reads format_version "
                             f"{FORMAT_VERSION}; re-export the models with the matching model_export, or use the "
                             "add-on version that wrote the file")
    fingerprint, code_fp = str(data.get("layout_fingerprint", "")), layout_fingerprint()
    if fingerprint != code_fp:
        raise ModelFileError(f"model file {path} was exported for feature layout {fingerprint or '(none)'}, this "
                             f"code's layout (couch_addon/core/features.py) is {code_fp}; retrain and re-export "
                             "the models for this layout")
    try:
        nets: dict[str, Any] = {}
        for net in (str(n) for n in data["networks"]):
            prefix = f"weights/{net}/"
            w = {k[len(prefix):]: data[k].astype(_F32, copy=False) for k in data if k.startswith(prefix)}
            norm = {k: data[f"norm/{net}/{k}"].astype(_F32, copy=False) for k in ("x_mean", "x_std", "y_mean", "y_std")}
            nets[net] = _RUNTIMES[net](json.loads(str(data[f"config/{net}"])), w, norm)
        config = json.loads(str(data["config/export"]))
    except (KeyError, ValueError, IndexError) as e:
        raise ModelFileError(f"model file {path} is incomplete or inconsistent ({type(e).__name__}: {e}); "
                             f"{_FIX}") from e
    return Models(path, nets.get("posenet"), nets.get("controlnet"), nets.get("contactnet"), config,
                  str(data.get("storage_dtype", "float32")))
