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

Shifted contacts (`contact_shift` > 0, training only): each window's contacts move by a random
offset (uniform, up to `contact_shift` metres per axis, in the root frame) and the recorded palms
move with them as far as the hand is on its way (its phase): palm + delta * phi. Inputs and targets
stay consistent (h~ and h+ both lose delta * (1 - phi)), and the plan can only end on the contact
by reading where the contact is. Without it the plan follows a 10 cm shift of the contact by
0.3-0.6 of the shift (the palm's own history predicts the rest).

A palm off its contact (`palm_noise` > 0, training only): in the recording the palm is always where
the plan put it, but at run time PoseNet lags, and a palm held 7 cm off a moved contact made the
LSTM plan a release instead of the last 7 cm (closed loop, hold-position response 0.58 against
PoseNet's 0.85 given a perfect plan). In a share of the windows (`noise_probability`) each active
hand's palm in the input line h~ is displaced by a constant offset (uniform, up to `palm_noise`
metres per axis) while the target plan h+ stays the recorded one, which ends on the contact: the
plan must bring a displaced palm back. L_reg is measured against the undisplaced line. Measured
(session 5, 30 epochs at 0.10 m from the shift-trained ControlNet): the hold-position response
did not improve (0.55 against 0.58 on 6 scenes): in the failing holds ControlNet already plans
onto the contact and PoseNet keeps the palm off it, so it is off by default.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from couch_addon.core.features import CONTROLNET_INPUT, CONTROLNET_OUTPUT

NUM_KEYS = 7
WINDOW_KEYS = 13                             # phi over the 13-key window; the pivot (now) is key 6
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
                 y_mean: torch.Tensor | None = None, y_std: torch.Tensor | None = None,
                 contact_shift: float = 0.0, shift_probability: float = 0.75, palm_noise: float = 0.0,
                 noise_probability: float = 0.5, seed: int = 0) -> None:
        self.palm_noise, self.noise_probability = palm_noise, noise_probability
        self.reg_weight, self.pos_weight, self.phase_weight = reg_weight, pos_weight, phase_weight
        self.stats = [None if s is None else torch.as_tensor(s, dtype=torch.float32) for s in
                      (x_mean, x_std, y_mean, y_std)]
        self.contact_shift, self.shift_probability = contact_shift, shift_probability
        self.gen = torch.Generator().manual_seed(seed)

    def shifted(self, x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x, y (normalised) with each window's contacts moved (see the module docstring)."""
        x_mean, x_std, y_mean, y_std = self.stats
        if x_std is None or y_std is None or y_mean is None or x_mean is None:
            raise ValueError("shifted contacts need the normalisation stats")
        b, t = x.shape[:2]
        delta = (2 * torch.rand(b, 1, 2, 1, 3, generator=self.gen) - 1) * self.contact_shift
        delta = delta * (torch.rand(b, 1, 2, 1, 1, generator=self.gen) < self.shift_probability)
        phase_x = slice(LINE.stop, LINE.stop + 2 * WINDOW_KEYS)
        phi_now = self._metres(x, x_mean, x_std, phase_x).view(b, t, 2, WINDOW_KEYS)[..., WINDOW_KEYS // 2]
        phase_y = slice(POS.stop, POS.stop + 2 * NUM_KEYS)
        phi_keys = self._metres(y, y_mean, y_std, phase_y).view(b, t, 2, NUM_KEYS)
        on = mask[..., None, None]                                                   # (B, T, 2, 1, 1)
        u = torch.linspace(1.0, 0.0, NUM_KEYS)[None, None, None, :, None]
        line_shift = delta * (1 - phi_now.clamp(0, 1))[..., None, None] * u * on     # (B, T, 2, 7, 3)
        plan_shift = delta * (1 - phi_keys.clamp(0, 1))[..., None] * on
        x, y = x.clone(), y.clone()
        x[..., LINE] -= line_shift.reshape(b, t, -1) / x_std[LINE]
        y[..., POS] -= plan_shift.reshape(b, t, -1) / y_std[POS]
        return x, y

    def palm_displaced(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """x (normalised) with each active palm of a chosen window displaced from where the
        recording has it (see the module docstring): the line's key k moves by offset * (1 - k/6)."""
        x_std = self.stats[1]
        if x_std is None:
            raise ValueError("a displaced palm needs the normalisation stats")
        b, t = x.shape[:2]
        offset = (2 * torch.rand(b, 1, 2, 1, 3, generator=self.gen) - 1) * self.palm_noise
        offset = offset * (torch.rand(b, 1, 1, 1, 1, generator=self.gen) < self.noise_probability)
        u = torch.linspace(1.0, 0.0, NUM_KEYS)[None, None, None, :, None]
        move = offset * u * mask[..., None, None]                                     # (B, T, 2, 7, 3)
        x = x.clone()
        x[..., LINE] += move.reshape(b, t, -1) / x_std[LINE].to(x.device)
        return x

    def _metres(self, v: torch.Tensor, mean: torch.Tensor | None, std: torch.Tensor | None, sl: slice) -> torch.Tensor:
        v = v[..., sl]
        if std is not None:
            v = v * std[sl].to(v.device)
        if mean is not None:
            v = v + mean[sl].to(v.device)
        return v

    def __call__(self, model: nn.Module, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        x, y = batch["x"], batch["y"]
        b, t = x.shape[:2]
        mask = batch["mask"].to(x.dtype)
        if mask.dim() == 2:
            mask = mask[:, None, :].expand(b, t, 2)
        if self.contact_shift > 0 and model.training:
            x, y = self.shifted(x, y, mask)
        x_line = x                                   # the recorded line, for L_reg
        if self.palm_noise > 0 and model.training:
            x = self.palm_displaced(x, mask)
        pred, _ = model(x)
        if "valid" in batch:
            mask = mask * batch["valid"].to(pred.dtype)[..., None]
        n_on = mask.sum().clamp_min(1.0)
        # Hand-major blocks: (B, T, hand, ...).
        err_pos = (pred[..., POS] - y[..., POS]).view(b, t, 2, -1).pow(2).mean(-1)
        phase = slice(POS.stop, POS.stop + 2 * NUM_KEYS)
        err_phase = (pred[..., phase] - y[..., phase]).view(b, t, 2, NUM_KEYS).pow(2).mean(-1)
        x_mean, x_std, y_mean, y_std = self.stats
        diff = self._metres(pred, y_mean, y_std, POS) - self._metres(x_line, x_mean, x_std, LINE)
        diff = diff.view(b, t, 2, NUM_KEYS, 3)
        dist = (diff.pow(2).sum(-1) + 1e-8).sqrt().mean(-1)  # eps: finite gradient where they coincide
        l_pos = (err_pos * mask).sum() / n_on
        l_phase = (err_phase * mask).sum() / n_on
        l_reg = (dist * mask).sum() / n_on
        loss = self.pos_weight * l_pos + self.phase_weight * l_phase + self.reg_weight * l_reg
        return loss, {"pos": l_pos.item(), "phase": l_phase.item(), "reg": l_reg.item()}
