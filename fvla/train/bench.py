"""``fvla-train bench``: what handheld pretraining and the ray encoding buy, on the synthetic world.

A session of handheld (human) and robot episodes in the paper's widest region (R3, where crops
sweep the widest range of directions), at a third of the paper camera's resolution so that it
runs here; each through ``fvla-dataset run`` (the robot's arms from the world's truth). Per seed:

- ``pretrain+finetune``: ``pretrain_steps`` on the human shards, then ``robot_steps`` on the
  robot shards' train split;
- ``pretrain+finetune-no-rays``: the same without the ray residual (the paper's "w/o ray
  encoding": its policy is the pretrained one, fine-tuned);
- ``robot-only``: ``robot_steps`` on the robot shards from scratch;
- ``robot-only-no-rays``: the same without the ray residual.

Each is evaluated on the robot shards' held-out episodes (endpoint error in mm with an
episode-clustered bootstrap 95% interval), both for one drawn chunk (what a deployed policy
executes: the first of the draws) and for the mean of ``draws`` chunks (the policy's expected
chunk: a single draw's scatter alone can exceed predicting no motion). The effects are paired
differences on the same samples and noise, with their episode-clustered intervals, per seed and
pooled over the seeds (the difference of the seeds' mean errors, sample by sample):
``pretraining`` = robot-only minus pretrain+finetune, ``ray_encoding`` = no rays minus rays after
pretraining, and ``ray_encoding_robot_only`` the same from scratch (the ray residual's output
layer starts at zero and grows by about the learning rate a step, so a short robot-only run
barely uses it). Every line is JSON; the expected chunks' errors also as a bar chart
(``bench-train.png``).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from fvla.collect.synth import SynthConfig, synth
from fvla.dataset.config import DatasetConfig
from fvla.dataset.manifest import read_manifest
from fvla.dataset.pipeline import CONFIGS, PipelineInputs, run_pipeline
from fvla.files import write_bytes_atomic, write_text_atomic
from fvla.render.config import RenderConfig
from fvla.train.config import ModelConfig, TrainConfig
from fvla.train.evaluate import episode_errors_by_draws, paired_difference, reference_errors, seed_averaged, summarise
from fvla.train.trainer import train

BENCH_MODEL = ModelConfig(width=64, vit_depth=2, vit_heads=4, expert_depth=2, ray_hidden=64)
# condition: (run folder, the run it starts from, with the ray encoding)
CONDITIONS = {"pretrain+finetune": ("finetune", "human", True),
              "pretrain+finetune-no-rays": ("finetune-no-rays", "human-no-rays", False),
              "robot-only": ("scratch", None, True), "robot-only-no-rays": ("no-rays", None, False)}
# paired gains: the error of the first condition minus the second's, on the same samples and noise
GAINS = {"pretraining": ("robot-only", "pretrain+finetune"),
         "ray_encoding": ("pretrain+finetune-no-rays", "pretrain+finetune"),
         "ray_encoding_robot_only": ("robot-only-no-rays", "robot-only")}


def emit(line: dict) -> None:
    print(json.dumps(line), flush=True)


def bench_datasets(cache: Path, human: int, robot: int, seconds: float) -> tuple[Path, Path]:
    """The human and robot shards (made once, kept in ``cache``)."""
    config = SynthConfig(episodes=human, robot_episodes=robot, seconds=seconds, scale=1 / 3, region="R3",
                         calibration_frames=0, seed=21, tag_size_m=0.04)
    wanted = {**json.loads(json.dumps(config.__dict__)), "split": "a third held out"}
    try:
        if json.loads((cache / "bench.json").read_text()) == wanted:
            return cache / "human" / "dataset", cache / "robot" / "dataset"
    except (OSError, ValueError):
        pass
    session = cache / "session"
    synth(session, config, log=lambda m: print(f"fvla-train bench: {m}", flush=True))
    hand = session / "handheld"
    grippers = [hand / "left.gripper.json", hand / "right.gripper.json"]
    detect, smooth, state = (c() for c in CONFIGS[:3])
    smooth = replace(smooth, max_sigma_mm=15.0)  # at 648 px a tag's depth is uncertain by more than 5 mm
    for name, raw, val, arms in (("human", hand, 0.0, None), ("robot", session / "robot", 0.34,
                                                                session / "robot" / "truth" / "arms.json")):
        salt = next(f"bench{k}" for k in range(100) if _split_ok(raw, val, f"bench{k}"))
        run_pipeline(PipelineInputs(raw, hand / "camera.json", grippers, cache / name, arms=arms, view=False),
                     (detect, smooth, state, RenderConfig(), DatasetConfig(val_fraction=val, split_salt=salt)),
                     log=lambda m: None)
    write_text_atomic(cache / "bench.json", json.dumps(wanted))
    return cache / "human" / "dataset", cache / "robot" / "dataset"


def _split_ok(raw: Path, val_fraction: float, salt: str) -> bool:
    """A salt that holds out a third of the robot episodes (at least one) and trains on the rest."""
    from fvla.dataset.manifest import split_of

    if val_fraction == 0.0:
        return True
    config = DatasetConfig(val_fraction=val_fraction, split_salt=salt)
    splits = [split_of(p.stem, config) for p in sorted(raw.glob("*.mp4"))]
    return splits.count("val") == max(1, round(len(splits) / 3)) and splits.count("train") >= 2


def bar_chart(results: dict[str, dict], path: Path, reference_mm: float) -> None:
    """Mean endpoint error per condition with the seeds' spread (min..max) as whiskers, and the
    no-motion reference as a dashed line."""
    height, margin = 420, 60
    width = 2 * margin + 190 * len(results)
    image = np.full((height, width, 3), 255, np.uint8)
    top = max(max(max(r["seed_means_mm"]) for r in results.values()), reference_mm) * 1.15
    colours = [(235, 110, 60), (240, 190, 150), (60, 60, 230), (150, 150, 230)]  # BGR; no rays: lighter
    slot = (width - 2 * margin) // len(results)
    for k, (name, r) in enumerate(results.items()):
        x0 = margin + k * slot + slot // 4
        y = lambda v: int(height - margin - (height - 2 * margin) * v / top)  # noqa: E731
        cv2.rectangle(image, (x0, y(r["endpoint_error_mm"])), (x0 + slot // 2, y(0)), colours[k % len(colours)], -1)
        cx = x0 + slot // 4
        cv2.line(image, (cx, y(min(r["seed_means_mm"]))), (cx, y(max(r["seed_means_mm"]))), (0, 0, 0), 2)
        for row, text in enumerate(name.replace("-no-rays", "\nno rays").split("\n")):  # centred below the bar
            (w, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
            cv2.putText(image, text, (cx - w // 2, height - margin + 22 + 18 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (0, 0, 0), 1)
        cv2.putText(image, f"{r['endpoint_error_mm']:.1f} mm", (x0 + slot // 2 + 4, y(r["endpoint_error_mm"]) + 14),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    level = int(height - margin - (height - 2 * margin) * reference_mm / top)
    for x in range(margin, width - margin, 14):
        cv2.line(image, (x, level), (x + 7, level), (0, 0, 0), 1)
    cv2.putText(image, f"dashed: predicting no motion, {reference_mm:.1f} mm", (margin, 52),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.putText(image, "robot validation endpoint error (mean over seeds; whiskers: seeds' range)", (margin, 30),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    write_bytes_atomic(path, cv2.imencode(".png", image)[1].tobytes())


def main_bench(seeds: int, pretrain_steps: int, robot_steps: int, human: int, robot: int, seconds: float,
               cache: Path, plot: Path, draws: int = 8) -> dict:
    started = time.perf_counter()
    human_shards, robot_shards = bench_datasets(cache, human, robot, seconds)
    sizes = {n: read_manifest(d)["splits"] for n, d in (("human", human_shards), ("robot", robot_shards))}
    emit({"bench": "train-data", "human_train_samples": sizes["human"]["train"]["samples"],
          "robot_train_samples": sizes["robot"]["train"]["samples"], "robot_val_samples": sizes["robot"]["val"]["samples"],
          "robot_val_episodes": sizes["robot"]["val"]["episodes"], "seconds": round(time.perf_counter() - started, 1)})
    shutil.rmtree(cache / "runs", ignore_errors=True)  # every run trains from the start
    per: dict[str, dict[str, list[dict]]] = {c: {"draw": [], "expected": []} for c in CONDITIONS}
    gains: dict[str, dict[str, list[dict]]] = {g: {"draw": [], "expected": []} for g in GAINS}
    seeds_errors: dict[str, dict[str, list[dict]]] = {c: {"draw": [], "expected": []} for c in CONDITIONS}
    pretrained = {init: rays for _, init, rays in CONDITIONS.values() if init}  # the human runs to start from
    for seed in range(seeds):
        config = TrainConfig(batch_size=8, lr=1e-3, warmup_steps=20, workers=0, seed=seed, log_every=50,
                             checkpoint_every=10**6, shuffle_buffer=256, ema_decay=0.99)
        runs = cache / "runs" / f"seed{seed}"
        t0 = time.perf_counter()
        final_losses = {}
        for init, rays in pretrained.items():
            final_losses["pretrain" if rays else "pretrain-no-rays"] = train(
                human_shards, runs / init, replace(BENCH_MODEL, ray_encoding=rays),
                replace(config, steps=pretrain_steps))["final_loss"]
        for condition, (run, init, rays) in CONDITIONS.items():
            model = replace(BENCH_MODEL, ray_encoding=rays)
            final_losses[condition] = train(robot_shards, runs / run, model, replace(config, steps=robot_steps),
                                            init=runs / init if init else None)["final_loss"]
        train_s = time.perf_counter() - t0
        samples = config.batch_size * (len(pretrained) * pretrain_steps + len(CONDITIONS) * robot_steps)
        emit({"bench": "train-throughput", "seed": seed, "samples_per_s": round(samples / train_s, 1),
              "final_losses": final_losses})
        kinds = {"draw": 1, "expected": draws}
        errors = {}  # condition -> {chunk size: per-episode errors}, both from one pass of the same draws
        for condition, (run, _, _) in CONDITIONS.items():
            errors[condition], references, count = episode_errors_by_draws(
                runs / run, robot_shards, tuple(kinds.values()), "val", seed=seed)
        references_mm = reference_errors(references, seed)  # the same samples for every condition
        for kind, n in kinds.items():
            for condition in CONDITIONS:
                result = {**summarise(errors[condition][n], seed), **references_mm}
                per[condition][kind].append(result)
                seeds_errors[condition][kind].append(errors[condition][n])
                emit({"bench": "train-run", "seed": seed, "chunk": kind, "chunk_samples": n, "condition": condition,
                      **result, "samples": count, "episodes": len(errors[condition][n])})
            for gain, (worse, better) in GAINS.items():
                g = paired_difference(errors[worse][n], errors[better][n], seed)
                gains[gain][kind].append(g)
                emit({"bench": "train-gain", "seed": seed, "chunk": kind, "gain": gain, **g})
    summary = {c: {kind: {"endpoint_error_mm": round(float(np.mean([r["endpoint_error_mm"] for r in rs])), 3),
                          "seed_means_mm": [r["endpoint_error_mm"] for r in rs]} for kind, rs in v.items()}
               for c, v in per.items()}
    gain_summary = {g: {kind: {"mean_mm": round(float(np.mean([x["mean_mm"] for x in xs])), 3),
                               "seed_means_mm": [x["mean_mm"] for x in xs], "seed_ci95_mm": [x["ci95_mm"] for x in xs],
                               "every_seed_positive": all(x["mean_mm"] > 0 for x in xs),
                               "every_seed_interval_above_zero": all(x["ci95_mm"][0] > 0 for x in xs),
                               "seeds_pooled": paired_difference(seed_averaged(seeds_errors[GAINS[g][0]][kind]),
                                                                 seed_averaged(seeds_errors[GAINS[g][1]][kind]))}
                        for kind, xs in v.items()} for g, v in gains.items()}
    first = per["pretrain+finetune"]["draw"][0]
    line = {"bench": "train", "seeds": seeds, "no_motion_mm": first["no_motion_mm"],
            "constant_velocity_mm": first["constant_velocity_mm"],
            "pretrain_steps": pretrain_steps, "robot_steps": robot_steps, "expected_chunk_draws": draws,
            "model": "width 64, 2+2 layers", "conditions": summary, "gains": gain_summary,
            "seconds": round(time.perf_counter() - started, 1)}
    emit(line)
    bar_chart({c: v["expected"] for c, v in summary.items()}, plot, line["no_motion_mm"])
    return line
