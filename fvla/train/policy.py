"""Policies: the interface that training, evaluation and the deployment loop use, and the
built-in VLA-style policy.

A policy takes an observation (the loader's batch: ``images`` uint8 (B, 3, S, S, 3), their
``token_rays`` (B, 3, T, 3) and ``token_valid``, ``state`` (B, 20) and ``state_mask``,
``instruction`` strings) and gives a chunk of normalised actions (B, H, 14); with ``actions`` and
``action_mask`` in the batch it also gives its training loss.

:class:`FisheyeVLA`: a ViT over each view (14x14 patches, a position embedding shared by the
views, a view-type embedding), the ray residual of :mod:`fvla.train.rays` on every visual token,
byte tokens of the instruction and a state token, all one context; a flow-matching action expert
(as pi0 / pi0.5) that cross-attends to it and predicts the velocity that carries noise to the
chunk: ``x_τ = τ ε + (1 − τ) a``, target ``ε − a``, τ drawn from Beta(1.5, 1); at inference Euler
steps from τ = 1 to 0 (``denoise_steps``). Tokens outside the valid field and the views of an empty
slot are masked out of attention.
"""

from __future__ import annotations

import abc
import math
from pathlib import Path

import torch
from torch import nn

from fvla.errors import FvlaError
from fvla.train.config import VIEW_NAMES, ModelConfig
from fvla.train.rays import RayEncoding
from fvla.train.tokenizer import VOCAB, tokenize


class Policy(nn.Module, abc.ABC):
    """What training, evaluation and deployment call."""

    config: ModelConfig

    @abc.abstractmethod
    def loss(self, batch: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        """The training loss of a batch with ``actions`` and ``action_mask``."""

    @abc.abstractmethod
    def sample_actions(self, batch: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, H, 14) normalised actions for the batch's observations."""


def timestep_embedding(tau: torch.Tensor, width: int) -> torch.Tensor:
    """Sinusoidal features of τ in [0, 1] (B,) -> (B, width)."""
    half = width // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=tau.device) / half)
    angles = tau[:, None] * 1000.0 * freqs[None]
    return torch.cat((torch.sin(angles), torch.cos(angles)), dim=-1)


class VisionEncoder(nn.Module):
    """A ViT over one view's patches (no class token: every patch is a token)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d = config.width
        self.patch = nn.Conv2d(3, d, config.patch_px, stride=config.patch_px)
        tokens = (config.image_px // config.patch_px) ** 2
        self.position = nn.Parameter(torch.randn(1, tokens, d) * 0.02)
        layer = nn.TransformerEncoderLayer(d, config.vit_heads, 4 * d, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, config.vit_depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)

    def forward(self, images: torch.Tensor, padding: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) float images in [-1, 1], (N, T) True where a token is masked -> (N, T, D)."""
        x = self.patch(images).flatten(2).transpose(1, 2) + self.position
        # A view with every token masked (an empty slot) would make attention NaN: let its
        # tokens see themselves; the context mask drops them afterwards anyway.
        everything = padding.all(dim=1, keepdim=True)
        return self.norm(self.blocks(x, src_key_padding_mask=padding & ~everything))


class FisheyeVLA(Policy):
    def __init__(self, config: ModelConfig = ModelConfig()) -> None:
        super().__init__()
        self.config = config
        d = config.width
        self.view_index = [VIEW_NAMES.index(v) for v in config.view_list]
        self.vision = VisionEncoder(config)
        if config.vit_checkpoint:
            load_vision_weights(self.vision, Path(config.vit_checkpoint))
        self.view_type = nn.Embedding(len(VIEW_NAMES), d)
        self.rays = RayEncoding(d, config.ray_bands, config.ray_hidden) if config.ray_encoding else None
        self.text = nn.Embedding(VOCAB, d)
        self.text_position = nn.Parameter(torch.randn(1, config.text_tokens, d) * 0.02)
        self.state_in = nn.Linear(2 * config.state_dim, d)
        self.action_in = nn.Linear(config.action_dim, d)
        self.time_in = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.action_position = nn.Parameter(torch.randn(1, config.horizon, d) * 0.02)
        layer = nn.TransformerDecoderLayer(d, config.vit_heads, 4 * d, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.expert = nn.TransformerDecoder(layer, config.expert_depth)
        self.action_out = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, config.action_dim))

    # -- the context ---------------------------------------------------------------------

    def context(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, C, D) tokens of the views, the instruction and the state; (B, C) True = masked."""
        device = self.text_position.device
        images = batch["images"][:, self.view_index].to(device)  # (B, V, S, S, 3) uint8
        b, v = images.shape[:2]
        pixels = images.permute(0, 1, 4, 2, 3).flatten(0, 1).float().div(127.5).sub(1.0)
        valid = batch["token_valid"][:, self.view_index].to(device)  # (B, V, T)
        tokens = self.vision(pixels, ~valid.flatten(0, 1)).unflatten(0, (b, v))
        tokens = tokens + self.view_type(torch.tensor(self.view_index, device=device))[None, :, None]
        if self.rays is not None:
            tokens = tokens + self.rays(batch["token_rays"][:, self.view_index].to(device).float())
        ids, real = tokenize(list(batch["instruction"]), self.config.text_tokens)
        text = self.text(ids.to(device)) + self.text_position
        state = torch.cat((batch["state"].to(device).float(), batch["state_mask"].to(device).float()), dim=-1)
        state_token = self.state_in(state)[:, None]
        context = torch.cat((tokens.flatten(1, 2), text, state_token), dim=1)
        masked = torch.cat((~valid.flatten(1, 2), ~real.to(device), torch.zeros(b, 1, dtype=torch.bool, device=device)), 1)
        return context, masked

    def velocity(self, x: torch.Tensor, tau: torch.Tensor, context: torch.Tensor, masked: torch.Tensor) -> torch.Tensor:
        h = self.action_in(x) + self.action_position + self.time_in(timestep_embedding(tau, self.config.width))[:, None]
        return self.action_out(self.expert(h, context, memory_key_padding_mask=masked))

    # -- the interface -------------------------------------------------------------------

    def loss(self, batch: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        context, masked = self.context(batch)
        mask = batch["action_mask"].to(context.device).float()
        actions = batch["actions"].to(context.device).float() * mask  # what the mask hides is zero, in and out
        b = actions.shape[0]
        noise = torch.randn(actions.shape, generator=generator, device="cpu").to(context.device)
        tau = (_beta_sample(b, generator) * 0.999 + 0.001).to(context.device)
        x = tau[:, None, None] * noise + (1.0 - tau[:, None, None]) * actions
        error = (self.velocity(x, tau, context, masked) - (noise - actions)) ** 2
        return (error * mask).sum() / mask.sum().clamp(min=1.0)

    @torch.no_grad()
    def sample_actions(self, batch: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        context, masked = self.context(batch)
        b = context.shape[0]
        x = torch.randn((b, self.config.horizon, self.config.action_dim), generator=generator).to(context.device)
        steps = self.config.denoise_steps
        for k in range(steps):
            tau = torch.full((b,), 1.0 - k / steps, device=context.device)
            x = x - self.velocity(x, tau, context, masked) / steps
        return x


def _beta_sample(n: int, generator: torch.Generator | None) -> torch.Tensor:
    """Beta(1.5, 1) from a seeded generator (torch's distributions take none): its inverse CDF
    is u^(1/1.5)."""
    return torch.rand(n, generator=generator) ** (1.0 / 1.5)


def load_vision_weights(encoder: VisionEncoder, path: Path) -> None:
    """A vision encoder's weights from a local torch file (a state dict of this encoder)."""
    if not path.exists():
        raise FvlaError(f"{path}: no such vision checkpoint; give a local file (nothing is downloaded) "
                        "or leave vit_checkpoint empty for a random init")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        encoder.load_state_dict(state.get("vision", state))
    except (RuntimeError, ValueError, KeyError, AttributeError) as exc:
        raise FvlaError(f"{path}: not this vision encoder's weights ({str(exc).splitlines()[0]})") from None
