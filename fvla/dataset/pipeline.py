"""``fvla-dataset run``: the whole pipeline over a raw folder, in one command.

ingest → detect → smooth → state (given state models or finger tags) → samples and shards, each
stage skipping what is up to date and isolating an episode that fails (robot episodes skip the
tracking stages: their poses come from their MCAP); it ends with a summary
table (episodes, frames, samples, coverage, time per stage) and a Rerun recording of one episode.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from fvla.calibrate.camera import load_camera
from fvla.executor import Executor
from fvla.collect.ingest import ingest
from fvla.dataset.build import build
from fvla.dataset.config import DatasetConfig
from fvla.dataset.manifest import read_manifest
from fvla.render.config import RenderConfig
from fvla.tracking.config import DetectConfig, StateConfig
from fvla.tracking.detect import detect, load_grippers
from fvla.tracking.smooth import smooth
from fvla.tracking.smoother import SmoothConfig
from fvla.tracking.state import load_models, state
from fvla.tracking.view import ViewConfig, write_view

CONFIGS = (DetectConfig, SmoothConfig, StateConfig, RenderConfig, DatasetConfig)


@dataclass
class PipelineInputs:
    raw: Path
    camera: Path
    grippers: list[Path]
    out: Path  # the work folder
    state_models: list[Path] = field(default_factory=list)
    arms: Path | None = None
    dataset: Path | None = None  # default WORK/dataset
    episodes: str = "*"
    view: bool = True  # write a Rerun recording of one episode
    executor: Executor | None = None  # where episodes run (None: in this process; build keeps its own pool)


# The domains whose poses come from tracking the grippers' tags: a robot episode's come from its
# MCAP through arms.json (build.episode_source), so the pipeline spends no detection on it.
TRACKED_DOMAINS = ("human",)


def run_pipeline(inputs: PipelineInputs, configs: tuple = tuple(c() for c in CONFIGS),
                 log: Callable[[str], None] = lambda m: None) -> dict:
    """Every stage in order; returns each stage's summary and the table's rows."""
    detect_config, smooth_config, state_config, render_config, dataset_config = configs
    camera = load_camera(inputs.camera)
    grippers = load_grippers(inputs.grippers)
    load_models(inputs.state_models, grippers)  # a wrong model fails before hours of detection
    times: dict[str, float] = {}
    out: dict = {}

    def stage(name: str, body: Callable[[], dict]) -> dict:
        log(f"── {name}")
        started = time.perf_counter()
        out[name] = body()
        times[name] = round(time.perf_counter() - started, 2)
        return out[name]

    stage("ingest", lambda: ingest(inputs.raw, inputs.out, camera, camera_path=inputs.camera, log=log,
                                   executor=inputs.executor))
    run_on = inputs.executor
    detected = stage("detect", lambda: detect(inputs.out, camera, grippers, detect_config, inputs.episodes, log=log,
                                              executor=run_on, domains=TRACKED_DOMAINS))
    if detected["other_domains"]:
        log(f"  {detected['other_domains']} robot episode(s) not tracked: their poses come from their MCAP")
    stage("smooth", lambda: smooth(inputs.out, camera, grippers, smooth_config, inputs.episodes, log=log,
                                   executor=run_on, domains=TRACKED_DOMAINS))
    if inputs.state_models or any(g.finger_tags for g in grippers):
        stage("state", lambda: state(inputs.out, camera, grippers, inputs.state_models, state_config, inputs.episodes,
                                     log=log, executor=run_on, domains=TRACKED_DOMAINS))
    built = stage("build", lambda: build(inputs.out, camera, inputs.dataset, render_config, dataset_config,
                                         inputs.arms, grippers, inputs.episodes, log=log, executor=run_on))
    manifest = read_manifest(built["out"])
    if inputs.view:
        stage("view", lambda: {"rrd": _view_one(inputs.out, camera, grippers, manifest, log)})
    out["seconds"] = times
    out["table"] = summary_table(manifest, built["failures"], times)
    return out


def _view_one(work: Path, camera, grippers, manifest: dict, log) -> str:
    tracked = [e for e, v in manifest["episodes"].items() if v["source"] == "track.csv" and v["samples"]]
    if not tracked:
        return ""
    path = write_view(work, tracked[0], camera, grippers, config=ViewConfig())
    log(f"rerun: {path} (open it with: rerun {path})")
    return str(path)


def summary_table(manifest: dict, failures: dict[str, str], times: dict[str, float]) -> str:
    """The closing table: per episode domain, frames, samples, coverage (samples / frames) and the
    reasons frames were left out; the episodes that failed; then the time per stage."""
    lines = [f"{'episode':<24} {'domain':<6} {'split':<5} {'frames':>6} {'samples':>7} {'coverage':>8}  left out"]
    total_f = total_s = 0
    for episode, e in manifest["episodes"].items():
        left = ", ".join(f"{k} {v}" for k, v in e["reasons"].items() if v) or "-"
        lines.append(f"{episode:<24} {e['domain']:<6} {e['split']:<5} {e['frames']:>6} {e['samples']:>7} "
                     f"{e['samples'] / max(e['frames'], 1):>8.0%}  {left}")
        total_f += e["frames"]
        total_s += e["samples"]
    lines.append(f"{'all':<24} {'':<6} {'':<5} {total_f:>6} {total_s:>7} {total_s / max(total_f, 1):>8.0%}")
    for name, e in failures.items():
        lines.append(f"{name:<24} failed: {e}")
    lines.append("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in times.items()))
    return "\n".join(lines)

