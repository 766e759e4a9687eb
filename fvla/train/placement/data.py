"""Windows as the policy's batches: the global view and every candidate view with its rays, the
views padded to one count (padding is invalid), types global / candidate, state and actions
normalised with the dataset's own per-domain statistics. For training, independent Bernoulli
dropout over the candidate views (each kept with ``keep_prob``, or with a probability drawn per
window when it is 0; the global view always), drawn anew every epoch from a seeded generator.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from fvla.dataset.config import DOMAIN_IDS, LoaderConfig
from fvla.dataset.manifest import read_manifest
from fvla.dataset.stats import Normaliser
from fvla.errors import FvlaError
from fvla.files import read_json
from fvla.train.config import VIEW_NAMES
from fvla.train.placement.config import DiagnoseConfig
from fvla.train.placement.windows import WINDOWS_INDEX, read_windows

GLOBAL, CANDIDATE = VIEW_NAMES.index("global"), VIEW_NAMES.index("candidate")


def dropout_mask(n_views: int, keep_prob: float, rng: random.Random) -> np.ndarray:
    """(n_views,) training's views: the global view (first) always, each candidate with
    ``keep_prob``, or with a probability drawn uniformly for this window when it is 0 (then k of
    the n - 1 candidates are kept with probability 1 / n for every k)."""
    p = keep_prob or rng.random()
    keep = np.ones(n_views, bool)
    keep[1:] = [rng.random() < p for _ in range(n_views - 1)]
    return keep


class WindowDataset(IterableDataset):
    def __init__(self, folder: str | Path, dataset: str | Path, split: str, config: DiagnoseConfig = DiagnoseConfig(),
                 dropout: bool = False, shuffle_buffer: int = 0, seed: int = 0) -> None:
        self.folder = Path(folder)
        self.path = self.folder / f"windows-{split}.tar"
        index = read_json(self.folder / WINDOWS_INDEX, f"{self.folder}: no windows; run fvla-train diagnose")
        if split not in index["windows"]:
            raise FvlaError(f"{self.folder}: no {split} windows")
        self.count = int(index["windows"][split])
        self.manifest = read_manifest(dataset)
        self.normaliser = Normaliser(self.manifest["stats"], LoaderConfig().normalisation)
        self.config = config
        self.max_views = 1 + config.max_candidates + len(self.manifest["layout"]["slots"])
        self.dropout = dropout
        self.shuffle_buffer = shuffle_buffer
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return self.count

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info else (0, 1)
        rng = random.Random(self.seed * 7919 + self.epoch * 104729 + worker)
        buffer: list[dict] = []
        for k, window in enumerate(read_windows(self.path)):
            if k % workers != worker:
                continue
            if self.shuffle_buffer <= 1:
                yield self.to_tensors(window, rng)
                continue
            buffer.append(window)
            if len(buffer) >= self.shuffle_buffer:
                j = rng.randrange(len(buffer))
                buffer[j], buffer[-1] = buffer[-1], buffer[j]
                yield self.to_tensors(buffer.pop(), rng)
        rng.shuffle(buffer)
        for window in buffer:
            yield self.to_tensors(window, rng)

    def to_tensors(self, window: dict, rng: random.Random | None = None, keep: np.ndarray | None = None) -> dict:
        """One window's tensors; ``keep`` (V,) bool chooses the views outright (evaluation's
        subsets), else training's dropout or every view."""
        meta = window["meta"]
        v = len(meta["labels"])
        if v > self.max_views:
            raise FvlaError(f"{self.path}: a window with {v} views; these windows were made with more candidates")
        if keep is None:
            keep = dropout_mask(v, self.config.keep_prob, rng) if self.dropout else np.ones(v, bool)
        size = window["images"][0].shape[0]
        images = np.zeros((self.max_views, size, size, 3), np.uint8)
        images[:v] = np.stack(window["images"])
        rays = np.zeros((self.max_views, *window["rays"].shape[1:]), np.float32)
        rays[:v] = window["rays"]
        rays[v:, :, 2] = 1.0  # padding: unit rays, never attended
        valid = np.zeros((self.max_views, window["valid"].shape[1]), bool)
        valid[:v] = window["valid"] & keep[:, None]
        types = np.full(self.max_views, CANDIDATE)
        types[0] = GLOBAL
        domain = meta["domain"]
        return {
            "images": torch.from_numpy(images), "token_rays": torch.from_numpy(rays),
            "token_valid": torch.from_numpy(valid), "view_types": torch.from_numpy(types),
            "state": torch.from_numpy(self.normaliser(domain, "state", window["state"], window["state_mask"])),
            "state_mask": torch.from_numpy(window["state_mask"]),
            "actions": torch.from_numpy(self.normaliser(domain, "actions", window["actions"], window["action_mask"])),
            "action_mask": torch.from_numpy(window["action_mask"]),
            "domain": torch.tensor(DOMAIN_IDS[domain]), "instruction": meta["instruction"],
            "episode": meta["episode"], "frame": torch.tensor(meta["frame"]),
        }
