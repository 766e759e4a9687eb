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
from fvla.train.config import LOADER_VIEWS, VIEW_NAMES, ModelConfig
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

    def sample_action_draws(self, batch: dict, draws: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """(draws, B, H, 14): several chunks for the same observations (evaluation's expected chunk)."""
        return torch.stack([self.sample_actions(batch, generator) for _ in range(draws)])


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
        return self.norm(self.blocks(x, src_key_padding_mask=padding))


class FisheyeVLA(Policy):
    def __init__(self, config: ModelConfig = ModelConfig()) -> None:
        super().__init__()
        self.config = config
        d = config.width
        self.view_index = [LOADER_VIEWS.index(v) for v in config.view_list]
        self.vision = VisionEncoder(config)
        if config.vit_checkpoint:
            load_vision_weights(self.vision, Path(config.vit_checkpoint))
        self.view_type = nn.Embedding(len(VIEW_NAMES), d)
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
        # Made last, so that the rest of the policy draws the same initial weights with or
        # without it; with W2 = 0 the two start as one function, and a paired ablation
        # measures what the rays add, not two initialisations.
        self.rays = RayEncoding(d, config.ray_bands, config.ray_hidden) if config.ray_encoding else None

    # -- the context ---------------------------------------------------------------------

    def context(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, C, D) tokens of the views, the instruction and the state; (B, C) True = masked.

        The views are the configured ones (``views``) of the loader's three, or, when the batch
        carries ``view_types`` (B, V) (indices into ``VIEW_NAMES``, as the placement diagnostic's
        candidate views do), all of the batch's views with those types. A view without a valid
        token (an empty slot, a dropped candidate) is not encoded at all."""
        device = self.text_position.device
        if "view_types" in batch:
            pick = slice(None)
            types = batch["view_types"].to(device)
        else:
            pick = self.view_index
            types = torch.tensor(self.view_index, device=device).expand(len(batch["images"]), -1)
        images = batch["images"][:, pick].to(device)  # (B, V, S, S, 3) uint8
        b, v = images.shape[:2]
        valid = batch["token_valid"][:, pick].to(device)  # (B, V, T)
        present = valid.flatten(0, 1).any(dim=1)  # (B V,)
        pixels = images.flatten(0, 1)[present].permute(0, 3, 1, 2).float().div(127.5).sub(1.0)
        tokens = torch.zeros(b * v, valid.shape[-1], self.config.width, device=device)
        if len(pixels):
            tokens[present] = self.vision(pixels, ~valid.flatten(0, 1)[present]).to(tokens.dtype)
        tokens = tokens.unflatten(0, (b, v)) + self.view_type(types)[:, :, None]
        if self.rays is not None:
            tokens = tokens + self.rays(batch["token_rays"][:, pick].to(device).float())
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
        return self.sample_action_draws(batch, 1, generator)[0]

    @torch.no_grad()
    def sample_action_draws(self, batch: dict, draws: int, generator: torch.Generator | None = None,
                            noise: torch.Tensor | None = None) -> torch.Tensor:
        """``noise`` (draws, B, H, 14), when given, replaces the draws from ``generator`` (the
        placement diagnostic gives every condition of a frame the same noise)."""
        context, masked = self.context(batch)  # once: only the noise differs between draws
        b = context.shape[0]
        if noise is None:
            noise = torch.randn((draws, b, self.config.horizon, self.config.action_dim), generator=generator)
        return torch.stack([self.denoise(context, masked, n.to(context.device)) for n in noise])

    def denoise(self, context: torch.Tensor, masked: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Euler steps of the flow from noise ``x`` (B, H, 14) at τ = 1 to a chunk at τ = 0."""
        b = context.shape[0]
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
