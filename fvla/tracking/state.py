"""``fvla-track state``: every tracked episode's open/closed state, per gripper with a state
model or finger tags.

Per frame, the evidence is P(open) from one of two sources:
- ``fingers``: where the gripper's finger tags (gripper.json's ``finger_tags``) were detected, the
  opening measured from them at the tracked pose (:mod:`fvla.tracking.fingers`);
- ``image``: elsewhere, where the gripper was measured (its tags seen), the smoother trusts its
  track and it has a state model, the pose-normalised jaw view rendered from the frame at the
  detect stage's pose and classified;
  where the fingers cannot be in sight at that pose (behind the body, or out of the field:
  :mod:`fvla.tracking.sight`) no view is rendered and the frame's source is ``hidden``.
The two-state HMM of :mod:`fvla.tracking.state_decode` decodes the episode (with the open-place
test, each change then moves to where the fingers stop on what they hold or leave it:
:mod:`fvla.tracking.state_timing`), and every row of the
gripper in ``track.csv`` gets its ``open`` (frames without evidence the decoded state, source
``decoded``). Writes per episode ``state.csv`` (``frame,t_ns,gripper,p_open,width_m,p_decoded,
open,source``: the frame's evidence, empty where it has none, the measured opening in metres,
empty where no finger tag gave one, the HMM's posterior, the state, and its source: ``fingers``,
``image``, ``hidden`` or ``decoded``: no measured pose, or a distrusted track), rewrites
``track.csv`` with the ``open`` column filled, and last ``state.json``, which also counts the
classified frames seen from sides the model's labelled clip did not show
(:mod:`fvla.tracking.coverage`): their P(open), in state.csv as the decoding used it, is the
network's tempered toward 0.5 (:func:`fvla.tracking.state_decode.tempered`). Where the detect
stage kept the scene behind the grippers, a classified frame's P(open) is also held by what the
open fingers' place shows (:func:`open_place_held`).
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable, Collection, Iterable

import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.calibrate.gripper import Gripper
from fvla.collect.ingest import EpisodeRecord, episode_dir, open_episode
from fvla.collect.raw import DOMAINS
from fvla.executor import Executor
from fvla.errors import FvlaError
from fvla.files import write_csv_atomic
from fvla.trackfile import TRACK_COLUMNS, read_track, row_pose
from fvla.tracking import stage_state
from fvla.tracking.background import read_scene, scene_gain
from fvla.tracking.config import StateConfig
from fvla.tracking.coverage import view_direction_gripper
from fvla.tracking.detections import read_tags
from fvla.tracking.fingers import FingerWidth, held_thresholds, measure_width, open_probability
from fvla.tracking.jaw import JawRenderer
from fvla.tracking.sight import jaw_can_show
from fvla.tracking.state_decode import decode_states, still_weights, tempered, transitions
from fvla.tracking.state_model import StateModel
from fvla.tracking.state_timing import changes_at_the_grasp

STATE_COLUMNS = ("frame", "t_ns", "gripper", "p_open", "width_m", "p_decoded", "open", "source")
VERSION = 12  # 2: finger tags, and state.csv's width_m; 3: the still hand's switch rate; 4: hidden jaws;
# 5: the finger tags' held thresholds; 6: the frames outside the clip's views; 7: the open place against the scene;
# 8: no views where the track is distrusted, its measured poses in the switch rate, fingers out of the rail,
# changes at the grasp; 9: the open place judged where nothing of the gripper stands behind it;
# 10: the evidence from outside the clip's views tempered; 11: a change into open moved over the fingers'
# whole departure; 12: something in the open place, outside the clip's views, holds P(open) up


@dataclass
class ViewTimer:
    """Where the state's time goes, per classified view. Rendering runs while the reader decodes
    the next frames on other threads, so its wall time depends on how many cores are free; the
    CPU time its own thread spends is what it adds."""

    render_s: float = 0.0  # CPU time of the rendering thread
    render_wall_s: float = 0.0
    classify_s: float = 0.0
    views: int = 0
    fingers_s: float = 0.0
    widths: int = 0  # frames whose finger tags were fitted

    def ms_per_view(self) -> dict:
        n = max(self.views, 1)
        return {"render_ms": round(1e3 * self.render_s / n, 3), "render_wall_ms": round(1e3 * self.render_wall_s / n, 3),
                "classify_ms": round(1e3 * self.classify_s / n, 3),
                "views": self.views, "width_ms": round(1e3 * self.fingers_s / max(self.widths, 1), 3),
                "widths": self.widths}

    def add(self, other: dict) -> None:
        """Add another timer's counts (as ``asdict`` gives them, from a job)."""
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + other[f.name])


@dataclass
class ViewRequests:
    """The poses to render a gripper's jaw views at, per frame, and the views once rendered."""

    renderer: JawRenderer
    poses: dict[int, list[np.ndarray]]
    views: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> (copies, S, S)
    # With the scene behind the grippers (background.png) and a tolerance: per frame, the share of
    # the open place showing the scene in the view at its first pose (the frame's own; the others
    # are training's jittered copies), and that place's pixels (jaw views with priors).
    scene: tuple[np.ndarray, float] | None = None
    open_place: dict[int, tuple[float, int]] = field(default_factory=dict)


def render_requested(frames: Iterable[tuple[int, np.ndarray]], requests: dict[str, ViewRequests],
                     timer: ViewTimer) -> None:
    """One pass over ``(index, grey)`` frames rendering every requested view; frames nothing is
    requested for cost only their decoding. The requests' scenes, if any, are the episode's one."""
    last = max((max(r.poses, default=-1) for r in requests.values()), default=-1)
    for index, grey in frames:
        if index > last:
            break
        gain = None  # the frame's exposure against the episode's scene
        for r in requests.values():
            poses = r.poses.get(index)
            if poses:
                started, started_cpu = time.perf_counter(), time.thread_time()
                if r.scene is None:
                    r.views[index] = np.stack([r.renderer.render(grey, T) for T in poses])
                else:
                    scene, tolerance = r.scene
                    gain = scene_gain(grey, scene) if gain is None else gain
                    first, share, px = r.renderer.render_with_scene(grey, scene, poses[0], tolerance, gain)
                    r.views[index] = np.stack([first] + [r.renderer.render(grey, T) for T in poses[1:]])
                    r.open_place[index] = (share, px)
                timer.render_s += time.thread_time() - started_cpu
                timer.render_wall_s += time.perf_counter() - started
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
    p_open: np.ndarray  # (N,) the frame's evidence P(open), NaN where it has none
    width_m: np.ndarray  # (N,) the opening measured from the finger tags, NaN where none was
    source: np.ndarray  # (N,) str: "fingers", "image", "hidden" (the jaw out of sight) or "decoded"
    p_decoded: np.ndarray  # (N,) the HMM's posterior
    open: np.ndarray  # (N,) bool
    # (N,) bool: classified from a side the model's clip did not show (None: its model does not say)
    outside_clip_views: np.ndarray | None = None
    # (N,) bool: the open fingers' place showed the scene behind the grippers, so the frame's P(open)
    # was held down (None: no background.png, or the model's clip gave no threshold)
    open_place_empty: np.ndarray | None = None
    # (N,) bool: something stood in the open fingers' place, so the frame's P(open) was held up
    # (None: as above)
    open_place_occupied: np.ndarray | None = None


def judged_shares(open_place: list[tuple[float, int] | None], min_px: int) -> np.ndarray:
    """(N,) each frame's share of its open place showing the scene, NaN where the place was not
    judged (None, or fewer than ``min_px`` pixels)."""
    return np.array([o[0] if o is not None and o[1] >= min_px else np.nan for o in open_place], dtype=np.float64)


def grasp_timed(is_open: np.ndarray, t_ns: np.ndarray, open_place: list[tuple[float, int] | None], threshold: float,
                config: StateConfig) -> np.ndarray:
    """The decoded states with each change moved to where the fingers stop on what they hold or
    leave it (:func:`fvla.tracking.state_timing.changes_at_the_grasp`), from each frame's open
    place ``(share, pixels)`` (None: not judged)."""
    share = judged_shares(open_place, config.scene_min_px)
    dt_s = float(np.median(np.diff(t_ns))) * 1e-9 if len(t_ns) > 1 else 0.0
    window = int(round(config.change_window_s / dt_s)) if dt_s > 0 else 0
    if window < 1:
        return is_open
    return changes_at_the_grasp(is_open, share, threshold, window, config.change_level_tolerance)


def open_place_held(p_open: np.ndarray, t_ns: np.ndarray, open_place: list[tuple[float, int] | None],
                    outside: np.ndarray | None, model: StateModel, config: StateConfig) -> tuple[np.ndarray, np.ndarray]:
    """Hold each frame's P(open) (in place) by what its open place shows, ``(share, pixels)``
    (None: not judged): the scene on more than the model's ``scene_threshold`` says "not open",
    from any side. Less than its ``occupied_threshold`` says something stands where the open
    fingers would, "not closed", but only from the sides the clip did not show (``outside``):
    there the network was never checked, and where it was it knows the clip's closed fingers
    better than the test knows what else may stand there. And only over a run of such frames
    that lasts ``scene_occupied_min_s``: a jaw does not open and close again that fast, while a
    hand or an object passing in front of a closed jaw is gone in a few frames (frames without
    evidence neither break a run nor count). Returns the frames held down and those held up."""
    n = len(p_open)
    share = judged_shares(open_place, config.scene_min_px)
    evidence = np.isfinite(p_open)
    empty = evidence & (share > model.scene_threshold)
    occupied = np.zeros(n, bool)
    if model.occupied_threshold is not None and outside is not None:
        occupied = _lasting(evidence & outside & (share < model.occupied_threshold), evidence, t_ns,
                            config.scene_occupied_min_s)
    p_open[empty] = np.minimum(p_open[empty], config.scene_p_open)
    p_open[occupied] = np.maximum(p_open[occupied], 1.0 - config.scene_p_open)
    return empty, occupied


def _lasting(flagged: np.ndarray, counted: np.ndarray, t_ns: np.ndarray, min_s: float) -> np.ndarray:
    """``flagged`` where its runs over the ``counted`` frames span at least ``min_s``."""
    out = np.zeros(len(flagged), bool)
    rows = np.flatnonzero(counted)
    on = flagged[rows]
    starts = np.flatnonzero(on & ~np.r_[False, on[:-1]])
    ends = np.flatnonzero(on & ~np.r_[on[1:], False])
    for a, b in zip(starts, ends):
        if (t_ns[rows[b]] - t_ns[rows[a]]) * 1e-9 >= min_s:
            out[rows[a:b + 1]] = True
    return out


def finger_widths(folder: Path, rows: list[dict[str, str]], measured: dict[int, np.ndarray], camera: FisheyeCamera,
                  gripper: Gripper, config: StateConfig) -> dict[int, FingerWidth]:
    """frame -> the opening measured from the gripper's finger tags (tags.csv's detections that
    passed screening) at its pose: track.csv's (smoothed where the smoother ran), else the
    detect stage's own, ``measured`` (the smoother may distrust a fast frame's pose by
    millimetres, which move the opening by less)."""
    fingers = {f.tag_id for f in gripper.finger_tags}
    poses = dict(measured)
    poses.update({int(r["frame"]): row_pose(r) for r in rows if r["gripper"] == gripper.name and r["status"] != "lost"})
    seen: dict[int, dict[int, np.ndarray]] = {}
    for t in read_tags(folder / "tags.csv"):
        if t.gripper == gripper.name and t.tag_id in fingers and t.frame in poses:
            seen.setdefault(t.frame, {})[t.tag_id] = t.corners_px
    out = {}
    for frame, corners in seen.items():
        m = measure_width(camera, gripper, poses[frame], corners, config.finger_max_rms_px, config.finger_noise_px,
                          config.finger_sigma_floor_m, config.finger_slack_m)
        if m is not None:
            out[frame] = m
    return out


def track_switch_weights(rows: list[dict[str, str]], t_ns: np.ndarray, config: StateConfig,
                         measured: dict[int, np.ndarray]) -> np.ndarray:
    """The HMM's switch-rate weights between one gripper's track.csv ``rows`` (at ``t_ns``) from
    its tracked speed (:func:`~fvla.tracking.state_decode.still_weights`). Where the track has
    no pose (the smoother distrusts it: a fast or far frame's sigma past its bounds), the detect
    stage's ``measured`` pose stands in: its error is millimetres, and the speed is the motion
    over ``speed_window_s``. A hand often pauses to grasp exactly where it went fast and far, and
    without those poses that pause would not count as still."""
    positions = np.full((len(rows), 3), np.nan)
    for k, r in enumerate(rows):
        if r["status"] != "lost":
            positions[k] = row_pose(r)[:3, 3]
        elif int(r["frame"]) in measured:
            positions[k] = measured[int(r["frame"])][:3, 3]
    return still_weights(t_ns, positions, config.speed_window_s, config.still_speed_mps, config.still_switch_boost)


def decode_gripper(t_ns: np.ndarray, p_open: np.ndarray, fitted: dict[int, FingerWidth], gripper: Gripper,
                   config: StateConfig, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(states, posterior) of one gripper's frames at ``t_ns`` from the jaw views' ``p_open``
    (NaN where none spoke) and the finger tags' widths ``fitted`` (row index -> width), which
    fill ``p_open`` in place. Decoded twice where widths were measured: first with the jaw open
    above ``finger_open_fraction`` of its travel, then with each closed stretch's own threshold
    (:func:`fvla.tracking.fingers.held_thresholds`), so a change lands where the fingers meet
    what they hold or leave it, not where they cross a threshold set above every object."""
    jaw = gripper.jaw
    open_above = jaw.width_m(config.finger_open_fraction)
    for k, m in fitted.items():
        p_open[k] = open_probability(m, open_above)
    is_open, posterior = decode_states(t_ns, p_open, config.switch_per_s, config.p_floor, weights)
    if not fitted:
        return is_open, posterior
    width, sigma = np.full(len(p_open), np.nan), np.full(len(p_open), np.nan)
    for k, m in fitted.items():
        width[k], sigma[k] = m.width_m, m.sigma_m
    thresholds = held_thresholds(is_open, width, sigma, jaw.width_m(config.finger_closed_fraction), open_above,
                                 config.finger_hold_margin_sigma)
    for k, m in fitted.items():
        p_open[k] = open_probability(m, thresholds[k])
    return decode_states(t_ns, p_open, config.switch_per_s, config.p_floor, weights)


def classify_episode(work: Path, episode: str, camera: FisheyeCamera, grippers: list[Gripper],
                     models: dict[str, StateModel], config: StateConfig, timer: ViewTimer
                     ) -> tuple[list[dict[str, str]], dict[str, GripperState]]:
    """The track's rows and the decoded state of every gripper with a model or finger tags.
    Where both could speak, the finger tags' measured opening is used, not rendered at all."""
    folder = episode_dir(work, episode)
    rows = read_track(folder / "track.csv")
    handled = [g for g in grippers if g.name in models or g.finger_tags]
    measured = {g.name: measured_poses(folder, g.name) for g in handled}
    widths = {}
    for g in handled:
        if g.finger_tags:
            started = time.perf_counter()
            widths[g.name] = finger_widths(folder, rows, measured[g.name], camera, g, config)
            timer.fingers_s += time.perf_counter() - started
            timer.widths += len(widths[g.name])
    requests, hidden = {}, {}
    background = read_scene(folder)
    for g in handled:
        if g.name in models:
            # A frame whose track the smoother distrusts gets no view: its pose can be off by
            # enough to put the open fingers' place on the rail or the body.
            distrusted = {int(r["frame"]) for r in rows if r["gripper"] == g.name and r["status"] == "lost"}
            poses = {k: T for k, T in measured[g.name].items()
                     if k not in widths.get(g.name, {}) and k not in distrusted}
            hidden[g.name] = {k for k, T in poses.items() if not jaw_can_show(camera, g, T, config.jaw_min_sight)}
            judged = background is not None and models[g.name].scene_threshold is not None
            requests[g.name] = ViewRequests(JawRenderer(camera, g, models[g.name].view),
                                            {k: [T] for k, T in poses.items() if k not in hidden[g.name]},
                                            scene=(background, config.scene_tolerance) if judged else None)
    if requests:
        render_requested(episode_frames(work, episode), requests, timer)
    states = {}
    for g in handled:
        name = g.name
        own = [row for row in rows if row["gripper"] == name]
        frames = np.array([int(row["frame"]) for row in own], dtype=np.int64)
        t_ns = np.array([int(row["t_ns"]) for row in own], dtype=np.int64)
        p = np.full(len(own), np.nan)
        width = np.full(len(own), np.nan)
        source = np.full(len(own), "decoded", dtype=object)
        source[[k for k, f in enumerate(frames) if int(f) in hidden.get(name, ())]] = "hidden"
        r = requests.get(name)
        seen = [k for k, f in enumerate(frames) if r is not None and int(f) in r.views]
        if seen:
            started = time.perf_counter()
            p[seen] = models[name].predict(np.concatenate([r.views[int(frames[k])] for k in seen]), config.batch_frames)
            timer.classify_s += time.perf_counter() - started
            source[seen] = "image"
        clip_views = models[name].clip_views if name in models else None
        outside = None if clip_views is None else np.zeros(len(own), bool)
        if outside is not None and seen:
            directions = [view_direction_gripper(measured[name][int(frames[k])], g.jaw) for k in seen]
            outside[seen] = clip_views.outside(np.array(directions), config.clip_views_deg)
            p[outside] = tempered(p[outside], config.outside_evidence)
        empty = occupied = None
        if r is not None and r.scene is not None:
            open_place = [r.open_place.get(int(f)) for f in frames]
            empty, occupied = open_place_held(p, t_ns, open_place, outside, models[name], config)
        fitted = {k: widths[name][int(f)] for k, f in enumerate(frames) if int(f) in widths.get(name, {})}
        for k, m in fitted.items():
            width[k], source[k] = m.width_m, "fingers"
        if not np.isfinite(p).any() and not fitted:
            states[name] = GripperState(frames, t_ns, p, width, source, np.full(len(own), np.nan),
                                        np.zeros(len(own), bool), outside, empty, occupied)
            continue
        weights = track_switch_weights(own, t_ns, config, measured[name])
        is_open, posterior = decode_gripper(t_ns, p, fitted, g, config, weights)
        if empty is not None and not fitted:  # the finger tags place their own changes
            is_open = grasp_timed(is_open, t_ns, open_place, models[name].scene_threshold, config)
        states[name] = GripperState(frames, t_ns, p, width, source, posterior, is_open, outside, empty, occupied)
    return rows, states


def write_state(folder: Path, rows: list[dict[str, str]], states: dict[str, GripperState]) -> None:
    """state.csv, then track.csv with the ``open`` column of every gripper with evidence."""
    opened: dict[tuple[str, int], str] = {}
    out = []
    for name, s in states.items():
        classified = bool(np.isfinite(s.p_open).any())
        for k in range(len(s.frames)):
            value = str(int(s.open[k])) if classified else ""
            opened[(name, int(s.frames[k]))] = value
            out.append([int(s.frames[k]), int(s.t_ns[k]), name,
                        f"{s.p_open[k]:.4f}" if np.isfinite(s.p_open[k]) else "",
                        f"{s.width_m[k]:.5f}" if np.isfinite(s.width_m[k]) else "",
                        f"{s.p_decoded[k]:.4f}" if classified else "", value, s.source[k]])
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
                     "from_fingers": int(np.sum(s.source == "fingers")),
                     "jaw_hidden": int(np.sum(s.source == "hidden")),
                     "outside_clip_views": None if s.outside_clip_views is None else int(s.outside_clip_views.sum()),
                     "open_place_empty": None if s.open_place_empty is None else int(s.open_place_empty.sum()),
                     "open_place_occupied": None if s.open_place_occupied is None
                     else int(s.open_place_occupied.sum()),
                     "open_frames": int(s.open.sum()) if classified else None,
                     "transitions": [int(s.frames[k]) for k in transitions(s.open)] if classified else [],
                     "uncertain_frames": int(np.sum(np.abs(s.p_decoded - 0.5) < 0.4)) if classified else None}
    return out


def _empty_note(summary: dict) -> str:
    n, m = summary.get("open_place_empty"), summary.get("open_place_occupied")
    return (f", {n} with the open fingers' place showing the scene" if n else "") + \
        (f", {m} with something in it" if m else "")


def _outside_note(summary: dict) -> str:
    n = summary.get("outside_clip_views")
    if not n:
        return ""
    return (f", {n} classified from sides the state model's clip did not label both states from: "
            "label a clip seen from them too")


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
          log: Callable[[str], None] = lambda m: None, executor: Executor | None = None,
          domains: Collection[str] = DOMAINS) -> dict:
    """Classify and decode every tracked episode of ``work`` (matching ``episodes``, of one of
    ``domains``); an episode that fails (or was never tracked) is reported and skipped. Returns
    the run's summary."""
    work = Path(work)
    models, digests = load_models(model_paths, grippers)
    if not models and not any(g.finger_tags for g in grippers):
        raise FvlaError("give at least one --state-model G.state (make one with fvla-calibrate state), "
                        "or declare finger_tags in the gripper.json (see the README's open/closed state section)")
    decoding = {k: v for k, v in asdict(config).items()
                if k in ("switch_per_s", "p_floor", "still_switch_boost", "still_speed_mps", "speed_window_s",
                         "jaw_min_sight", "clip_views_deg", "outside_evidence")
                or k.startswith(("finger_", "scene_", "change_"))}
    fingers = {g.name: [f.to_dict() for f in g.finger_tags] for g in grippers if g.finger_tags}
    timer = ViewTimer()

    def key_of(record, folder: Path) -> str:
        tracked = {s: stage_state.fingerprint_of(folder, s) for s in ("detect", "smooth")}
        if tracked["detect"] is None:
            raise FvlaError("not tracked yet; run fvla-track run (or detect) first")
        return hashlib.sha256(json.dumps({"version": VERSION, "tracked": tracked, "models": digests,
                                          "fingers": fingers, "decoding": decoding},
                                         sort_keys=True).encode()).hexdigest()

    def describe(summary: dict) -> str:
        return "; ".join(f"{name} {s['classified']}/{s['frames']} with evidence ({s['from_fingers']} from finger tags, "
                         f"{s['jaw_hidden']} with the jaw out of sight{_empty_note(s)}{_outside_note(s)}), "
                         f"transitions at {s['transitions'] or 'none'}"
                         if s["classified"] else f"{name} never measured: no state"
                         for name, s in summary.items() if name != "timing")

    run, done = stage_state.run_episodes(work, "state", episodes, ("state.csv", "track.csv"), key_of, state_job,
                                         (camera, grippers, models, config), describe, log, executor, domains)
    for summary in done:  # each job timed its own views
        timer.add(summary.pop("timing"))
    return {**run, **timer.ms_per_view()}


def state_job(work: str, record: EpisodeRecord, camera: FisheyeCamera, grippers: list[Gripper],
              models: dict[str, StateModel], config: StateConfig) -> dict:
    """One episode, as an executor runs it: its summary carries its views' timing."""
    timer = ViewTimer()
    rows, states = classify_episode(Path(work), record.episode, camera, grippers, models, config, timer)
    write_state(episode_dir(Path(work), record.episode), rows, states)
    return {**summarise(states), "timing": asdict(timer)}
