"""The torch loader: an IterableDataset over a dataset's shards.

Shards are split across distributed ranks and loader workers (by shard when there are enough,
else by sample), read in a seeded order that changes with :meth:`ShardDataset.set_epoch`, mixed in
a shuffle buffer, normalised per domain with the manifest's statistics, and handed on as tensors:

=================  =====================  ===============================================
``images``         uint8 (3, S, S, 3)     global, local0, local1; RGB, channels last (as openpi)
``token_rays``     float32 (3, T, 3)      unit rays of the views' tokens, camera frame
``token_valid``    bool (3, T)            the token looks inside the valid field (and its slot is present)
``view_geometry``  float32 (2, 5)         per local view: direction, focal px, size px
``state``          float32 (20,)          normalised; ``state_mask`` bool (20,)
``actions``        float32 (H, 14)        normalised; ``action_mask`` bool (H, 14)
``domain``         int64                  0 human, 1 robot
``instruction``, ``episode``, ``frame``, ``t_ns``
=================  =====================  ===============================================

A shard shorter than the manifest says (truncated on disk) is an error that names it.
With ``jitter_direction_deg`` or ``jitter_focal`` the local views are re-rendered from the raw
frames (``frames_from=WORK``) with their centre and focal jittered, rays recomputed with them, the
augmentation that keeps images and rays consistent.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from fvla.calibrate.camera import FisheyeCamera
from fvla.dataset.config import DOMAIN_IDS, LoaderConfig
from fvla.dataset.manifest import check_calibration, check_shards, read_manifest
from fvla.dataset.shards import decode_sample, iter_tar_samples
from fvla.dataset.stats import Normaliser
from fvla.errors import FvlaError


def _rank_and_world(rank: int | None, world_size: int | None) -> tuple[int, int]:
    if rank is not None and world_size is not None:
        return rank, world_size
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


class ShardDataset(IterableDataset):
    """``make_loader(ShardDataset(folder, "train"), batch_size=B)``, or any DataLoader."""

    def __init__(self, folder: str | Path, split: str = "train", config: LoaderConfig = LoaderConfig(),
                 camera: FisheyeCamera | None = None, frames_from: str | Path | None = None,
                 rank: int | None = None, world_size: int | None = None) -> None:
        self.folder = Path(folder)
        self.manifest = read_manifest(self.folder)
        if split not in self.manifest["splits"]:
            raise FvlaError(f"{self.folder}: no split {split!r} (it has {', '.join(self.manifest['splits'])})")
        check_calibration(self.manifest, camera, str(self.folder))
        check_shards(self.folder, self.manifest)
        self.split = split
        self.config = config
        self.shards = [s for s in self.manifest["shards"] if s["split"] == split]
        self.normaliser = Normaliser(self.manifest["stats"], config.normalisation)
        self.rank, self.world_size = _rank_and_world(rank, world_size)
        self.epoch = 0
        self.rerender = None
        if config.jitter_direction_deg > 0 or config.jitter_focal > 0:
            from fvla.dataset.rerender import Rerenderer

            if camera is None or frames_from is None:
                raise FvlaError("re-rendering with jitter needs the camera.json and the work folder "
                                "(camera=..., frames_from=WORK)")
            self.rerender = Rerenderer(camera, self.manifest, Path(frames_from), config)

    def __len__(self) -> int:
        """This rank's samples per epoch (all of them without distribution)."""
        shards, offset, stride = self._rank_part()
        return sum(max(0, -(-(s["samples"] - offset) // stride)) for s in shards)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _rank_part(self) -> tuple[list[dict], int, int]:
        """This rank's shards, and which of their samples (``count % stride == offset``). The
        partition is fixed (only the order changes with the epoch), so each rank's length is too."""
        if len(self.shards) >= self.world_size:
            return self.shards[self.rank::self.world_size], 0, 1
        return list(self.shards), self.rank, self.world_size

    def _my_part(self) -> tuple[list[dict], int, int]:
        """This worker's part of this rank's: by shard when there are enough, else by sample."""
        info = get_worker_info()
        workers, worker = (info.num_workers, info.id) if info is not None else (1, 0)
        shards, offset, stride = self._rank_part()
        if len(shards) >= workers:
            shards = shards[worker::workers]
        else:
            offset, stride = offset + stride * worker, stride * workers
        random.Random(self.config.seed + 1000003 * self.epoch).shuffle(shards)
        return shards, offset, stride

    def _samples(self) -> Iterator[dict]:
        shards, offset, stride = self._my_part()
        for shard in shards:
            path = self.folder / shard["name"]
            count = 0
            for key, files in iter_tar_samples(path):
                if count % stride == offset:
                    yield decode_sample(key, files, str(path))
                count += 1
            if count != shard["samples"]:
                raise FvlaError(f"{path}: {count} samples, the manifest lists {shard['samples']} "
                                "(truncated or replaced); rebuild it with fvla-dataset build")

    def __iter__(self) -> Iterator[dict]:
        rng = random.Random(self.config.seed * 7919 + self.epoch * 104729 + self.rank * 131 +
                            (get_worker_info().id if get_worker_info() else 0))
        buffer: list[dict] = []
        try:
            for sample in self._samples():
                if self.rerender is not None:
                    sample = self.rerender(sample, rng)
                if self.config.shuffle_buffer <= 1:
                    yield self.to_tensors(sample)
                    continue
                buffer.append(sample)
                if len(buffer) >= self.config.shuffle_buffer:
                    k = rng.randrange(len(buffer))
                    buffer[k], buffer[-1] = buffer[-1], buffer[k]
                    yield self.to_tensors(buffer.pop())
        finally:
            if self.rerender is not None:
                self.rerender.close()
        rng.shuffle(buffer)
        for sample in buffer:
            yield self.to_tensors(sample)

    def to_tensors(self, sample: dict) -> dict:
        meta = sample["meta"]
        domain = meta["domain"]
        return {
            "images": torch.from_numpy(np.stack(sample["images"])),
            "token_rays": torch.from_numpy(sample["rays"]),
            "token_valid": torch.from_numpy(sample["token_valid"]),
            "view_geometry": torch.from_numpy(sample["views"]),
            "state": torch.from_numpy(self.normaliser(domain, "state", sample["state"], sample["state_mask"])),
            "state_mask": torch.from_numpy(sample["state_mask"]),
            "actions": torch.from_numpy(self.normaliser(domain, "actions", sample["actions"], sample["action_mask"])),
            "action_mask": torch.from_numpy(sample["action_mask"]),
            "domain": torch.tensor(DOMAIN_IDS[domain]),
            "instruction": meta["instruction"], "episode": meta["episode"],
            "frame": torch.tensor(meta["frame"]), "t_ns": torch.tensor(meta["t_ns"]),
        }


def make_loader(dataset: ShardDataset, batch_size: int, workers: int = 2, **options) -> DataLoader:
    """A DataLoader whose workers are spawned, not forked: a training process that has decoded a
    video or logged to Rerun holds threads (FFmpeg's, Rerun's, the allocator's), and a child
    forked from it can deadlock on a lock one of them held (seen in this project's tests)."""
    if workers:
        options.setdefault("multiprocessing_context", "spawn")
        options.setdefault("persistent_workers", True)
    return DataLoader(dataset, batch_size=batch_size, num_workers=workers, **options)
