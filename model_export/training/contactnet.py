"""ContactNet (paper eq. 4): a conditional VAE that proposes hand contacts on a chair.

    encoder  (condition 515 ⊕ contacts 8) → 256 ELU → 256 ELU → (μ, log σ²) ∈ R^16 × R^16
    decoder  (condition 515 ⊕ z 16)       → 256 ELU → 256 ELU → 8 = 6 contact coordinates + 2 presence logits

condition: the chair-centric occupancy (512) and the chair's extent (3), normalised.
contacts (8): both palms' contacts in the chair frame, hand-major xyz (normalised), then one presence
flag per hand (0/1, never normalised). A hand without a contact has zero raw coordinates; the
encoder sees its normalised coordinates multiplied by the flag, so "absent" always looks the same.

Loss = masked MSE on the coordinates (present hands only) + BCE on the presence logits + β KL.
β = 0.05 by default (untuned, a starting point): the KL term is summed over 16 latent dims while the
reconstruction is a mean over 6 coordinates, so β = 1 would let the prior dominate and pull every
sample towards the mean contact (posterior collapse, low APD in paper section 5.4); β much lower
leaves the posterior far from N(0, I), where run-time samples come from. Tune it on sample APD
and the distance to ground truth contacts. Training samples z; evaluation decodes μ, so the
validation loss is deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from couch_addon.core.features import CONTACTNET_CONDITION, CONTACTNET_CONTACTS
from model_export.training.posenet import mlp

NUM_COORDS = 6


@dataclass
class ContactNetConfig:
    condition_size: int = CONTACTNET_CONDITION.size  # 515
    contacts_size: int = CONTACTNET_CONTACTS.size    # 8
    hidden: tuple[int, ...] = (256, 256)
    latent: int = 16

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)


class ContactNet(nn.Module):
    """forward(condition, contacts) -> (decoded (B, 8), μ (B, latent), log σ² (B, latent))."""

    def __init__(self, config: ContactNetConfig | None = None) -> None:
        super().__init__()
        self.config = c = config or ContactNetConfig()
        self.encoder = mlp((c.condition_size + c.contacts_size, *c.hidden))
        self.to_latent = nn.Linear(c.hidden[-1], 2 * c.latent)
        self.decoder = mlp((c.condition_size + c.latent, *c.hidden, c.contacts_size), final_activation=False)

    def encode(self, condition: torch.Tensor, contacts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        present = contacts[:, NUM_COORDS:]
        coords = contacts[:, :NUM_COORDS] * present.repeat_interleave(3, dim=1)
        mu, logvar = self.to_latent(self.encoder(torch.cat([condition, coords, present], 1))).chunk(2, dim=1)
        return mu, logvar

    def decode(self, condition: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """(B, 8): normalised coordinates (6) and presence logits (2)."""
        return self.decoder(torch.cat([condition, z], 1))

    def forward(self, condition: torch.Tensor, contacts: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mu, logvar = self.encode(condition, contacts)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp() if self.training else mu
        return self.decode(condition, z), mu, logvar

    @torch.no_grad()
    def sample(self, condition: torch.Tensor, n: int, generator: torch.Generator | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """n proposals for one chair (condition (515,) normalised), z ~ N(0, I):
        (normalised coordinates (n, 6), presence probabilities (n, 2))."""
        cond = condition.reshape(1, -1).expand(n, -1)
        z = torch.randn(n, self.config.latent, generator=generator, device=cond.device, dtype=cond.dtype)
        out = self.decode(cond, z)
        return out[:, :NUM_COORDS], torch.sigmoid(out[:, NUM_COORDS:])


class ContactNetLoss:
    """Eq. 4 as a trainer loss: batch holds "condition" (B, 515) and "contacts" (B, 8)."""

    def __init__(self, beta: float = 0.05, presence_weight: float = 1.0) -> None:
        self.beta, self.presence_weight = beta, presence_weight

    def __call__(self, model: nn.Module, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        contacts = batch["contacts"]
        out, mu, logvar = model(batch["condition"], contacts)
        present = contacts[:, NUM_COORDS:]
        mask = present.repeat_interleave(3, dim=1)
        l_coord = ((out[:, :NUM_COORDS] - contacts[:, :NUM_COORDS]).pow(2) * mask).sum() / mask.sum().clamp_min(1.0)
        l_present = F.binary_cross_entropy_with_logits(out[:, NUM_COORDS:], present)
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(1)).mean()
        loss = l_coord + self.presence_weight * l_present + self.beta * kl
        return loss, {"coord": l_coord.item(), "present": l_present.item(), "kl": kl.item()}
