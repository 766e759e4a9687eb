"""``fvla-train bench-ablations``: the paper's interface ablations (its Table "workspace", as
offline endpoint error) on the training bench's synthetic robot session.

Every named configuration of :data:`fvla.train.config.NAMED` is trained robot-only for ``steps``
per seed at the training bench's size, on shards rendered as it needs: the policy's own
ablations (no ray encoding, the global view only) on the bench's robot shards, those of the
views (no motion lead, random or object-centred crops, a 90° front camera) on the same robot
episodes rebuilt with their view rule into shard sets of their own, kept in the cache. Each
is evaluated on the held-out robot episodes (the same frames in every shard set): the expected
chunk's endpoint error (the mean of ``draws`` chunks) with an episode-clustered 95% interval,
and paired against ``fisheye-vla`` on the same samples and noise (``vs_fisheye_vla_mm``: the
ablation's error minus fisheye-vla's, positive where removing the part hurts). Across seeds:
every seed's value and the mean, as JSON lines.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import fields, replace
from pathlib import Path
from typing import Callable

import numpy as np

from fvla.calibrate.camera import load_camera
from fvla.config import changed_settings
from fvla.dataset.build import build
from fvla.dataset.config import DatasetConfig
from fvla.dataset.manifest import read_manifest
from fvla.errors import FvlaError
from fvla.render.config import RenderConfig
from fvla.train.bench import BENCH_MODEL, bench_datasets, emit
from fvla.train.config import NAMED, Named, TrainConfig
from fvla.train.evaluate import episode_errors, paired_difference, reference_errors, summarise
from fvla.train.trainer import train

REFERENCE = "fisheye-vla"


def ablation_shards(cache: Path, robot_shards: Path, name: str, named: Named,
                    log: Callable[[str], None]) -> Path:
    """The robot shards ``named`` needs: the bench's own where they were built so, else the
    bench's robot episodes rebuilt with its shard settings into ``cache / ablations / name``."""
    manifest = read_manifest(robot_shards)
    if not named.unmet(manifest):
        return robot_shards
    out = cache / "ablations" / name / "dataset"
    try:
        if not named.unmet(read_manifest(out)):
            return out
    except (OSError, ValueError, FvlaError):
        pass
    settings = dict(named.shards)
    render = RenderConfig(**{**manifest["render_config"], **_known(RenderConfig, settings)})
    dataset = DatasetConfig(**{**manifest["dataset_config"], **_known(DatasetConfig, settings)})
    session = cache / "session"
    shutil.rmtree(out, ignore_errors=True)
    build(robot_shards.parent, load_camera(session / "handheld" / "camera.json"), out, render, dataset,
          arms=session / "robot" / "truth" / "arms.json", log=log)
    unmet = named.unmet(read_manifest(out))
    if unmet:
        raise FvlaError(f"the {name} shards came out without {', '.join(unmet)}")
    return out


def _known(cls, settings: dict) -> dict:
    names = {f.name for f in fields(cls)}
    return {k: v for k, v in settings.items() if k in names}


def main_bench_ablations(seeds: int, steps: int, cache: Path, draws: int = 4, human: int = 8, robot: int = 9,
                         seconds: float = 6.0, names: tuple[str, ...] = tuple(NAMED)) -> dict:
    started = time.perf_counter()
    if REFERENCE not in names:
        names = (REFERENCE, *names)
    unknown = [n for n in names if n not in NAMED]
    if unknown:
        raise FvlaError(f"no named configuration {', '.join(unknown)}; choose from {', '.join(NAMED)}")
    _, robot_shards = bench_datasets(cache, human, robot, seconds)
    shards = {}
    for name in names:
        t0 = time.perf_counter()
        shards[name] = ablation_shards(cache, robot_shards, name, NAMED[name],
                                       log=lambda m: print(f"fvla-train bench-ablations: {name}: {m}", flush=True))
        split = read_manifest(shards[name])["splits"]
        emit({"bench": "ablation-data", "config": name, "shards": str(shards[name]),
              "train_samples": split["train"]["samples"], "val_samples": split["val"]["samples"],
              "seconds": round(time.perf_counter() - t0, 1)})
    runs_root = cache / "ablation-runs"
    shutil.rmtree(runs_root, ignore_errors=True)  # every run trains from the start
    per: dict[str, list[dict]] = {n: [] for n in names}
    paired: dict[str, list[dict]] = {n: [] for n in names if n != REFERENCE}
    references = {}
    for seed in range(seeds):
        config = TrainConfig(batch_size=8, lr=1e-3, warmup_steps=20, workers=0, seed=seed, log_every=50,
                             checkpoint_every=10**6, shuffle_buffer=256, ema_decay=0.99, steps=steps)
        errors = {}
        for name in names:
            named = NAMED[name]
            model = replace(BENCH_MODEL, **changed_settings(named.model))  # its changes, at the bench's size
            run = runs_root / f"seed{seed}" / name
            t0 = time.perf_counter()
            trained = train(shards[name], run, model, config)
            train_s = time.perf_counter() - t0
            errors[name], refs, count = episode_errors(run, shards[name], "val", seed=seed, chunk_samples=draws)
            references = reference_errors(refs, seed)
            result = {**summarise(errors[name], seed), **references}
            per[name].append(result)
            emit({"bench": "ablation-run", "seed": seed, "config": name, "chunk_samples": draws, **result,
                  "samples": count, "episodes": len(errors[name]), "final_loss": trained["final_loss"],
                  "samples_per_s": round(steps * config.batch_size / train_s, 1)})
        for name in paired:
            same = errors[name].keys() == errors[REFERENCE].keys() and all(
                len(errors[name][e]) == len(errors[REFERENCE][e]) for e in errors[name])
            if not same:
                raise FvlaError(f"the {name} shards hold other validation samples than {REFERENCE}'s; "
                                "rebuild them (delete the bench cache's ablations folder)")
            difference = paired_difference(errors[name], errors[REFERENCE], seed)
            paired[name].append(difference)
            emit({"bench": "ablation-gain", "seed": seed, "config": name, "vs": REFERENCE, **difference})
    summary = {name: {"endpoint_error_mm": round(float(np.mean([r["endpoint_error_mm"] for r in rs])), 3),
                      "seed_means_mm": [r["endpoint_error_mm"] for r in rs],
                      **({"vs_fisheye_vla_mm": round(float(np.mean([d["mean_mm"] for d in paired[name]])), 3),
                          "vs_seed_means_mm": [d["mean_mm"] for d in paired[name]],
                          "vs_seed_ci95_mm": [d["ci95_mm"] for d in paired[name]]} if name in paired else {})}
               for name, rs in per.items()}
    line = {"bench": "ablations", "seeds": seeds, "steps": steps, "expected_chunk_draws": draws,
            "model": "width 64, 2+2 layers", "robot-only": True, **references, "configs": summary,
            "seconds": round(time.perf_counter() - started, 1)}
    emit(line)
    return line
