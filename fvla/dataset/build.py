"""``fvla-dataset build WORK``: the episodes' samples, then the shards, statistics and manifest.

Per episode (in parallel processes, skipped when up to date) :mod:`fvla.dataset.samples` renders
``WORK/<episode>/samples.tar`` from the video and its tracks: ``track.csv`` for a human episode,
the MCAP and ``arms.json`` for a robot one. Then every episode's samples are cut, in episode id
order, into shards of about ``shard_target_mb`` per split (``train-000000.tar``, ``val-...``)
under the dataset folder, with ``manifest.json`` written last (see :mod:`fvla.dataset.manifest`).
The same inputs give byte-identical shards and manifest.
"""

from __future__ import annotations

import fnmatch
import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

from fvla.calibrate.arms import ArmMount, load_arms
from fvla.calibrate.camera import FisheyeCamera
from fvla.collect.ingest import EpisodeRecord, episode_dir, raw_folder, read_index, sha256_file
from fvla.collect.raw import objects_csv, read_frames_csv, read_objects_csv
from fvla.collect.recording import read_robot_recording
from fvla.dataset.config import DatasetConfig
from fvla.dataset.manifest import arms_record, assemble_shards, calibration_hashes, json_digest
from fvla.dataset.samples import SAMPLES_FILE, render_episode
from fvla.dataset.trajectories import EpisodeTracks, human_tracks, robot_tracks
from fvla.errors import FvlaError
from fvla.executor import Executor, ExecutorConfig, make_executor
from fvla.render.config import RenderConfig
from fvla.threads import one_thread
from fvla.tracking import stage_state

VERSION = 1
# Settings that change what a sample holds (the others only change how shards are cut).
SAMPLE_SETTINGS = ("horizon", "action_rate_hz", "action_mode", "arm_slots", "frame_stride", "image_format", "jpeg_quality",
                   "robot_max_gap_s", "view_rule", "front_fov_deg")


def episode_source(work: Path, record: EpisodeRecord, mounts: dict[str, ArmMount] | None) -> tuple[str, Path]:
    """What the episode's poses come from: ("track", track.csv) or ("robot", the .mcap)."""
    if record.domain == "robot":
        if not record.robot_log:
            raise FvlaError("a robot episode without its .mcap has no end-effector poses; record it "
                            "with the robot log beside the video, or mark it human in episodes.csv")
        if mounts is None:
            raise FvlaError("a robot episode needs the arms' calibration; pass --arms arms.json "
                            "(fvla-calibrate arms)")
        return "robot", raw_folder(work) / record.robot_log
    track = episode_dir(work, record.episode) / "track.csv"
    if not track.exists():
        raise FvlaError("not tracked yet (no track.csv); run fvla-track run or fvla-dataset run")
    return "track", track


def load_tracks(work: Path, record: EpisodeRecord, config: DatasetConfig,
                mounts: dict[str, ArmMount] | None) -> EpisodeTracks:
    kind, path = episode_source(work, record, mounts)
    stamps = read_frames_csv(episode_dir(work, record.episode) / "frames.csv")
    if kind == "robot":
        return robot_tracks(read_robot_recording(path), mounts, stamps, config.slots, config.robot_max_gap_s)
    return human_tracks(path, stamps, config.slots)


def fingerprint(work: Path, record: EpisodeRecord, camera: FisheyeCamera, render_config: RenderConfig,
                config: DatasetConfig, mounts: dict[str, ArmMount] | None) -> str:
    kind, path = episode_source(work, record, mounts)
    data = {"version": VERSION, "video": record.sha256, "frames": record.frames, "domain": record.domain,
            "instruction": record.instruction, "camera": camera.to_dict(), "render": asdict(render_config),
            "dataset": {k: getattr(config, k) for k in SAMPLE_SETTINGS}, "poses": sha256_file(path),
            "stamps": sha256_file(episode_dir(work, record.episode) / "frames.csv")}
    if kind == "robot":
        data["arms"] = arms_record(mounts)
    if config.view_rule == "object":
        objects = objects_csv(raw_folder(work) / record.source)
        if not objects.exists():
            raise FvlaError(f"view_rule=object needs {objects.name} (name,slot,x,y,z: the objects its "
                            "instruction names, camera frame) beside the video")
        data["objects"] = sha256_file(objects)
    return json_digest(data)


def _render_job(work: str, episode: str, camera_dict: dict, render_config: RenderConfig,
                config: DatasetConfig, mounts: dict[str, ArmMount] | None) -> dict:
    """One episode's samples (run in a worker process; everything it needs comes as arguments)."""
    work_path = Path(work)
    record = next(r for r in read_index(work_path) if r.episode == episode)
    tracks = load_tracks(work_path, record, config, mounts)
    meta = {"episode": record.episode, "domain": record.domain, "instruction": record.instruction,
            "slots": [s.name if s else None for s in tracks.slots]}
    video = raw_folder(work_path) / record.source
    objects = read_objects_csv(objects_csv(video)) if config.view_rule == "object" else None
    started = time.perf_counter()
    # The decoder's threads already fill the cores (a single thread each renders 10-15% faster here).
    with one_thread():
        summary = render_episode(video, tracks, FisheyeCamera.from_dict(camera_dict), render_config, config,
                                 meta, episode_dir(work_path, episode) / SAMPLES_FILE, objects)
    return {**summary, "domain": record.domain, "instruction": record.instruction, "source": tracks.source,
            "slots": meta["slots"], "render_s": round(time.perf_counter() - started, 2)}


def build_samples(work: Path, camera: FisheyeCamera, render_config: RenderConfig, config: DatasetConfig,
                  mounts: dict[str, ArmMount] | None, episodes: str = "*",
                  log: Callable[[str], None] = lambda m: None,
                  executor: Executor | None = None) -> tuple[dict, dict[str, dict]]:
    """Render every episode whose samples are not up to date; returns the run's summary and,
    per usable episode, its sample summary (from this run or the last)."""
    started = time.perf_counter()
    records = [r for r in read_index(work) if fnmatch.fnmatch(r.episode, episodes)]
    if not records:
        raise FvlaError(f"{work}: no ingested episode matches {episodes!r}")
    failed: dict[str, str] = {}
    jobs: dict[str, str] = {}
    unchanged = 0
    for rec in records:
        folder = episode_dir(work, rec.episode)
        try:
            key = fingerprint(work, rec, camera, render_config, config, mounts)
        except FvlaError as exc:
            failed[rec.episode] = str(exc)
            log(f"  {rec.episode}: failed: {exc}")
            continue
        if stage_state.up_to_date(folder, "samples", key, (SAMPLES_FILE,)):
            unchanged += 1
        else:
            stage_state.forget(folder, "samples")
            jobs[rec.episode] = key
    done = 0

    def finish(episode: str, summary: dict) -> None:
        nonlocal done
        stage_state.record(episode_dir(work, episode), "samples", jobs[episode], summary)
        done += 1
        log(f"[samples {done}/{len(jobs)}] {episode}: {summary['samples']} samples of {summary['frames']} frames "
            f"in {summary['render_s']} s")

    executor = executor or make_executor(ExecutorConfig(workers=config.processes))
    jobs_args = {ep: (str(work), ep, camera.to_dict(), render_config, config, mounts) for ep in jobs}
    for episode, outcome in executor.map(_render_job, jobs_args):
        if isinstance(outcome, FvlaError):
            failed[episode] = str(outcome)
            log(f"  {episode}: failed: {outcome}")
        else:
            finish(episode, outcome)
    summaries = {}
    for rec in records:
        if rec.episode in failed:
            continue
        try:
            summaries[rec.episode] = json.loads((episode_dir(work, rec.episode) / "samples.json").read_text())["summary"]
        except (OSError, ValueError, KeyError):
            failed.setdefault(rec.episode, "no samples")
    rendered = [s for e, s in summaries.items() if e in jobs]
    return ({"episodes": len(records), "rendered": len(rendered), "unchanged": unchanged,
             "failed": len(failed), "failures": dict(sorted(failed.items())),
             "samples": sum(s["samples"] for s in summaries.values()),
             "seconds": round(time.perf_counter() - started, 2)}, summaries)


def build(work: str | Path, camera: FisheyeCamera, out: str | Path | None = None,
          render_config: RenderConfig = RenderConfig(), config: DatasetConfig = DatasetConfig(),
          arms: str | Path | None = None, grippers: list | None = None, episodes: str = "*",
          log: Callable[[str], None] = lambda m: None, executor: Executor | None = None) -> dict:
    """Samples for every episode of ``work`` (on ``executor``: a local pool by default), then
    shards and manifest in ``out`` (default ``WORK/dataset``). Returns the summary."""
    work = Path(work)
    out = Path(out) if out is not None else work / "dataset"
    mounts = load_arms(arms) if arms is not None else None
    run, summaries = build_samples(work, camera, render_config, config, mounts, episodes, log, executor)
    if not summaries:
        raise FvlaError(f"{work}: no episode gave samples ({'; '.join(f'{e}: {m}' for e, m in run['failures'].items())})")
    started = time.perf_counter()
    manifest = assemble_shards(work, out, summaries, config, render_config, camera,
                               calibration_hashes(camera, grippers, mounts))
    shards_s = round(time.perf_counter() - started, 2)
    splits = ", ".join(f"{k} {v['samples']}" for k, v in manifest["splits"].items())
    log(f"shards: {len(manifest['shards'])} in {out} ({splits} samples)")
    return {**run, "shards": len(manifest["shards"]), "splits": {k: v["samples"] for k, v in manifest["splits"].items()},
            "reasons": manifest["reasons"], "shards_s": shards_s, "out": str(out)}

