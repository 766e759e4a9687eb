"""``fvla-track state``: every tracked episode's open/closed state, per gripper with a state model.

For each frame whose gripper was measured (its tags seen), the pose-normalised jaw view is
rendered from the frame at the detect stage's pose and classified (P(open)); the two-state HMM of
:mod:`fvla.tracking.state_decode` decodes the episode, and every row of the gripper in
``track.csv`` gets its ``open`` (interpolated and lost frames the decoded state, flagged in
``state.csv``). Writes per episode ``state.csv`` (``frame,t_ns,gripper,p_open,p_decoded,open,
source``: the classifier's probability, empty where no view was classified, the HMM's posterior,
the state, and ``image`` or ``decoded``), rewrites ``track.csv`` with the ``open`` column filled,
and last ``state.json``.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.calibrate.gripper import Gripper
from fvla.collect.ingest import EpisodeRecord, episode_dir, open_episode
from fvla.executor import Executor
from fvla.errors import FvlaError
from fvla.files import write_csv_atomic
from fvla.trackfile import TRACK_COLUMNS, read_track, row_pose
from fvla.tracking import stage_state
from fvla.tracking.config import StateConfig
from fvla.tracking.jaw import JawRenderer
from fvla.tracking.state_decode import decode_states, transitions
from fvla.tracking.state_model import StateModel

STATE_COLUMNS = ("frame", "t_ns", "gripper", "p_open", "p_decoded", "open", "source")


@dataclass
class ViewTimer:
    """Where the state's time goes, per classified view."""

    render_s: float = 0.0
    classify_s: float = 0.0
    views: int = 0

    def ms_per_view(self) -> dict:
        n = max(self.views, 1)
        return {"render_ms": round(1e3 * self.render_s / n, 3), "classify_ms": round(1e3 * self.classify_s / n, 3),
                "views": self.views}


@dataclass
class ViewRequests:
    """The poses to render a gripper's jaw views at, per frame, and the views once rendered."""

    renderer: JawRenderer
    poses: dict[int, list[np.ndarray]]
    views: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> (copies, S, S)


def render_requested(frames: Iterable[tuple[int, np.ndarray]], requests: dict[str, ViewRequests],
                     timer: ViewTimer) -> None:
    """One pass over ``(index, grey)`` frames rendering every requested view; frames nothing is
    requested for cost only their decoding."""
    last = max((max(r.poses, default=-1) for r in requests.values()), default=-1)
    for index, grey in frames:
        if index > last:
            break
        for r in requests.values():
            poses = r.poses.get(index)
            if poses:
                started = time.perf_counter()
                r.views[index] = np.stack([r.renderer.render(grey, T) for T in poses])
                timer.render_s += time.perf_counter() - started
                timer.views += len(poses)


def episode_frames(work: Path, episode: str) -> Iterable[tuple[int, np.ndarray]]:
    with open_episode(work, episode, colour="grey") as reader:
        for f in reader:
            yield f.index, f.image


def measured_poses(folder: Path, gripper: str) -> dict[int, np.ndarray]:
    """The frames where the detect stage saw the gripper's tags, and its pose there
    (``poses.csv``: the smoother may distrust a fast frame's pose, but a jaw view is not hurt by
    a few millimetres)."""
    rows = read_track(folder / "poses.csv")
    return {int(r["frame"]): row_pose(r) for r in rows if r["gripper"] == gripper and r["status"] == "measured"}


@dataclass(frozen=True, eq=False)
class GripperState:
    """One gripper's decoded episode, in frame order."""

    frames: np.ndarray  # (N,) frame indices
    t_ns: np.ndarray  # (N,)
    p_open: np.ndarray  # (N,) the classifier's P(open), NaN where no view was classified
    p_decoded: np.ndarray  # (N,) the HMM's posterior
    open: np.ndarray  # (N,) bool


def classify_episode(work: Path, episode: str, camera: FisheyeCamera, grippers: list[Gripper],
                     models: dict[str, StateModel], config: StateConfig, timer: ViewTimer
                     ) -> tuple[list[dict[str, str]], dict[str, GripperState]]:
    """The track's rows and every modelled gripper's decoded state."""
    folder = episode_dir(work, episode)
    rows = read_track(folder / "track.csv")
    requests = {}
    for g in grippers:
        if g.name in models:
            poses = measured_poses(folder, g.name)
            requests[g.name] = ViewRequests(JawRenderer(camera, g.jaw, models[g.name].view),
                                            {k: [T] for k, T in poses.items()})
    render_requested(episode_frames(work, episode), requests, timer)
    states = {}
    for name, r in requests.items():
        own = [row for row in rows if row["gripper"] == name]
        frames = np.array([int(row["frame"]) for row in own])
        t_ns = np.array([int(row["t_ns"]) for row in own])
        p = np.full(len(own), np.nan)
        seen = [k for k, f in enumerate(frames) if int(f) in r.views]
        if seen:
            started = time.perf_counter()
            p[seen] = models[name].predict(np.concatenate([r.views[int(frames[k])] for k in seen]), config.batch_frames)
            timer.classify_s += time.perf_counter() - started
        if not seen:
            states[name] = GripperState(frames, t_ns, p, np.full(len(own), np.nan), np.zeros(len(own), bool))
            continue
        is_open, posterior = decode_states(t_ns, p, config.switch_per_s, config.p_floor)
        states[name] = GripperState(frames, t_ns, p, posterior, is_open)
    return rows, states


def write_state(folder: Path, rows: list[dict[str, str]], states: dict[str, GripperState]) -> None:
    """state.csv, then track.csv with the ``open`` column of every modelled, classified gripper."""
    opened: dict[tuple[str, int], str] = {}
    out = []
    for name, s in states.items():
        classified = bool(np.isfinite(s.p_open).any())
        for k in range(len(s.frames)):
            value = str(int(s.open[k])) if classified else ""
            opened[(name, int(s.frames[k]))] = value
            out.append([int(s.frames[k]), int(s.t_ns[k]), name,
                        f"{s.p_open[k]:.4f}" if np.isfinite(s.p_open[k]) else "",
                        f"{s.p_decoded[k]:.4f}" if classified else "", value,
                        "image" if np.isfinite(s.p_open[k]) else "decoded"])
    out.sort(key=lambda r: (r[0], r[2]))
    track = []
    for row in rows:
        key = (row["gripper"], int(row["frame"]))
        if key in opened:
            row = {**row, "open": opened[key]}
        track.append([row[c] for c in TRACK_COLUMNS])
    write_csv_atomic(folder / "state.csv", STATE_COLUMNS, out)
    write_csv_atomic(folder / "track.csv", TRACK_COLUMNS, track)


def summarise(states: dict[str, GripperState]) -> dict:
    out = {}
    for name, s in states.items():
        classified = int(np.isfinite(s.p_open).sum())
        out[name] = {"frames": len(s.frames), "classified": classified,
                     "open_frames": int(s.open.sum()) if classified else None,
                     "transitions": [int(s.frames[k]) for k in transitions(s.open)] if classified else [],
                     "uncertain_frames": int(np.sum(np.abs(s.p_decoded - 0.5) < 0.4)) if classified else None}
    return out


def model_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load_models(paths: Iterable[str | Path], grippers: list[Gripper]) -> tuple[dict[str, StateModel], dict[str, str]]:
    """Each ``--state-model`` file checked against the gripper it names: the models by gripper
    name, and their digests (what the stage's outputs depend on)."""
    from fvla.tracking.state_model import load_state_model

    by_name = {g.name: g for g in grippers}
    models, digests = {}, {}
    for path in paths:
        model = load_state_model(path)
        if model.gripper not in by_name:
            raise FvlaError(f"{path} was trained for gripper {model.gripper!r}, which none of the --gripper files "
                            f"names ({', '.join(by_name)}); give that gripper's json, or its own state model")
        if model.gripper in models:
            raise FvlaError(f"two --state-model files are for gripper {model.gripper!r}; give one per gripper")
        model.check_gripper(by_name[model.gripper], source=str(path))
        models[model.gripper] = model
        digests[model.gripper] = model_digest(Path(path))
    return models, digests


def state(work: str | Path, camera: FisheyeCamera, grippers: list[Gripper], model_paths: Iterable[str | Path],
          config: StateConfig = StateConfig(), episodes: str = "*",
          log: Callable[[str], None] = lambda m: None, executor: Executor | None = None) -> dict:
    """Classify and decode every tracked episode of ``work`` (matching ``episodes``); an episode
    that fails (or was never tracked) is reported and skipped. Returns the run's summary."""
    work = Path(work)
    models, digests = load_models(model_paths, grippers)
    if not models:
        raise FvlaError("give at least one --state-model G.state (make one with fvla-calibrate state)")
    decoding = {k: getattr(config, k) for k in ("switch_per_s", "p_floor")}
    timer = ViewTimer()

    def key_of(record, folder: Path) -> str:
        tracked = {s: stage_state.fingerprint_of(folder, s) for s in ("detect", "smooth")}
        if tracked["detect"] is None:
            raise FvlaError("not tracked yet; run fvla-track run (or detect) first")
        return hashlib.sha256(json.dumps({"tracked": tracked, "models": digests, "decoding": decoding},
                                         sort_keys=True).encode()).hexdigest()

    def describe(summary: dict) -> str:
        return "; ".join(f"{name} {s['classified']}/{s['frames']} classified, transitions at {s['transitions'] or 'none'}"
                         if s["classified"] else f"{name} never measured: no state"
                         for name, s in summary.items() if name != "timing")

    run, done = stage_state.run_episodes(work, "state", episodes, ("state.csv", "track.csv"), key_of, state_job,
                                         (camera, grippers, models, config), describe, log, executor)
    for summary in done:  # each job timed its own views
        t = summary.pop("timing")
        timer.render_s, timer.classify_s, timer.views = (timer.render_s + t["render_s"],
                                                         timer.classify_s + t["classify_s"], timer.views + t["views"])
    return {**run, **timer.ms_per_view()}


def state_job(work: str, record: EpisodeRecord, camera: FisheyeCamera, grippers: list[Gripper],
              models: dict[str, StateModel], config: StateConfig) -> dict:
    """One episode, as an executor runs it: its summary carries its views' timing."""
    timer = ViewTimer()
    rows, states = classify_episode(Path(work), record.episode, camera, grippers, models, config, timer)
    write_state(episode_dir(Path(work), record.episode), rows, states)
    return {**summarise(states), "timing": {"render_s": timer.render_s, "classify_s": timer.classify_s,
                                            "views": timer.views}}
