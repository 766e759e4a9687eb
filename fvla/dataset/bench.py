"""``fvla-dataset bench``: build and loader throughput, printed as JSON lines.

- **build**: samples per second rendered from 1944x1944 synthetic episodes (decode, focal
  tracking, the global and two local views, token rays, JPEG encoding, the tar), on this
  machine's cores with 1 and with 2 worker processes; the floor it is measured against is the
  video decoding alone (RGB frames, one process), which every sample needs. Twice: on the
  synthetic world's own videos (x264 at crf 18 over sensor noise: about 65 Mbit/s, far above a
  camera's) and on the same frames re-encoded at 20 Mbit/s, a typical 1944x1944 camera's rate.
  Target: 60 samples/s.
- **loader**: samples per second into a training step through ``make_loader(ShardDataset,
  batch_size=32, workers=2)``, the bench's shards read over and over as one long epoch (so
  that worker start-up and epoch ends do not dominate), against rendering samples from the raw
  frames, the path shards save. The step takes a scalar of every tensor (a GPU step would copy
  the batch and return); a second figure adds a CPU pass over every pixel (a float conversion
  and a mean), which on this 2-core machine competes with the workers. Each figure is the median
  of ``loader_runs`` runs (this machine's speed drifts by a fifth from run to run), the runs
  listed beside it. Target: 1,000 samples/s.
"""

from __future__ import annotations

import json
import shutil
import statistics
import time
from dataclasses import replace
from pathlib import Path

from fvla.calibrate.camera import load_camera
from fvla.calibrate.gripper import load_gripper
from fvla.collect.ingest import episode_dir, ingest, raw_folder, read_index
from fvla.collect.reader import FrameReader
from fvla.collect.video import reencode_folder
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


def decode_rgb_fps(videos: list[Path], threads: int) -> tuple[float, int]:
    started, n = time.perf_counter(), 0
    for video in videos:
        with FrameReader(video, "rgb", decode_threads=threads) as reader:
            n += sum(1 for _ in reader)
    return n / (time.perf_counter() - started), n


def loader_throughput(dataset: Path, samples: int, workers: int, pixel_pass: bool, batch: int = 32) -> float:
    from fvla.dataset.loader import ShardDataset, make_loader

    data = ShardDataset(dataset, "train", LoaderConfig(shuffle_buffer=256))
    per_pass = max(sum(s["samples"] for s in data.shards), 1)
    data.shards = data.shards * max(2, -(-samples // per_pass))  # one long epoch
    seen, started, warm_up = 0, None, 4 * max(workers, 1)
    for k, batch_ in enumerate(make_loader(data, batch, workers)):
        if k < warm_up:  # the clock starts once every worker delivers: start-up is not throughput
            continue
        if started is None:
            started = time.perf_counter()
        step = sum(float(v.view(-1)[0]) for v in batch_.values() if hasattr(v, "view"))
        if pixel_pass:
            step += float(batch_["images"].float().div_(255.0).mean())
        seen += len(batch_["frame"])
        if seen >= samples:
            break
    return seen / (time.perf_counter() - started)


def reencoded_work(cache: Path, folder: Path, work: Path, mbps: float) -> Path:
    """The bench's episodes re-encoded at ``mbps`` (same frames, same time stamps) and ingested,
    with the original tracks: a work folder to build from as if a camera had recorded them."""
    raw = reencode_folder(folder, cache / f"handheld-{mbps:g}mbps", mbps)
    again = cache / f"work-{mbps:g}mbps"
    ingest(raw, again, load_camera(raw / "camera.json"))
    for record in read_index(again):
        shutil.copy(episode_dir(work, record.episode) / "track.csv", episode_dir(again, record.episode) / "track.csv")
    return again


def main_bench(episodes: int, seconds: float, loader_samples: int, cache: Path, loader_runs: int = 5) -> None:
    setup = next(s for s in SETUPS if s.name == SETUP)
    folder = bench_session(cache / setup.name, setup, episodes, seconds, robot_episodes=0)
    camera = load_camera(folder / "camera.json")
    grippers = [load_gripper(p) for p in sorted(folder.glob("*.gripper.json"))]
    work = cache / setup.name / "work"
    ingest(folder, work, camera)
    detect(work, camera, grippers, DetectConfig())
    smooth(work, camera, grippers, SmoothConfig())
    results = {}
    for video, source in (("synthetic-65mbps", work), ("camera-20mbps", reencoded_work(cache / setup.name, folder, work, 20))):
        records = read_index(source)
        # the floor: decoding alone, with the decoder threads of a one-process build
        decode_fps, frames = decode_rgb_fps([raw_folder(source) / r.source for r in records],
                                            replace(DatasetConfig(), workers=1).decoder_threads)
        for workers in (1, 2):
            for r in records:
                stage_state.forget(episode_dir(source, r.episode), "samples")
            out = cache / setup.name / f"dataset-{video}"
            shutil.rmtree(out, ignore_errors=True)
            started = time.perf_counter()
            config = replace(DatasetConfig(), workers=workers, val_fraction=0.0)
            summary = build(source, camera, out, RenderConfig(), config)
            seconds_ = time.perf_counter() - started
            results[(video, workers)] = summary
            emit({"bench": "dataset-build", "setup": setup.name, "video": video, "workers": workers,
                  "decode_threads": config.decoder_threads, "frames": frames,
                  "samples": summary["samples"], "seconds": round(seconds_, 2),
                  "samples_per_s": round(summary["samples"] / seconds_, 1),
                  "frames_per_s": round(frames / seconds_, 1), "shards_s": summary["shards_s"],
                  "baseline_decode_rgb_frames_per_s": round(decode_fps, 1),
                  "vs_decode_floor": round(frames / seconds_ / decode_fps, 2), "target_samples_per_s": 60,
                  "met": summary["samples"] / seconds_ >= 60, "reasons": summary["reasons"]})
    dataset = cache / setup.name / "dataset-camera-20mbps"
    one = results[("camera-20mbps", 1)]
    rendered_per_s = one["samples"] / one["seconds"]  # one process, as a loader worker would
    for workers, pixel_pass in ((0, False), (2, False), (2, True)):
        rates = sorted(loader_throughput(dataset, loader_samples, workers, pixel_pass) for _ in range(loader_runs))
        rate = statistics.median(rates)
        emit({"bench": "dataset-loader", "workers": workers, "batch": 32, "cpu_pixel_pass": pixel_pass,
              "samples_per_s": round(rate, 1), "runs_samples_per_s": [round(r) for r in rates],
              "baseline_render_from_raw_samples_per_s": round(rendered_per_s, 1),
              "vs_baseline": round(rate / rendered_per_s, 1), "target_samples_per_s": 1000,
              "met": rate >= 1000 if workers == 2 and not pixel_pass else None})
