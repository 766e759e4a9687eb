"""The dataset stage's settings, with the paper's defaults (Sec. "Experimental Setup")."""

from __future__ import annotations

import os
from dataclasses import dataclass

from fvla.collect.raw import DOMAINS

DOMAIN_IDS = {domain: k for k, domain in enumerate(DOMAINS)}  # a sample's domain as a number: human 0, robot 1

ACTION_MODES = ("relative", "per_step")
IMAGE_FORMATS = ("jpg", "png")
NORMALISATIONS = ("quantile", "mean_std", "none")
VIEW_RULES = ("focal", "random", "object", "front")  # see placement.py
RUN_SETTINGS = ("workers", "decode_threads")  # how a build runs, not what it makes: kept out of the manifest


@dataclass(frozen=True)
class DatasetConfig:
    """What a sample holds and how shards are cut. Load from JSON, override with ``--set``."""

    horizon: int = 30  # H, the action chunk's length in steps (1 s at 30 Hz)
    action_rate_hz: float = 30.0  # the chunk's steps per second (the paper's 30 Hz control): a camera at
    # a whole multiple of it (60, 90, 120 fps) gives a step every k-th frame; 0: a step per frame
    action_mode: str = "relative"  # "relative": step k against the pose at t; "per_step": against step k-1
    arm_slots: str = "left,right"  # gripper (human) or arm (robot) names, in the action's slot order
    frame_stride: int = 1  # every k-th frame is a sample
    image_format: str = "jpg"  # the views in the shards: "jpg" or "png" (lossless)
    jpeg_quality: int = 95
    shard_target_mb: float = 256.0  # a shard is closed once it reaches this size
    val_fraction: float = 0.1  # of the episodes, by a hash of their id: deterministic, order-free
    split_salt: str = "fvla"  # change it to draw another split
    robot_max_gap_s: float = 0.1  # robot samples further apart are not interpolated across
    view_rule: str = "focal"  # where local views look: "focal" (the method), "random", "object", "front" (placement.py)
    front_fov_deg: float = 90.0  # the front-camera baseline's field of view (view_rule=front)
    workers: int = 0  # episodes rendered in parallel processes; 0: one per two cores (a decoder keeps two busy)
    decode_threads: int = 0  # FFmpeg's frame threads per episode; 0: three per core of its share. Decoding
    # bounds the build, and with more frames in flight the cores stay busy while each waits on its
    # reference frame: 6 on 2 cores built 1944² video 6% faster than FFmpeg's own 3

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.frame_stride < 1 or self.workers < 0 or self.decode_threads < 0:
            raise ValueError("horizon and frame_stride must be at least 1, workers and decode_threads at least 0")
        if not self.action_rate_hz >= 0:
            raise ValueError(f"action_rate_hz must be positive, or 0 for a step per frame; got {self.action_rate_hz}")
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {self.action_mode!r}")
        if self.image_format not in IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {IMAGE_FORMATS}, got {self.image_format!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must lie in [1, 100], got {self.jpeg_quality}")
        if not self.shard_target_mb > 0:
            raise ValueError(f"shard_target_mb must be positive, got {self.shard_target_mb}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must lie in [0, 1), got {self.val_fraction}")
        if self.view_rule not in VIEW_RULES:
            raise ValueError(f"view_rule must be one of {VIEW_RULES}, got {self.view_rule!r}")
        if not 0.0 < self.front_fov_deg < 180.0:
            raise ValueError(f"front_fov_deg must lie in (0, 180), got {self.front_fov_deg}")
        if len(self.slots) != 2 or len(set(self.slots)) != 2:
            raise ValueError(f"arm_slots must name two different slots (left,right), got {self.arm_slots!r}")

    @property
    def processes(self) -> int:
        return self.workers or max(1, (os.cpu_count() or 2) // 2)

    @property
    def decoder_threads(self) -> int:
        return self.decode_threads or 3 * max(1, (os.cpu_count() or 1) // self.processes)

    @property
    def slots(self) -> tuple[str, ...]:
        return tuple(s.strip() for s in self.arm_slots.split(",") if s.strip())


@dataclass(frozen=True)
class LoaderConfig:
    """How the torch loader reads shards."""

    normalisation: str = "quantile"  # pi0.5's: q01/q99 to [-1, 1]; or "mean_std"; or "none"
    shuffle_buffer: int = 1000  # samples held for shuffling (0: shard order)
    seed: int = 0
    jitter_direction_deg: float = 0.0  # > 0: re-render local views from the raw frames, centre jittered
    jitter_focal: float = 0.0  # relative focal jitter (log-normal sigma) for the re-rendering

    def __post_init__(self) -> None:
        if self.normalisation not in NORMALISATIONS:
            raise ValueError(f"normalisation must be one of {NORMALISATIONS}, got {self.normalisation!r}")
        if self.shuffle_buffer < 0 or self.jitter_direction_deg < 0 or self.jitter_focal < 0:
            raise ValueError("shuffle_buffer and the jitters must be non-negative")
