"""``fvla-track detect``: every ingested episode's tag detections, coverage and per-frame poses.

Per episode it writes into ``WORK/<episode>/`` the files of :mod:`fvla.tracking.detections`
(``tags.csv``, ``coverage.csv``), ``poses.csv`` (the per-frame poses in track.csv's columns,
status ``measured`` or ``lost``, ``open`` empty), ``track.csv`` (the same, until the smoother
replaces it) and last ``detect.json``, its summary and the fingerprint of its inputs: an episode
whose fingerprint is unchanged is not redone.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections import Counter
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Collection, Iterable, Iterator

import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.calibrate.gripper import Gripper
from fvla.collect.ingest import EpisodeRecord, episode_dir, open_episode
from fvla.collect.raw import DOMAINS, read_frames_csv
from fvla.executor import Executor
from fvla.errors import FvlaError
from fvla.files import write_csv_atomic
from fvla.threads import one_thread
from fvla.trackfile import TRACK_COLUMNS, track_row
from fvla.tracking import stage_state
from fvla.tracking.background import SceneSampler, write_scene
from fvla.tracking.config import DetectConfig
from fvla.tracking.detections import COVERAGE_COLUMNS, TAG_COLUMNS
from fvla.tracking.tracker import REASONS, GripperFrame, GripperTracker, check_disjoint

VERSION = 3  # 2: background.png; 3: its pixels that changed during the episode unknown
FILES = ("tags.csv", "coverage.csv", "poses.csv", "track.csv")  # and background.png, where there are enough frames


def fingerprint(record: EpisodeRecord, camera: FisheyeCamera, grippers: list[Gripper],
                config: DetectConfig) -> str:
    """What an episode's detections depend on: the video, the calibrations, the settings."""
    data = {"version": VERSION, "video": record.sha256, "frames": record.frames,
            "camera": camera.to_dict(), "grippers": [g.to_dict() for g in grippers], "config": asdict(config)}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def track_frames(frames: Iterable[tuple[int, int, np.ndarray]], stamps_ns: np.ndarray,
                 camera: FisheyeCamera, grippers: list[Gripper], config: DetectConfig,
                 progress: Callable[[int], None] = lambda k: None, scene: SceneSampler | None = None
                 ) -> tuple[list[list[GripperFrame]], GripperTracker, str]:
    """Run the tracker over ``(index, t_ns, grey)`` frames; frames the reader could not deliver
    (it failed part-way) come back as ``decode_failed``. Returns per frame the grippers'
    results, the tracker (for its counts) and the decoding error, if any. ``scene`` is offered
    every frame with its measured poses."""
    tracker = GripperTracker(camera, grippers, config)
    results: list[list[GripperFrame]] = []
    error = ""
    iterator: Iterator = iter(frames)
    while len(results) < len(stamps_ns):
        try:
            item = next(iterator)
        except StopIteration:
            break
        except FvlaError as exc:
            error = str(exc)
            break
        index, t_ns, grey = item
        while len(results) < index:  # frames the decoder skipped
            results.append([GripperFrame(g.name, "decode_failed", None, (), ()) for g in grippers])
        results.append(tracker.process(t_ns, grey))
        if scene is not None:
            scene.offer(index, grey, {g.gripper: g.fit.T_cam_gripper if g.fit else None for g in results[-1]})
        progress(index)
    while len(results) < len(stamps_ns):
        results.append([GripperFrame(g.name, "decode_failed", None, (), ()) for g in grippers])
    return results, tracker, error


def write_outputs(folder: Path, stamps_ns: np.ndarray, results: list[list[GripperFrame]]) -> None:
    """tags.csv, coverage.csv, poses.csv (the per-frame poses, which the smoother starts from)
    and track.csv (the same until the smoother replaces it) of one episode, each atomically."""
    tags, coverage, track = [], [], []
    for frame, (t_ns, per_gripper) in enumerate(zip(stamps_ns.tolist(), results)):
        for g in per_gripper:
            for s in g.tags:
                tags.append([frame, t_ns, g.gripper, s.tag_id, s.view, f"{s.decision_margin:.1f}", s.hamming,
                             s.rejected, *(f"{v:.4f}" for v in s.corners_px.ravel()),
                             *(("", "") if s.blur_px is None else (f"{v:.3f}" for v in s.blur_px))])
            used = len(g.fit.tag_ids) if g.fit else 0
            coverage.append([frame, t_ns, g.gripper, g.reason, len({s.tag_id for s in g.tags}), used,
                             ";".join(g.views)])
            if g.fit is not None:
                track.append(track_row(frame, t_ns, g.gripper, g.fit.T_cam_gripper, "measured", used, g.fit.reproj_px))
            else:
                track.append(track_row(frame, t_ns, g.gripper, None, "lost", 0, None))
    write_csv_atomic(folder / "tags.csv", TAG_COLUMNS, tags)
    write_csv_atomic(folder / "coverage.csv", COVERAGE_COLUMNS, coverage)
    write_csv_atomic(folder / "poses.csv", TRACK_COLUMNS, track)
    write_csv_atomic(folder / "track.csv", TRACK_COLUMNS, track)


def summarise(results: list[list[GripperFrame]], grippers: list[Gripper]) -> dict:
    out = {}
    for k, g in enumerate(grippers):
        frames = [r[k] for r in results]
        reasons = Counter(f.reason for f in frames)
        fits = [f.fit for f in frames if f.fit is not None]
        rejected = Counter(s.rejected for f in frames for s in f.tags if s.rejected)
        out[g.name] = {
            "measured": reasons["measured"], "frames": len(frames),
            "reasons": {r: reasons[r] for r in REASONS if reasons[r]},
            "tags_rejected": dict(sorted(rejected.items())),
            "mean_tags": round(float(np.mean([len(f.tag_ids) for f in fits])), 2) if fits else 0.0,
            "median_reproj_px": round(float(np.median([f.reproj_px for f in fits])), 3) if fits else None,
            # fits the prediction alone explained (PnP skipped), and planar flips it settled
            "poses_from_prediction": sum(f.ambiguity == "predicted" for f in fits),
            "flips_settled_by_prediction": sum(f.ambiguity == "resolved" for f in fits),
        }
    return out


def detect_episode(work: Path, record: EpisodeRecord, camera: FisheyeCamera, grippers: list[Gripper],
                   config: DetectConfig, log: Callable[[str], None] = lambda m: None) -> dict:
    """Track one ingested episode and write its files; returns its summary."""
    folder = episode_dir(work, record.episode)
    camera.check_image_size(record.width, record.height, what=f"episode {record.episode}")
    stamps = read_frames_csv(folder / "frames.csv")
    log(f"  {record.episode}: {record.frames} frames")
    started = time.perf_counter()
    last_note = [started]

    def progress(index: int) -> None:
        now = time.perf_counter()
        if now - last_note[0] > 10.0:
            last_note[0] = now
            log(f"  {record.episode}: frame {index + 1}/{len(stamps)} ({(index + 1) / (now - started):.1f} frames/s)")

    # One thread for BLAS and OpenCV: the reader's decoder holds the other core, and the same
    # pools in a pool or Ray worker (held to its share) give the same bytes as here.
    sampler = SceneSampler(camera, grippers, len(stamps), config.background_frames, config.background_pad_m)
    with open_episode(work, record.episode, colour="grey") as reader, one_thread():
        frames = ((f.index, f.t_ns, f.image) for f in reader)
        results, tracker, error = track_frames(frames, stamps, camera, grippers, config, progress, sampler)
        scene_started = time.perf_counter()
        scene = sampler.scene(config.background_min_frames, config.background_tolerance, config.background_agreement)
        scene_seconds = time.perf_counter() - scene_started
    seconds = time.perf_counter() - started
    write_outputs(folder, stamps, results)
    write_scene(folder, scene)
    summary = {"episode": record.episode, "frames": len(stamps), "seconds": round(seconds, 2),
               "frames_per_s": round(len(stamps) / max(seconds, 1e-9), 1),
               "background": {"samples": len(sampler.images), "written": scene is not None,
                              "seconds": round(scene_seconds, 2)},
               "grippers": summarise(results, grippers),
               "unowned_tag_ids": {str(k): v for k, v in sorted(tracker.unowned.items())}}
    if error:
        summary["decode_error"] = error
    return summary


def detect_job(work: str, record: EpisodeRecord, camera: FisheyeCamera, grippers: list[Gripper],
               config: DetectConfig) -> dict:
    """One episode, as an executor runs it."""
    return detect_episode(Path(work), record, camera, grippers, config)


def detect(work: str | Path, camera: FisheyeCamera, grippers: list[Gripper],
           config: DetectConfig = DetectConfig(), episodes: str = "*",
           log: Callable[[str], None] = lambda m: None, executor: Executor | None = None,
           domains: Collection[str] = DOMAINS) -> dict:
    """Detect in every ingested episode of ``work`` (those matching the ``episodes`` pattern, of
    one of ``domains``); an episode that fails is reported and skipped. Returns the run's summary."""
    check_disjoint(grippers)
    work = Path(work)
    run, done = stage_state.run_episodes(
        work, "detect", episodes, FILES,
        key_of=lambda record, folder: fingerprint(record, camera, grippers, config),
        job=detect_job, args=(camera, grippers, config), describe=_episode_line, log=log, executor=executor,
        domains=domains)
    return {**run, "frames": sum(s["frames"] for s in done),
            "gripper_frames_measured": sum(g["measured"] for s in done for g in s["grippers"].values())}


def _episode_line(summary: dict) -> str:
    parts = []
    for name, g in summary["grippers"].items():
        lost = ", ".join(f"{r} {n}" for r, n in g["reasons"].items() if r != "measured")
        parts.append(f"{name} {g['measured']}/{g['frames']} measured" + (f" ({lost})" if lost else ""))
    unowned = summary["unowned_tag_ids"]
    if unowned:
        parts.append(f"tag ids no gripper owns: {', '.join(unowned)} (check the --gripper files)")
    if "decode_error" in summary:
        parts.append(summary["decode_error"])
    return "; ".join(parts) + f"; {summary['frames_per_s']:g} frames/s"


def load_grippers(paths: Iterable[str | Path]) -> list[Gripper]:
    from fvla.calibrate.gripper import load_gripper

    grippers = [load_gripper(p) for p in paths]
    if not grippers:
        raise FvlaError("give at least one --gripper gripper.json")
    check_disjoint(grippers)
    return grippers
