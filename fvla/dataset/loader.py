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

(per sample; :func:`make_loader`'s batches put the batch first).

A shard shorter than the manifest says (truncated on disk) is an error that names it.
With ``jitter_direction_deg`` or ``jitter_focal`` the local views are re-rendered from the raw
frames (``frames_from=WORK``) with their centre and focal jittered, rays recomputed with them, the
augmentation that keeps images and rays consistent.
"""

from __future__ import annotations

import math
import random
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from fvla.buffers import packed_offsets
from fvla.calibrate.camera import FisheyeCamera
from fvla.dataset.config import DOMAIN_IDS, LoaderConfig
from fvla.dataset.manifest import check_calibration, check_shards, read_manifest
from fvla.dataset.shards import ARRAY_KEYS, IMAGE_KEYS, decode_arrays, decode_sample, decode_views, iter_tar_samples
from fvla.dataset.stats import Normaliser
from fvla.errors import FvlaError


class Encoded(NamedTuple):
    """A sample as the shuffle buffer holds it: its tar members, views still encoded."""

    key: str
    files: dict[str, bytes]
    source: str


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

    def _items(self) -> Iterator[Encoded | dict]:
        """This worker's samples in shard order, as the shuffle buffer holds them: the tar members
        still encoded (a tenth of the decoded size, so the buffer stays in cache and the images
        are decoded once, straight into their batch), or, when re-rendering, the re-rendered
        sample (frames must be read in order)."""
        shards, offset, stride = self._my_part()
        rng = self._rng(stream=1)  # the jitter's draws, apart from the shuffle's
        for shard in shards:
            path = self.folder / shard["name"]
            count = 0
            for key, files in iter_tar_samples(path):
                if count % stride == offset:
                    if self.rerender is None:
                        yield Encoded(key, files, str(path))
                    else:
                        yield self.rerender(decode_sample(key, files, str(path)), rng)
                count += 1
            if count != shard["samples"]:
                raise FvlaError(f"{path}: {count} samples, the manifest lists {shard['samples']} "
                                "(truncated or replaced); rebuild it with fvla-dataset build")

    def _rng(self, stream: int = 0) -> random.Random:
        info = get_worker_info()
        return random.Random(self.config.seed * 7919 + self.epoch * 104729 + self.rank * 131 +
                             (info.id if info else 0) + stream * 15485863)

    def _shuffled(self) -> Iterator[Encoded | dict]:
        rng = self._rng()
        buffer: list[Encoded | dict] = []
        try:
            for item in self._items():
                if self.config.shuffle_buffer <= 1:
                    yield item
                    continue
                buffer.append(item)
                if len(buffer) >= self.config.shuffle_buffer:
                    k = rng.randrange(len(buffer))
                    buffer[k], buffer[-1] = buffer[-1], buffer[k]
                    yield buffer.pop()
        finally:
            if self.rerender is not None:
                self.rerender.close()
        rng.shuffle(buffer)
        yield from buffer

    def __iter__(self) -> Iterator[dict]:
        for item in self._shuffled():
            batch = self.collate([item], shared=False)
            yield {k: v[0] for k, v in batch.items()}

    def batches(self, batch_size: int, drop_last: bool = False) -> "ShardBatches":
        """The same stream as batches collated in the worker (what :func:`make_loader` uses)."""
        return ShardBatches(self, batch_size, drop_last)

    def collate(self, items: list[Encoded | dict], shared: bool | None = None) -> dict:
        """A batch of the table's tensors from shuffle-buffer items.

        Every tensor of the batch is a view into one buffer, in shared memory inside a loader
        worker: torch hands each storage to the training process over its own authenticated
        connection, so twelve storages per batch cost the two processes more than decoding the
        batch's arrays does. The views are decoded straight into that buffer. ``shared``: in
        shared memory or not (default: inside a loader worker)."""
        samples = [decode_arrays(*item) if isinstance(item, Encoded) else item for item in items]
        metas = [s["meta"] for s in samples]
        domains = [m["domain"] for m in metas]
        arrays = {name: np.stack([s[name] for s in samples]) for name in ARRAY_KEYS}
        size = self.manifest["layout"]["view_size_px"]
        values = {
            "token_rays": arrays["rays"], "token_valid": arrays["token_valid"], "view_geometry": arrays["views"],
            "state": self._normalise(domains, "state", arrays["state"], arrays["state_mask"]),
            "state_mask": arrays["state_mask"],
            "actions": self._normalise(domains, "actions", arrays["actions"], arrays["action_mask"]),
            "action_mask": arrays["action_mask"],
            "domain": np.array([DOMAIN_IDS[d] for d in domains], np.int64),
            "frame": np.array([m["frame"] for m in metas], np.int64),
            "t_ns": np.array([m["t_ns"] for m in metas], np.int64),
        }
        layout = {"images": ((len(items), len(IMAGE_KEYS), size, size, 3), np.dtype(np.uint8)),
                  **{name: (v.shape, v.dtype) for name, v in values.items()}}
        batch = _views_of_one_buffer(layout, get_worker_info() is not None if shared is None else shared)
        for name, v in values.items():
            batch[name].numpy()[...] = v
        pixels = batch["images"].numpy()
        for b, (sample, item) in enumerate(zip(samples, items)):
            views = decode_views(*item, sample["meta"]) if isinstance(item, Encoded) else sample["images"]
            for k, image in enumerate(views):
                if image.shape != pixels.shape[2:]:
                    raise FvlaError(f"sample {sample['__key__']}: a {image.shape[1]}x{image.shape[0]} view, the "
                                    f"manifest says {size}x{size}; rebuild the dataset with fvla-dataset build")
                pixels[b, k] = image
        return {**batch, "instruction": [m["instruction"] for m in metas], "episode": [m["episode"] for m in metas]}

    def _normalise(self, domains: list[str], key: str, values: np.ndarray, mask: np.ndarray) -> np.ndarray:
        out = np.empty(values.shape, np.float32)
        for domain in dict.fromkeys(domains):
            rows = [b for b, d in enumerate(domains) if d == domain]
            out[rows] = self.normaliser(domain, key, values[rows], mask[rows])
        return out


def _views_of_one_buffer(layout: dict[str, tuple[tuple, np.dtype]], shared: bool) -> dict[str, torch.Tensor]:
    """Empty tensors of the given shapes and dtypes, all views into one byte buffer (each start
    aligned to 64 bytes), which is in shared memory when ``shared``."""
    sizes = {name: math.prod(shape) * dtype.itemsize for name, (shape, dtype) in layout.items()}
    offsets, end = packed_offsets(sizes.values())
    starts = dict(zip(sizes, offsets))
    if shared:  # allocated in shared memory, as torch's own collation does: no private copy first
        buffer = torch.empty(0, dtype=torch.uint8).set_(torch.UntypedStorage._new_shared(end))
    else:
        buffer = torch.empty(end, dtype=torch.uint8)
    torch_dtype = lambda dtype: torch.from_numpy(np.empty(0, dtype)).dtype  # noqa: E731  (numpy's to torch's)
    return {name: buffer[starts[name]:starts[name] + sizes[name]].view(torch_dtype(dtype)).view(shape)
            for name, (shape, dtype) in layout.items()}


class ShardBatches(IterableDataset):
    """A :class:`ShardDataset` as batches (for ``DataLoader(batch_size=None)``): each worker
    collates its own samples, so a batch never mixes workers (as with torch's own batching of an
    IterableDataset); ``drop_last`` drops each worker's short last batch."""

    def __init__(self, dataset: ShardDataset, batch_size: int, drop_last: bool = False) -> None:
        if batch_size < 1:
            raise FvlaError(f"batch_size must be at least 1, got {batch_size}")
        self.dataset, self.batch_size, self.drop_last = dataset, batch_size, drop_last

    def __iter__(self) -> Iterator[dict]:
        items: list[Encoded | dict] = []
        for item in self.dataset._shuffled():
            items.append(item)
            if len(items) == self.batch_size:
                yield self.dataset.collate(items)
                items = []
        if items and not self.drop_last:
            yield self.dataset.collate(items)


def make_loader(dataset: IterableDataset, batch_size: int, workers: int = 2, drop_last: bool = False,
                **options) -> DataLoader:
    """A DataLoader of the dataset's batches: a :class:`ShardDataset`'s are collated in its
    workers (:meth:`ShardDataset.batches`), another dataset's by torch. Its workers are spawned,
    not forked: a training process that has decoded a video or logged to Rerun holds threads
    (FFmpeg's, Rerun's, the allocator's), and a child forked from it can deadlock on a lock one of
    them held (seen in this project's tests)."""
    if workers:
        options.setdefault("multiprocessing_context", "spawn")
        options.setdefault("persistent_workers", True)
    if isinstance(dataset, ShardDataset):
        return DataLoader(dataset.batches(batch_size, drop_last), batch_size=None, num_workers=workers, **options)
    return DataLoader(dataset, batch_size=batch_size, drop_last=drop_last, num_workers=workers, **options)

