"""PoseNet f^PN (paper eq. 3): a mixture of experts as in NSM / MANN / SAMP.

    x (B, 3974), normalised ─┬─ I (2048) ─ 2048→256 ELU → 256→64 ELU ──┐
                             ├─ E (1408) ─ 1408→128 ELU → 128→32 ELU ──┤
                             ├─ J,T,G,Phi,C (518) ─────────────────────┤ concat (614)
                             │                                         ▼
                             └─ x[GATING_INDICES] → gating → α (B, K) → 3 expert layers → y (B, 321)

The chair grid I and the ego cylinder E go through small encoders before the experts: fed straight
into 8-10 experts they would hold most of the weights (27 M parameters, 90-180 frames/s in numpy;
DESIGN.md, speed notes). Each expert layer is blended per sample, y = Σ_k α_k (W_k h + b_k), which
is the same function as NSM's "blend the weights, then multiply" but costs one GEMM for all experts
(and is 1.4-2x faster at batch 1 in numpy). Dropout acts on the inputs of every encoder and expert
layer, as in NSM; the gating network gets none by default (its 11 inputs are all essential).

The parameter names here are the export format's names (`model_export/training/export.py`) and the numpy
runtime reads them (`couch_addon/core/nets.py`): rename one, rename all three.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from couch_addon.core.features import GATING_INDICES, POSENET_INPUT, POSENET_OUTPUT


def _default_gating() -> tuple[int, ...]:
    return tuple(int(i) for i in GATING_INDICES)


@dataclass
class PoseNetConfig:
    """Every size of the network; the defaults are the shipped model (about 3.2 M parameters)."""

    input_size: int = POSENET_INPUT.size
    output_size: int = POSENET_OUTPUT.size
    i_range: tuple[int, int] = (POSENET_INPUT.slice("I").start, POSENET_INPUT.slice("I").stop)
    e_range: tuple[int, int] = (POSENET_INPUT.slice("E").start, POSENET_INPUT.slice("E").stop)
    gating_indices: tuple[int, ...] = field(default_factory=_default_gating)
    num_experts: int = 8
    expert_hidden: tuple[int, ...] = (256, 256)   # hidden widths; the experts have len + 1 layers
    gating_hidden: tuple[int, ...] = (32, 32)
    i_encoder: tuple[int, ...] = (256, 64)
    e_encoder: tuple[int, ...] = (128, 32)
    dropout: float = 0.3
    gating_dropout: float = 0.0

    def __post_init__(self) -> None:
        # JSON round trips give lists; keep tuples so configs compare equal.
        for name in ("i_range", "e_range", "gating_indices", "expert_hidden", "gating_hidden", "i_encoder",
                     "e_encoder"):
            setattr(self, name, tuple(int(v) for v in getattr(self, name)))
        (i0, i1), (e0, e1) = self.i_range, self.e_range
        if not (0 <= i0 < i1 <= self.input_size and 0 <= e0 < e1 <= self.input_size and (i1 <= e0 or e1 <= i0)):
            raise ValueError(f"I {self.i_range} and E {self.e_range} must be disjoint ranges of the input")

    @property
    def rest_indices(self) -> list[int]:
        """Input indices that bypass the encoders (J, T, G, Phi, C), in input order."""
        (i0, i1), (e0, e1) = self.i_range, self.e_range
        return [k for k in range(self.input_size) if not (i0 <= k < i1 or e0 <= k < e1)]

    @property
    def expert_input_size(self) -> int:
        return len(self.rest_indices) + self.i_encoder[-1] + self.e_encoder[-1]


def mlp(sizes: list[int] | tuple[int, ...], dropout: float = 0.0, final_activation: bool = True) -> nn.Sequential:
    """Linear layers with ELU between (and after the last one when `final_activation`), dropout on each input."""
    layers: list[nn.Module] = []
    for k, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        layers.append(nn.Linear(n_in, n_out))
        if final_activation or k < len(sizes) - 2:
            layers.append(nn.ELU())
    return nn.Sequential(*layers)


class ExpertLinear(nn.Module):
    """K linear maps blended per sample: y_b = Σ_k α_bk (W_k h_b + b_k). weight (K, out, in), bias (K, out)."""

    def __init__(self, num_experts: int, n_in: int, n_out: int) -> None:
        super().__init__()
        bound = math.sqrt(6.0 / (n_in + n_out))  # NSM's uniform Glorot init, per expert
        self.weight = nn.Parameter(torch.empty(num_experts, n_out, n_in).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.zeros(num_experts, n_out))

    def forward(self, h: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        k, n_out, n_in = self.weight.shape
        # All experts in one GEMM: (B, in) @ (in, K*out) -> (B, K, out), then blend with α.
        y = (h @ self.weight.reshape(k * n_out, n_in).t()).view(-1, k, n_out)
        return torch.bmm(alpha.unsqueeze(1), y).squeeze(1) + alpha @ self.bias


class PoseNet(nn.Module):
    """x (B, input_size) normalised -> y (B, output_size) normalised."""

    def __init__(self, config: PoseNetConfig | None = None) -> None:
        super().__init__()
        self.config = c = config or PoseNetConfig()
        i_size = c.i_range[1] - c.i_range[0]
        e_size = c.e_range[1] - c.e_range[0]
        self.i_encoder = mlp((i_size, *c.i_encoder), c.dropout)
        self.e_encoder = mlp((e_size, *c.e_encoder), c.dropout)
        self.gating = mlp((len(c.gating_indices), *c.gating_hidden, c.num_experts), c.gating_dropout,
                          final_activation=False)
        sizes = (c.expert_input_size, *c.expert_hidden, c.output_size)
        self.experts = nn.ModuleList(ExpertLinear(c.num_experts, a, b) for a, b in zip(sizes[:-1], sizes[1:],
                                                                                      strict=True))
        self.dropout = nn.Dropout(c.dropout)
        self.register_buffer("rest_index", torch.tensor(c.rest_indices), persistent=False)
        self.register_buffer("gating_index", torch.tensor(c.gating_indices), persistent=False)

    def gate(self, x: torch.Tensor) -> torch.Tensor:
        """Expert weights α (B, K), summing to 1."""
        return torch.softmax(self.gating(x.index_select(1, self.gating_index)), dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c = self.config
        alpha = self.gate(x)
        h = torch.cat([x.index_select(1, self.rest_index),
                       self.i_encoder(x[:, c.i_range[0]:c.i_range[1]]),
                       self.e_encoder(x[:, c.e_range[0]:c.e_range[1]])], dim=1)
        for k, layer in enumerate(self.experts):
            h = layer(self.dropout(h), alpha)
            if k < len(self.experts) - 1:
                h = F.elu(h)
        return h


def posenet_loss(model: nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """The paper's plain MSE on the normalised outputs; batch holds "x" (B, 3974) and "y" (B, 321)."""
    return F.mse_loss(model(batch["x"]), batch["y"])


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
