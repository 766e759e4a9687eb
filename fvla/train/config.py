"""The policy's and the training's settings, with small defaults that train on a CPU here and
named configurations for the paper's ablations that are choices of the policy's inputs."""

from __future__ import annotations

from dataclasses import dataclass, replace

LOADER_VIEWS = ("global", "local0", "local1")  # the loader's views, in its order
VIEW_NAMES = LOADER_VIEWS + ("candidate",)  # the view types; "candidate": the placement diagnostic's crops


@dataclass(frozen=True)
class ModelConfig:
    width: int = 128  # the tokens' width D
    vit_depth: int = 3
    vit_heads: int = 4
    patch_px: int = 14  # 224 / 14 = 16x16 = 256 tokens per view, as the shards' rays
    image_px: int = 224
    ray_encoding: bool = True  # the ray residual h + e(r) on every visual token
    ray_bands: int = 4  # L, the Fourier bands of γ(r)
    ray_hidden: int = 256
    views: str = "global,local0,local1"  # which views enter: "global" is the global-only ablation
    text_tokens: int = 48
    expert_depth: int = 3  # the flow-matching action expert's layers
    denoise_steps: int = 10  # Euler steps from noise to a chunk at inference
    horizon: int = 30
    action_dim: int = 14
    state_dim: int = 20
    vit_checkpoint: str = ""  # a local torch file of the vision encoder's weights ("" = random init)

    def __post_init__(self) -> None:
        if self.image_px % self.patch_px:
            raise ValueError(f"image_px ({self.image_px}) must be a multiple of patch_px ({self.patch_px})")
        if self.width % self.vit_heads:
            raise ValueError(f"width ({self.width}) must be a multiple of vit_heads ({self.vit_heads})")
        unknown = set(self.view_list) - set(LOADER_VIEWS)
        if unknown or not self.view_list:
            raise ValueError(f"views must name some of {', '.join(LOADER_VIEWS)}, got {self.views!r}")
        if self.denoise_steps < 1:
            raise ValueError("denoise_steps must be at least 1")

    @property
    def view_list(self) -> tuple[str, ...]:
        return tuple(v.strip() for v in self.views.split(",") if v.strip())


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 2000
    batch_size: int = 16
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup_steps: int = 100  # linear warm-up, then cosine decay to lr_min_ratio * lr
    lr_min_ratio: float = 0.1
    grad_clip: float = 1.0
    ema_decay: float = 0.999  # the weights evaluated and deployed
    seed: int = 0
    workers: int = 2  # loader workers
    shuffle_buffer: int = 1000
    log_every: int = 10
    checkpoint_every: int = 200
    precision: str = "auto"  # "auto": bf16 autocast on a GPU, fp32 on the CPU; or "fp32", "bf16"

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.checkpoint_every < 1 or self.log_every < 1:
            raise ValueError("steps, batch_size, checkpoint_every and log_every must be at least 1")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"precision must be auto, fp32 or bf16, got {self.precision!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must lie in [0, 1), got {self.ema_decay}")


@dataclass(frozen=True)
class Named:
    """A named configuration: the policy's settings and what the shards must have been built
    with (settings of ``dataset_config`` or ``render_config`` in the manifest)."""

    model: ModelConfig
    shards: tuple[tuple[str, object], ...] = (("view_rule", "focal"),)

    def unmet(self, manifest: dict) -> list[str]:
        """The shard settings this configuration needs that the manifest's shards lack."""
        built = {**manifest.get("render_config", {}), **manifest.get("dataset_config", {})}
        return [f"{k}={v} (built with {built.get(k, 'its default')})" for k, v in self.shards if built.get(k) != v]


# The paper's ablations. The policy's own (no ray encoding, global view only) change the model;
# those of the views (no motion lead, random or object-centred crops, a front camera) change how
# the shards were rendered: build them with `fvla-dataset run|build --set NAME=VALUE` as listed.
NAMED = {
    "fisheye-vla": Named(ModelConfig()),
    "no-ray-encoding": Named(replace(ModelConfig(), ray_encoding=False)),
    "global-only": Named(replace(ModelConfig(), views="global")),
    "no-motion-lead": Named(ModelConfig(), (("view_rule", "focal"), ("tau_s", 0.0), ("beta", 0.0))),
    "random-crops": Named(ModelConfig(), (("view_rule", "random"),)),
    "object-crops": Named(ModelConfig(), (("view_rule", "object"),)),
    "front-camera": Named(replace(ModelConfig(), views="global"), (("view_rule", "front"),)),
}
