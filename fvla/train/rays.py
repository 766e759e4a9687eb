"""The spherical ray encoding (the paper's Eq. 2): ``h' = h + e(r)``, ``e(r) = W2 σ(W1 γ(r))``.

``γ(r)`` is the unit source ray of a token followed by sin and cos of ``2^k π r`` for
k = 0..L-1 (L = 4: 3 + 2·3·4 = 27 numbers). One network serves every view, global and local, so
a direction gets the same code wherever it appears; ``W2`` starts at zero so that a pretrained
encoder's features are unchanged at the start of training.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def fourier_features(rays: torch.Tensor, bands: int) -> torch.Tensor:
    """γ(r): (..., 3) unit rays to (..., 3 + 6 L)."""
    scales = (2.0 ** torch.arange(bands, dtype=rays.dtype, device=rays.device)) * math.pi
    angles = rays[..., None, :] * scales[:, None]  # (..., L, 3)
    return torch.cat((rays, torch.sin(angles).flatten(-2), torch.cos(angles).flatten(-2)), dim=-1)


class RayEncoding(nn.Module):
    """e(r), added to the visual tokens; ``bands`` is L, ``width`` the tokens' width."""

    def __init__(self, width: int, bands: int = 4, hidden: int = 256) -> None:
        super().__init__()
        self.bands = bands
        self.w1 = nn.Linear(3 + 6 * bands, hidden)
        self.w2 = nn.Linear(hidden, width)
        nn.init.zeros_(self.w2.weight)  # e(r) = 0 at the start: the encoder's features unchanged
        nn.init.zeros_(self.w2.bias)

    def forward(self, rays: torch.Tensor) -> torch.Tensor:
        return self.w2(nn.functional.gelu(self.w1(fourier_features(rays, self.bands))))
