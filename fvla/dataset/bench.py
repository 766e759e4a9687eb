"""``fvla-dataset bench``: build and loader throughput, printed as JSON lines.

- **build**: samples per second rendered from 1944x1944 synthetic episodes (decode, focal
  tracking, the global and two local views, token rays, JPEG encoding, the tar), on this
  machine's cores with 1 and with 2 worker processes; the floor it is measured against is the
  video decoding alone (RGB frames, one process), which every sample needs. Target: 60 samples/s.
- **loader**: samples per second into a training step (a float conversion and a reduction over
  the batch) through ``DataLoader(ShardDataset, batch_size=32, num_workers=2)``, against
  rendering samples from the raw frames, the path shards save. Target: 1,000 samples/s.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import replace
from pathlib import Path

from fvla.calibrate.camera import load_camera
from fvla.calibrate.gripper import load_gripper
from fvla.collect.ingest import episode_dir, ingest, read_index
from fvla.collect.reader import FrameReader
from fvla.dataset.build import build
from fvla.dataset.config import DatasetConfig, LoaderConfig
from fvla.render.config import RenderConfig
from fvla.tracking import stage_state
from fvla.tracking.bench import SETUPS, bench_session
from fvla.tracking.config import DetectConfig
from fvla.tracking.detect import detect
from fvla.tracking.smooth import smooth
from fvla.tracking.smoother import SmoothConfig

SETUP = "1944px-220deg-30mm"


def emit(line: dict) -> None:
    print(json.dumps(line), flush=True)


def decode_rgb_fps(videos: list[Path]) -> tuple[float, int]:
    started, n = time.perf_counter(), 0
    for video in videos:
        with FrameReader(video, "rgb") as reader:
            n += sum(1 for _ in reader)
    return n / (time.perf_counter() - started), n


def loader_throughput(dataset: Path, samples: int, workers: int, batch: int = 32) -> float:
    import torch
    from torch.utils.data import DataLoader

    from fvla.dataset.loader import ShardDataset

    data = ShardDataset(dataset, "train", LoaderConfig(shuffle_buffer=256))
    loader = DataLoader(data, batch_size=batch, num_workers=workers, persistent_workers=workers > 0)
    seen, epoch, started = 0, 0, None
    while seen < samples:
        data.set_epoch(epoch)
        for batch_ in loader:
            if started is None:  # the clock starts at the first batch: worker start-up is not throughput
                started = time.perf_counter()
                continue
            step = batch_["images"].float().div_(255.0).mean() + batch_["actions"].sum() + batch_["token_rays"].sum()
            torch.as_tensor(step).item()
            seen += len(batch_["frame"])
        epoch += 1
    return seen / (time.perf_counter() - started)


def main_bench(episodes: int, seconds: float, loader_samples: int, cache: Path) -> None:
    setup = next(s for s in SETUPS if s.name == SETUP)
    folder = bench_session(cache / setup.name, setup, episodes, seconds, robot_episodes=0)
    camera = load_camera(folder / "camera.json")
    grippers = [load_gripper(p) for p in sorted(folder.glob("*.gripper.json"))]
    work = cache / setup.name / "work"
    ingest(folder, work, camera)
    detect(work, camera, grippers, DetectConfig())
    smooth(work, camera, grippers, SmoothConfig())
    records = read_index(work)
    videos = [folder / r.source for r in records]
    decode_fps, frames = decode_rgb_fps(videos)
    results = {}
    for workers in (1, 2):
        for r in records:
            stage_state.forget(episode_dir(work, r.episode), "samples")
        out = cache / setup.name / "dataset"
        shutil.rmtree(out, ignore_errors=True)
        started = time.perf_counter()
        summary = build(work, camera, out, RenderConfig(), replace(DatasetConfig(), workers=workers, val_fraction=0.0))
        seconds_ = time.perf_counter() - started
        results[workers] = summary
        emit({"bench": "dataset-build", "setup": setup.name, "workers": workers, "frames": frames,
              "samples": summary["samples"], "seconds": round(seconds_, 2),
              "samples_per_s": round(summary["samples"] / seconds_, 1),
              "frames_per_s": round(frames / seconds_, 1), "shards_s": summary["shards_s"],
              "baseline_decode_rgb_frames_per_s": round(decode_fps, 1),
              "vs_decode_floor": round(frames / seconds_ / decode_fps, 2), "target_samples_per_s": 60,
              "met": summary["samples"] / seconds_ >= 60, "reasons": summary["reasons"]})
    dataset = cache / setup.name / "dataset"
    rendered_per_s = results[1]["samples"] / results[1]["seconds"]  # one process, as a loader worker would
    for workers in (0, 2):
        rate = loader_throughput(dataset, loader_samples, workers)
        emit({"bench": "dataset-loader", "workers": workers, "batch": 32, "samples_per_s": round(rate, 1),
              "baseline_render_from_raw_samples_per_s": round(rendered_per_s, 1),
              "vs_baseline": round(rate / rendered_per_s, 1), "target_samples_per_s": 1000,
              "met": rate >= 1000 if workers == 2 else None})
