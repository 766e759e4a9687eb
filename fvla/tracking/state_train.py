"""``fvla-calibrate state``: a gripper's open/closed classifier from a short labelled clip.

The clip is tracked like any episode (ingest, detect, smooth, into a work folder of its own);
every labelled frame where the gripper was measured and its fingers can be in sight
(:mod:`fvla.tracking.sight`: a view of the body's back teaches the network nothing it could
use) gives ``augment_copies`` jaw views at its
pose jittered by the tracker's noise (the frame's sigma from the smoother, at least the
configured floor), and ``ensemble`` networks, each from its own seed, are fitted to them. Blocks
of frames are held out to report how their average does on frames it did not see.

``labels.csv``: ``start_frame,end_frame,state`` with inclusive frame ranges, state ``open`` or
``closed``; frames in no range are unlabelled.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.camera import FisheyeCamera
from fvla.calibrate.gripper import Gripper
from fvla.errors import FvlaError
from fvla.files import read_csv_rows
from fvla.tracking.background import read_scene
from fvla.tracking.smooth import read_sigmas
from fvla.tracking.config import StateConfig
from fvla.tracking.coverage import ClipViews, view_direction_gripper
from fvla.tracking.jaw import JawRenderer, JawViewConfig, crop_side_px
from fvla.tracking.sight import jaw_can_show
from fvla.tracking.state import ViewRequests, ViewTimer, episode_frames, measured_poses, render_requested
from fvla.tracking.state_model import JawEnsemble, StateModel, train_net

LABEL_COLUMNS = ("start_frame", "end_frame", "state")
LABEL_STATES = {"closed": 0, "open": 1}
UNLABELLED = -1


def read_labels(path: str | Path, frames: int) -> np.ndarray:
    """Per frame of a ``frames``-long clip: 1 open, 0 closed, -1 unlabelled."""
    labels = np.full(frames, UNLABELLED, dtype=np.int8)
    owner = np.full(frames, -1)
    rows = read_csv_rows(path, LABEL_COLUMNS, "labels.csv", "write one: start_frame,end_frame,state per range")
    if not rows:
        raise FvlaError(f"{path}: no ranges; label at least one range of frames open and one closed")
    for k, row in enumerate(rows, start=2):
        try:
            start, end = int(row["start_frame"]), int(row["end_frame"])
        except ValueError:
            raise FvlaError(f"{path}, line {k}: start_frame and end_frame must be whole frame numbers, "
                            f"got {row['start_frame']!r}, {row['end_frame']!r}") from None
        state = row["state"].strip().lower()
        if state not in LABEL_STATES:
            raise FvlaError(f"{path}, line {k}: state must be open or closed, got {row['state']!r}")
        if not 0 <= start <= end:
            raise FvlaError(f"{path}, line {k}: the range {start}-{end} must have 0 <= start_frame <= end_frame")
        if end >= frames:
            raise FvlaError(f"{path}, line {k}: the range {start}-{end} leaves the clip, whose frames are "
                            f"0-{frames - 1}")
        clash = owner[start:end + 1]
        if (clash >= 0).any():
            other = int(clash[clash >= 0][0])
            raise FvlaError(f"{path}, line {k}: the range {start}-{end} overlaps the range on line {other}; "
                            "each frame may have one label")
        owner[start:end + 1] = k
        labels[start:end + 1] = LABEL_STATES[state]
    return labels


def jittered(T: np.ndarray, pos_sigma_m: float, rot_sigma_rad: float, rng: np.random.Generator) -> np.ndarray:
    """``T_cam_gripper`` perturbed in the gripper frame, as the tracker's error would."""
    dT = se3.transform(se3.rotation_from_rotvec(rng.normal(0.0, rot_sigma_rad, 3)), rng.normal(0.0, pos_sigma_m, 3))
    return T @ dT


def view_config_for(kind: str, config: StateConfig) -> JawViewConfig:
    return JawViewConfig(kind=kind, size_px=config.view_px, supersample=config.view_supersample, margin=config.view_margin,
                         mask=config.view_mask and kind == "jaw", mask_region_m=config.view_mask_region_m,
                         priors=config.view_priors and kind == "jaw", finger_thickness_m=config.view_finger_thickness_m)


def train_state_model(work: Path, episode: str, camera: FisheyeCamera, gripper: Gripper, labels: np.ndarray,
                      config: StateConfig = StateConfig(), kind: str = "jaw") -> StateModel:
    """Train on a tracked episode of ``work`` with per-frame ``labels`` (-1: unlabelled).
    ``kind="crop"`` trains the same network on plain TCP crops (the bench's baseline)."""
    folder = work.joinpath(*episode.split("/"))
    poses = measured_poses(folder, gripper.name)
    if not poses:
        raise FvlaError(f"gripper {gripper.name!r} is never tracked in the clip {episode!r}: its tags were not seen "
                        "in any frame; record it in view of the camera (and check --gripper and --camera)")
    labelled = {k: T for k, T in poses.items() if k < len(labels) and labels[k] >= 0}
    usable = {k: T for k, T in labelled.items() if jaw_can_show(camera, gripper, T, config.jaw_min_sight)}
    counts = {s: sum(labels[k] == v for k in usable) for s, v in LABEL_STATES.items()}
    short = [f"{s}: {n}" for s, n in counts.items() if n < config.min_frames_per_state]
    if short:
        raise FvlaError(f"the clip {episode!r} has too few labelled frames where gripper {gripper.name!r} is tracked "
                        f"with its fingers in sight ({', '.join(short)}; need {config.min_frames_per_state} per state); "
                        "label more frames or record a longer clip with the jaw facing the camera")
    view = view_config_for(kind, config)
    if kind == "crop":
        side = float(np.median([crop_side_px(camera, T, gripper.jaw, config.view_margin) for T in usable.values()]))
        view = JawViewConfig(kind="crop", size_px=config.view_px, crop_px=side, mask=False, priors=False)
    rng = np.random.default_rng(config.seed)
    sigmas = read_sigmas(folder / "track_sigma.csv")
    requests = {}
    for k, T in sorted(usable.items()):
        pos_mm, rot_deg = sigmas.get((k, gripper.name), (0.0, 0.0))
        pos = max(pos_mm, config.augment_pos_mm) / 1e3
        rot = np.radians(max(rot_deg, config.augment_rot_deg))
        requests[k] = [T] + [jittered(T, pos, rot, rng) for _ in range(config.augment_copies - 1)]
    background = read_scene(folder) if view.kind == "jaw" and view.priors else None
    req = ViewRequests(JawRenderer(camera, gripper, view), requests,
                       scene=None if background is None else (background, config.scene_tolerance))
    render_requested(episode_frames(work, episode), {gripper.name: req}, ViewTimer())
    frames = sorted(req.views)
    held = [k for k in frames if config.holdout_every and (k // config.holdout_block_frames) % config.holdout_every
            == config.holdout_every - 1]
    held_set = set(held)
    train = [k for k in frames if k not in held_set]
    x = np.concatenate([req.views[k] for k in train])
    y = np.concatenate([np.full(len(req.views[k]), labels[k]) for k in train])
    nets, summaries = zip(*(train_net(x, y, replace(config, seed=config.seed + k)) for k in range(config.ensemble)))
    net = JawEnsemble(list(nets))
    summary = {**summaries[0], "networks": len(nets), "final_loss": max(s["final_loss"] for s in summaries),
               "train_seconds": round(sum(s["train_seconds"] for s in summaries), 1)}
    seen = {s: np.array([view_direction_gripper(usable[k], gripper.jaw) for k in train if labels[k] == v]).reshape(-1, 3)
            for s, v in LABEL_STATES.items()}
    threshold, occupied, scene_summary = scene_thresholds(req, labels, config)
    model = StateModel.for_gripper(gripper, view, net, summary, ClipViews(seen["closed"], seen["open"]), threshold,
                                   occupied)
    if held:
        p = model.predict(np.stack([req.views[k][0] for k in held]))
        summary["holdout_frames"] = len(held)
        summary["holdout_accuracy"] = round(float(np.mean((p >= 0.5) == (labels[held] == 1))), 4)
    summary.update({"clip": episode, "labelled_tracked_frames": {s: int(n) for s, n in counts.items()},
                    "jaw_hidden_frames": len(labelled) - len(usable), "view": kind, **scene_summary})
    return model


def scene_thresholds(req: ViewRequests, labels: np.ndarray, config: StateConfig
                     ) -> tuple[float | None, float | None, dict]:
    """The shares of the open fingers' place showing the scene that tell a frame's state, from
    the clip's labelled frames (at their tracked poses):
    - above the first, a frame is not open: the ``scene_open_quantile`` of the open frames'
      shares plus ``scene_margin``, at least ``scene_min_share``; None without a scene, with
      fewer open frames that show their place than ``min_frames_per_state``, or at 1 or more;
    - under the second, not closed: the ``scene_closed_quantile`` of the closed frames' shares
      less ``scene_margin``, at most the first; None without the first, with the quantile 0 (the
      test off), too few closed frames, or at 0 or less (the clip's closed fingers hide their
      open place: a wide object).
    With the shares of the labelled frames each holds, which say how much the tests add for
    this gripper."""
    none = (None, None, {"scene_threshold": None, "occupied_threshold": None})
    if req.scene is None:
        return none
    shares = {v: np.array([share for k, (share, px) in req.open_place.items() if labels[k] == v
                           and px >= config.scene_min_px]) for v in LABEL_STATES.values()}
    opened, closed = shares[LABEL_STATES["open"]], shares[LABEL_STATES["closed"]]
    if len(opened) < config.min_frames_per_state:
        return none
    threshold = max(float(np.quantile(opened, config.scene_open_quantile)) + config.scene_margin, config.scene_min_share)
    if threshold >= 1.0:
        return none
    summary = {"scene_threshold": round(threshold, 4),
               "scene_closed_frames_held": round(float(np.mean(closed > threshold)), 4) if len(closed) else None}
    occupied = None
    if config.scene_closed_quantile > 0 and len(closed) >= config.min_frames_per_state:
        occupied = min(float(np.quantile(closed, config.scene_closed_quantile)) - config.scene_margin, threshold)
        occupied = occupied if occupied > 0 else None
    summary["occupied_threshold"] = None if occupied is None else round(occupied, 4)
    if occupied is not None:
        summary["scene_open_frames_held"] = round(float(np.mean(opened < occupied)), 4)
    return threshold, occupied, summary


def ingest_clip(clip: Path, camera: FisheyeCamera, camera_path: Path, work: Path,
                log: Callable[[str], None]) -> tuple[str, int]:
    """Ingest the clip into ``work / "work"``; returns its episode id and frame count."""
    from fvla.collect.ingest import ingest, read_index

    if not clip.is_file():
        raise FvlaError(f"{clip}: no such video; give the labelled clip's video file")
    raw = work / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    for source in (clip, clip.with_name(f"{clip.stem}.frames.csv")):
        link = raw / source.name
        if source.exists() and not link.exists():
            link.symlink_to(source.resolve())
    ingested = ingest(raw, work / "work", camera, camera_path=camera_path, log=log)
    if ingested.get("skipped"):
        raise FvlaError(f"{clip}: not usable as a clip ({'; '.join(ingested['skipped'].values())})")
    records = read_index(work / "work")
    if not records:
        raise FvlaError(f"{clip}: not usable as a clip: ingest found no video in it")
    return records[0].episode, records[0].frames


def track_clip(work: Path, camera: FisheyeCamera, gripper: Gripper, log: Callable[[str], None]) -> None:
    """Detect and smooth the ingested clip of ``work / "work"``."""
    from fvla.tracking.config import DetectConfig
    from fvla.tracking.detect import detect
    from fvla.tracking.smooth import smooth
    from fvla.tracking.smoother import SmoothConfig

    for stage in (detect(work / "work", camera, [gripper], DetectConfig(), log=log),
                  smooth(work / "work", camera, [gripper], SmoothConfig(), log=log)):
        if stage["failed"]:
            raise FvlaError(f"tracking the clip failed: {'; '.join(stage['failures'].values())}")


def calibrate_state(clip: str | Path, camera_path: str | Path, gripper_path: str | Path, labels_path: str | Path,
                    out: str | Path, config: StateConfig = StateConfig(), work: str | Path | None = None,
                    log: Callable[[str], None] = lambda m: None) -> dict:
    """The ``state`` command as a function: tracks the clip (in ``work``, else a temporary
    folder), trains and writes ``out``; returns the training summary."""
    from fvla.calibrate.camera import load_camera
    from fvla.calibrate.gripper import load_gripper
    camera = load_camera(camera_path)
    gripper = load_gripper(gripper_path)
    clip, out = Path(clip), Path(out)
    if work is None:
        tmp = Path(tempfile.mkdtemp(prefix=".state-clip.", dir=out.parent if out.parent.exists() else None))
    else:
        tmp = Path(work)
    try:
        episode, frames = ingest_clip(clip, camera, Path(camera_path), tmp, log)
        labels = read_labels(labels_path, frames)
        track_clip(tmp, camera, gripper, log)
        model = train_state_model(tmp / "work", episode, camera, gripper, labels, config)
    finally:
        if work is None:
            shutil.rmtree(tmp, ignore_errors=True)
    model.save(out)
    return {"out": str(out), "gripper": gripper.name, **model.summary}
