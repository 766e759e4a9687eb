"""``fvla-train diagnose DATASET --work WORK --camera camera.json --out DIAG``: the study end to end.

1. Windows (:mod:`.windows`): every ``window_stride``-th sample of the dataset's train and
   validation episodes with its candidate views rendered from the raw frames in WORK (kept and
   reused while the dataset and the window settings are unchanged).
2. The diagnostic policy: the built-in policy over the global view and the candidate views,
   trained on the train windows with independent Bernoulli dropout over candidates
   (``keep_prob``), in ``DIAG/policy`` (resumable like any run), then frozen.
3. The measurements and contrasts (:mod:`.study`) on the validation windows, written as
   ``DIAG/placement.{md,csv,png,json}`` (:mod:`.report`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path
from typing import Callable

from fvla.calibrate.camera import FisheyeCamera
from fvla.files import write_text_atomic
from fvla.dataset.manifest import check_calibration, read_manifest
from fvla.train.config import ModelConfig, TrainConfig
from fvla.train.placement.config import DiagnoseConfig
from fvla.train.placement.data import WindowDataset
from fvla.train.placement.report import write_report
from fvla.train.placement.study import contrasts, measure
from fvla.train.placement.windows import WINDOWS_INDEX, build_windows
from fvla.train.trainer import load_policy, train

WINDOW_SETTINGS = ("anchors", "anchor_margin_deg", "max_candidates", "past_frames", "future_frames", "window_stride",
                   "crop_fov_deg", "study_seed")


def windows_key(dataset: Path, config: DiagnoseConfig) -> str:
    manifest = read_manifest(dataset)
    data = {"manifest": hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest(),
            "settings": {k: getattr(config, k) for k in WINDOW_SETTINGS}}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def diagnose(dataset: str | Path, work: str | Path, camera: FisheyeCamera, out: str | Path,
             config: DiagnoseConfig = DiagnoseConfig(), model_config: ModelConfig = ModelConfig(),
             train_config: TrainConfig = TrainConfig(), log: Callable[[str], None] = lambda m: None) -> dict:
    dataset, work, out = Path(dataset), Path(work), Path(out)
    manifest = read_manifest(dataset)
    check_calibration(manifest, camera, str(dataset))
    out.mkdir(parents=True, exist_ok=True)
    key = windows_key(dataset, config)
    try:
        reuse = json.loads((out / WINDOWS_INDEX).read_text()).get("key") == key
    except (OSError, ValueError):
        reuse = False
    if reuse:
        log("windows: up to date")
    else:
        log("windows: rendering the candidate views")
        build_windows(dataset, work, camera, out, config, log, key=key)
    data = WindowDataset(out, dataset, "train", config, dropout=True, shuffle_buffer=train_config.shuffle_buffer,
                         seed=train_config.seed)
    log(f"diagnostic policy: {train_config.steps} steps on {len(data)} windows, candidates kept with p = {config.keep_prob or 'U(0, 1) per window'}")
    train(dataset, out / "policy", model_config, train_config, log=log, data=data)
    policy = load_policy(out / "policy")
    val = WindowDataset(out, dataset, "val", config)
    rows = measure(policy, val, config, manifest["layout"]["action_mode"], log)
    write_text_atomic(out / "placement-windows.json", json.dumps(rows) + "\n")  # the measurements behind every figure
    result = {"dataset": str(dataset), "config": asdict(config), "model_config": asdict(model_config),
              "train_steps": train_config.steps, **contrasts(rows, config)}
    paths = write_report(result, out)
    log(f"wrote {', '.join(str(p) for p in paths.values())}")
    return result
