"""ControlNet f^CN (paper eqs. 1-2): an LSTM that plans the hands' next second.

    (h~_i (42), phi_i (26)) = x_i (68) ─ LSTM 128 ─ Linear ─> C+_{i+1} = (h+ (42), phi+ (14))

Both h~ (7 points on the line from each palm to its contact) and h+ (the palms at the 7 control keys)
are hand positions relative to the contacts, hand-major: values 0-20 the left hand (7 keys x xyz),
21-41 the right; phases 0-6 left, 7-13 right (`features.control_block`, `hand_line_block`).

At run time the LSTM starts from a zero state when the control switches on and then steps one frame
at a time (`couch_addon/core/nets.py`); training windows start from a zero state too.

Loss (eq. 2), on the normalised outputs except the regulariser:
    λ1 MSE(h+, ĥ+) + λ2 MSE(phi+, ^phi+) + λ3 L_reg,  L_reg = ‖h+ − h~‖
L_reg compares two differently normalised blocks, so it is measured in metres (the loss
de-normalises both with the stats it is given) as the mean distance over keys of each predicted
palm position to its line point. A hand without a contact (mask 0, targets zero) adds nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from couch_addon.core.features import CONTROLNET_INPUT, CONTROLNET_OUTPUT

NUM_KEYS = 7
POS = CONTROLNET_OUTPUT.slice("h_future")    # 0:42 of the output
LINE = CONTROLNET_INPUT.slice("h_line")      # 0:42 of the input

State = tuple[torch.Tensor, torch.Tensor]    # (h, c), each (layers, B, hidden), as nn.LSTM


@dataclass
class ControlNetConfig:
    input_size: int = CONTROLNET_INPUT.size    # 68
    output_size: int = CONTROLNET_OUTPUT.size  # 56
    hidden: int = 128
    layers: int = 1


class ControlNet(nn.Module):
    """x (B, T, 68) normalised, optional state -> (y (B, T, 56) normalised, final state)."""

    def __init__(self, config: ControlNetConfig | None = None) -> None:
        super().__init__()
        self.config = c = config or ControlNetConfig()
        self.lstm = nn.LSTM(c.input_size, c.hidden, num_layers=c.layers, batch_first=True)
        self.head = nn.Linear(c.hidden, c.output_size)

    def forward(self, x: torch.Tensor, state: State | None = None) -> tuple[torch.Tensor, State]:
        h, state = self.lstm(x, state)
        return self.head(h), state


class ControlNetLoss:
    """Eq. 2 as a trainer loss: batch holds "x" (B, T, 68), "y" (B, T, 56) (normalised) and "mask"
    (B, T, 2) or (B, 2) per-hand contact flags; an optional "valid" (B, T) marks padded frames.

    x_mean/x_std/y_mean/y_std are the stats the batch was normalised with (full 68/56 vectors); without
    them L_reg is taken on the normalised values as given.
    """

    def __init__(self, reg_weight: float = 0.1, pos_weight: float = 1.0, phase_weight: float = 1.0,
                 x_mean: torch.Tensor | None = None, x_std: torch.Tensor | None = None,
                 y_mean: torch.Tensor | None = None, y_std: torch.Tensor | None = None) -> None:
        self.reg_weight, self.pos_weight, self.phase_weight = reg_weight, pos_weight, phase_weight
        self.stats = [None if s is None else torch.as_tensor(s, dtype=torch.float32) for s in
                      (x_mean, x_std, y_mean, y_std)]

    def _metres(self, v: torch.Tensor, mean: torch.Tensor | None, std: torch.Tensor | None, sl: slice) -> torch.Tensor:
        v = v[..., sl]
        if std is not None:
            v = v * std[sl].to(v.device)
        if mean is not None:
            v = v + mean[sl].to(v.device)
        return v

    def __call__(self, model: nn.Module, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        x, y = batch["x"], batch["y"]
        pred, _ = model(x)
        b, t = x.shape[:2]
        mask = batch["mask"].to(pred.dtype)
        if mask.dim() == 2:
            mask = mask[:, None, :].expand(b, t, 2)
        if "valid" in batch:
            mask = mask * batch["valid"].to(pred.dtype)[..., None]
        n_on = mask.sum().clamp_min(1.0)
        # Hand-major blocks: (B, T, hand, ...).
        err_pos = (pred[..., POS] - y[..., POS]).view(b, t, 2, -1).pow(2).mean(-1)
        phase = slice(POS.stop, POS.stop + 2 * NUM_KEYS)
        err_phase = (pred[..., phase] - y[..., phase]).view(b, t, 2, NUM_KEYS).pow(2).mean(-1)
        x_mean, x_std, y_mean, y_std = self.stats
        diff = self._metres(pred, y_mean, y_std, POS) - self._metres(x, x_mean, x_std, LINE)
        diff = diff.view(b, t, 2, NUM_KEYS, 3)
        dist = (diff.pow(2).sum(-1) + 1e-8).sqrt().mean(-1)  # eps: finite gradient where they coincide
        l_pos = (err_pos * mask).sum() / n_on
        l_phase = (err_phase * mask).sum() / n_on
        l_reg = (dist * mask).sum() / n_on
        loss = self.pos_weight * l_pos + self.phase_weight * l_phase + self.reg_weight * l_reg
        return loss, {"pos": l_pos.item(), "phase": l_phase.item(), "reg": l_reg.item()}
