"""``fvla-train diagnose-bench``: the placement diagnostic on a synthetic world built for it.

Two-handed handheld episodes in the widest region (R3) at a third of the paper camera's
resolution, where each hand carries a small cue light whose colour tells which way its tool point
will have moved one chunk later (``SynthConfig.cue_radius_m``): the detail a policy needs lies in
the hand's neighbourhood only, too small to read in the global view. The study should find what
it was designed to find: EE crops beat random ones with an interval that excludes zero, and the
oracle's best directions fall near an EE far above chance. Prints JSON lines and writes the
study's report (``docs/placement.{md,png}`` by default).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import replace
from pathlib import Path

from fvla.calibrate.camera import load_camera
from fvla.collect.synth import SynthConfig, synth
from fvla.dataset.config import DatasetConfig
from fvla.dataset.manifest import read_manifest, split_of
from fvla.dataset.pipeline import CONFIGS, PipelineInputs, run_pipeline
from fvla.files import write_text_atomic
from fvla.render.config import RenderConfig
from fvla.train.config import TrainConfig
from fvla.train.bench import BENCH_MODEL, emit
from fvla.train.placement.config import DiagnoseConfig
from fvla.train.placement.diagnose import diagnose



def cue_dataset(cache: Path, episodes: int, seconds: float) -> tuple[Path, Path, Path]:
    """The session's dataset, work folder and camera (made once, kept in ``cache``)."""
    config = SynthConfig(episodes=episodes, robot_episodes=0, hands=2, seconds=seconds, scale=1 / 3, region="R3",
                         calibration_frames=0, seed=31, tag_size_m=0.04, cue_radius_m=0.01,
                         occluder_prob=0.0, leave_field_prob=0.0)
    work, camera = cache / "work", cache / "session" / "handheld" / "camera.json"
    wanted = {**json.loads(json.dumps(config.__dict__)), "val": "a third"}
    try:
        if json.loads((cache / "bench.json").read_text()) == wanted:
            return work / "dataset", work, camera
    except (OSError, ValueError):
        pass
    shutil.rmtree(cache, ignore_errors=True)
    synth(cache / "session", config, log=lambda m: print(f"fvla-train diagnose-bench: {m}", flush=True))
    hand = cache / "session" / "handheld"
    names = sorted(p.stem for p in hand.glob("*.mp4"))
    salt = next(f"cue{k}" for k in range(200) if [split_of(n, DatasetConfig(val_fraction=0.34, split_salt=f"cue{k}"))
                                                    for n in names].count("val") == max(1, round(len(names) / 3)))
    detect, smooth, state = (c() for c in CONFIGS[:3])
    smooth = replace(smooth, max_sigma_mm=15.0)  # at 648 px a tag's depth is uncertain by more than 5 mm
    run_pipeline(PipelineInputs(hand, camera, [hand / "left.gripper.json", hand / "right.gripper.json"], work, view=False),
                 (detect, smooth, state, RenderConfig(), DatasetConfig(val_fraction=0.34, split_salt=salt)),
                 log=lambda m: None)
    write_text_atomic(cache / "bench.json", json.dumps(wanted))
    return work / "dataset", work, camera


def main_bench(cache: Path, report: Path, episodes: int = 12, seconds: float = 6.0, steps: int = 1600) -> dict:
    started = time.perf_counter()
    dataset, work, camera = cue_dataset(cache, episodes, seconds)
    splits = read_manifest(dataset)["splits"]
    emit({"bench": "placement-data", "episodes": episodes, "train_samples": splits["train"]["samples"],
          "val_samples": splits["val"]["samples"], "val_episodes": splits["val"]["episodes"],
          "seconds": round(time.perf_counter() - started, 1)})
    study = DiagnoseConfig(window_stride=4, draws=4)
    train_config = TrainConfig(steps=steps, batch_size=8, lr=1e-3, warmup_steps=40, workers=0, log_every=100,
                               checkpoint_every=10**6, shuffle_buffer=128, ema_decay=0.99)
    shutil.rmtree(cache / "diag" / "policy", ignore_errors=True)  # the policy trains from the start
    t0 = time.perf_counter()
    result = diagnose(dataset, work, load_camera(camera), cache / "diag", study, BENCH_MODEL, train_config,
                      log=lambda m: print(f"fvla-train diagnose-bench: {m}", flush=True))
    report.mkdir(parents=True, exist_ok=True)
    for name in ("placement.md", "placement.png", "placement.json"):
        shutil.copyfile(cache / "diag" / name, report / name)
    c, oracle = result["contrasts"], result["oracle"]
    line = {"bench": "placement", "windows": result["windows"], "episodes": result["episodes"], "train_steps": steps,
            "contrasts": {k: [v["estimate"], v["ci95"]] for k, v in c.items()},
            "retention_two_ee": [result["retention_two_ee"]["estimate"], result["retention_two_ee"]["ci95"]],
            "oracle": {t: {"hit": o["hit_rate"]["estimate"], "chance": o["chance_rate"]["estimate"],
                           "hit_minus_chance_ci95": o["hit_minus_chance"]["ci95"]} for t, o in oracle.items()},
            "ee_beats_random": c["ee_vs_random_one"]["ci95"][0] is not None and c["ee_vs_random_one"]["ci95"][0] > 0,
            "oracle_near_ee_above_chance": all(o["hit_minus_chance"]["ci95"][0] is not None and
                                               o["hit_minus_chance"]["ci95"][0] > 0 for o in oracle.values()),
            "study_seconds": round(time.perf_counter() - t0, 1), "seconds": round(time.perf_counter() - started, 1)}
    emit(line)
    return line
