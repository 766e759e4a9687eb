"""``fvla-track smooth``: every detected episode's tracks through the GTSAM smoother.

Reads ``tags.csv`` (the corners: used ones, and those left out only because a planar flip could
not be settled frame by frame: the motion prior settles it) and ``poses.csv`` (starting poses)
of ``fvla-track detect``; writes ``track.csv`` (status ``measured``, ``interpolated`` or
``lost``; a frame whose sigma exceeds the bounds is ``lost``: not trusted downstream),
``track_sigma.csv`` (``frame,t_ns,gripper,pos_sigma_mm,rot_sigma_deg,trusted``) and last
``smooth.json`` (segments per gripper, statuses, the fingerprint of the detections and settings).
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Collection

import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.calibrate.gripper import Gripper
from fvla.collect.raw import DOMAINS, read_frames_csv
from fvla.collect.ingest import EpisodeRecord, episode_dir
from fvla.executor import Executor
from fvla.errors import FvlaError
from fvla.files import read_csv_rows, write_csv_atomic
from fvla.trackfile import TRACK_COLUMNS, read_track, row_pose, track_row
from fvla.tracking import stage_state
from fvla.tracking.detections import read_tags
from fvla.tracking.smoother import (FrameCorners, SmoothConfig, SmoothResult, smooth_gripper,
                                   track_gripper_fixed_lag)

SIGMA_COLUMNS = ("frame", "t_ns", "gripper", "pos_sigma_mm", "rot_sigma_deg", "trusted")
SMOOTHED_FROM = ("", "ambiguous")  # tags.csv's ``rejected`` values whose corners the smoother uses


def episode_inputs(folder: Path, camera: FisheyeCamera, grippers: list[Gripper]
                   ) -> tuple[np.ndarray, dict[str, dict[int, FrameCorners]], dict[str, dict[int, np.ndarray]]]:
    """An episode's stamps, and per gripper its frames' corners and per-frame poses."""
    stamps = read_frames_csv(folder / "frames.csv")
    rows: dict[tuple[str, int], list] = {}
    body = {g.name: set(g.tag_ids) for g in grippers}  # finger tags move: they measure the jaw, not the pose
    for r in read_tags(folder / "tags.csv", used_only=False):
        if r.rejected in SMOOTHED_FROM and r.tag_id in body.get(r.gripper, ()):
            rows.setdefault((r.gripper, r.frame), []).append(r)
    corners: dict[str, dict[int, FrameCorners]] = {g.name: {} for g in grippers}
    for (name, frame), tags in rows.items():
        if name not in corners:
            continue
        uv = np.concatenate([t.corners_px for t in tags])
        rays, valid = camera.unproject(uv)
        if valid.all():
            corners[name][frame] = FrameCorners(frame, tuple(t.tag_id for t in tags), uv, rays)
    seeds: dict[str, dict[int, np.ndarray]] = {g.name: {} for g in grippers}
    for row in read_track(folder / "poses.csv"):
        if row["status"] == "measured" and row["gripper"] in seeds:
            seeds[row["gripper"]][int(row["frame"])] = row_pose(row)
    return stamps, corners, seeds


def smooth_episode(folder: Path, camera: FisheyeCamera, grippers: list[Gripper],
                   config: SmoothConfig) -> dict:
    """Smooth one detected episode and write its files; returns its summary."""
    stamps, corners, seeds = episode_inputs(folder, camera, grippers)
    solve = smooth_gripper if config.mode == "batch" else track_gripper_fixed_lag
    results = {g.name: solve(camera, g, stamps, corners[g.name], seeds[g.name], config) for g in grippers}
    write_smoothed(folder, stamps, results)
    summary = {}
    for name, r in results.items():
        status = Counter("untrusted" if (f.status != "lost" and not f.trusted) else f.status for f in r.frames)
        summary[name] = {"segments": r.segments, **{k: status[k] for k in ("measured", "interpolated", "untrusted", "lost")},
                         "median_sigma_mm": _median([f.pos_sigma_mm for f in r.frames if f.trusted]),
                         "seconds": round(r.seconds, 2), "unsolved": r.failures}
    return summary


def write_smoothed(folder: Path, stamps: np.ndarray, results: dict[str, SmoothResult]) -> None:
    track, sigma = [], []
    for k, t_ns in enumerate(stamps.tolist()):
        for name, r in results.items():
            f = r.frames[k]
            if f.T_cam_gripper is not None and f.trusted:
                track.append(track_row(k, t_ns, name, f.T_cam_gripper, f.status, f.n_tags, f.reproj_px))
            else:
                track.append(track_row(k, t_ns, name, None, "lost", f.n_tags, None))
            if f.T_cam_gripper is not None:
                sigma.append([k, t_ns, name, f"{f.pos_sigma_mm:.3f}", f"{f.rot_sigma_deg:.3f}", int(f.trusted)])
            else:
                sigma.append([k, t_ns, name, "", "", 0])
    write_csv_atomic(folder / "track_sigma.csv", SIGMA_COLUMNS, sigma)
    write_csv_atomic(folder / "track.csv", TRACK_COLUMNS, track)


def read_sigmas(path: Path) -> dict[tuple[int, str], tuple[float, float]]:
    """``track_sigma.csv``'s (frame, gripper) -> (position sigma mm, rotation sigma deg), for the
    frames the smoother gave a pose; empty when the episode was not smoothed."""
    if not path.exists():
        return {}
    rows = read_csv_rows(path, SIGMA_COLUMNS, "track_sigma.csv", "run fvla-track smooth first")
    return {(int(r["frame"]), r["gripper"]): (float(r["pos_sigma_mm"]), float(r["rot_sigma_deg"]))
            for r in rows if r["pos_sigma_mm"]}


def smooth_job(work: str, record: EpisodeRecord, camera: FisheyeCamera, grippers: list[Gripper],
               config: SmoothConfig) -> dict:
    """One episode, as an executor runs it."""
    return smooth_episode(episode_dir(Path(work), record.episode), camera, grippers, config)


def smooth(work: str | Path, camera: FisheyeCamera, grippers: list[Gripper],
           config: SmoothConfig = SmoothConfig(), episodes: str = "*",
           log: Callable[[str], None] = lambda m: None, executor: Executor | None = None,
           domains: Collection[str] = DOMAINS) -> dict:
    """Smooth every detected episode of ``work`` (matching ``episodes``, of one of ``domains``);
    an episode that fails (or was never detected) is reported and skipped. Returns the run's
    summary."""

    def key_of(record, folder: Path) -> str:
        detected = stage_state.fingerprint_of(folder, "detect")
        if detected is None:
            raise FvlaError("not detected yet; run fvla-track detect (or run) first")
        return hashlib.sha256(json.dumps({"detect": detected, "config": asdict(config),
                                          "grippers": [g.to_dict() for g in grippers]}, sort_keys=True).encode()).hexdigest()

    def describe(summary: dict) -> str:
        text = "; ".join(f"{name} {s['segments']} segment(s), {s['measured']} measured, {s['interpolated']} "
                         f"interpolated, {s['untrusted']} untrusted, {s['lost']} lost" for name, s in summary.items())
        frames = sum(s[k] for s in summary.values() for k in ("measured", "interpolated", "untrusted", "lost"))
        if sum(s["untrusted"] for s in summary.values()) > 0.1 * frames:  # the bound may suit another camera
            text += (f" (untrusted: sigma over max_sigma_mm={config.max_sigma_mm:g} or max_sigma_deg="
                     f"{config.max_sigma_deg:g}, written as lost; a coarser camera or smaller tags may call for "
                     "--set max_sigma_mm=...)")
        return text

    return stage_state.run_episodes(Path(work), "smooth", episodes, ("track.csv", "track_sigma.csv"), key_of,
                                    smooth_job, (camera, grippers, config), describe, log, executor, domains)[0]


def _median(values: list[float]) -> float | None:
    return round(float(np.median(values)), 3) if values else None
