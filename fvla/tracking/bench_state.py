"""``fvla-track bench-state``: the open/closed state against the plain-crop baseline, on
synthetic two-handed episodes with ground truth.

The first episode is the labelled clip (its truth as ``labels.csv`` would give it: the ranges of
each state, ``label_gap`` frames around every change left unlabelled, as a person marking ranges
by eye would); each gripper's classifier is trained on it twice, on pose-normalised jaw views
(ours) and on plain fixed-size crops around the projected TCP (the baseline: the same network,
training and decoding; the crop's side is the clip's median jaw extent). Both are tested on the
other episodes, tracked by ``fvla-track run``. Two variants of ours change the gripper.json:
``ours_tag_box`` declares no body (its tags' box stands in), ``ours_body_only`` no occluders (the
rail, the grip and the hand, which the synthetic session's files declare). The ``finger-tags`` jaw also
carries a tag on each finger (a fin above the body, facing back): there "ours" uses the opening
they measure where they are seen and the jaw classifier elsewhere, and the bench adds the two
parts alone (``fingers_only``, ``jaw_only``) and the measured opening's error against the true
one.
Beside them, ``oracle``: the true state as the evidence of every tracked frame whose image could
show it (either state's fingers in sight at the true pose, by ray casting), none elsewhere,
decoded by the same HMM: the most any per-frame classifier of the fingers could give the decoder,
so that what the method loses and what no image holds are told apart.

Reported per method: frame accuracy of the decoded state on tracked frames (a pose in track.csv)
and on every frame; the tracked frames and their errors by the state's source (``image``,
``hidden``, ``fingers``, ``decoded``); the classifier's own accuracy per classified frame (before
the HMM); the same on frames where the jaw can be seen at all (its fingers not hidden behind the
body or the hand, by ray casting the synthetic gripper at its true pose: from straight behind, no
image shows the opening), and on the frames inside and outside the clip's views (seen from
within ``clip_views_deg`` of labelled clip frames of both states, or not: :mod:`fvla.tracking.coverage`);
the classified frames whose open fingers' place showed the scene behind the grippers (their
P(open) held down: :mod:`fvla.tracking.background`) and how many of them were truly closed;
every true transition's error in frames (matched to the nearest decoded
change of the same direction within ``match_frames``), misses and spurious changes; and the time
per classified frame (rendering, network; the rendering thread's CPU time, and its wall time,
which the reader decoding the next frames on the same cores inflates). Prints one JSON line.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from fvla.calibrate.gripper import BoxBody, Gripper
from fvla.collect.actors import HandheldGripper
from fvla.collect.ingest import episode_dir, read_index
from fvla.errors import FvlaError
from fvla.files import read_csv_rows
from fvla.trackfile import read_track, row_pose
from fvla.tracking.bench import SETUPS, Setup, detected_session
from fvla.tracking.config import StateConfig
from fvla.tracking.smooth import smooth
from fvla.tracking.smoother import SmoothConfig
from fvla.tracking.state import GripperState, ViewTimer, classify_episode, measured_poses, track_switch_weights
from fvla.tracking.state_decode import decode_states, transitions
from fvla.tracking.state_train import train_state_model

SEED = 13  # neither the default session's nor the tracking benches'
MATCH_FRAMES = 15
# The synthetic grippers: the default (its closed fingers sit behind its 10 cm body, hidden from a
# camera above and behind them), and a jaw that opens past the body's sides (as a 2F-140 does).
JAWS = {"default-jaw": {}, "wide-jaw": {"jaw_open_width_m": 0.13, "jaw_closed_width_m": 0.02,
                                         "finger_length_m": 0.10},
        "finger-tags": {"finger_tag_size_m": 0.025}}


def truth_states(folder: Path, episode: str) -> dict[str, dict[int, tuple[int, np.ndarray]]]:
    """gripper -> frame -> (open, true T_cam_gripper)."""
    out: dict[str, dict[int, tuple[int, np.ndarray]]] = {}
    for r in read_track(folder / "truth" / f"{episode}.truth.csv"):
        out.setdefault(r["gripper"], {})[int(r["frame"])] = (int(r["open"]), row_pose(r))
    return out


def truth_widths(folder: Path, episode: str) -> dict[tuple[str, int], float]:
    """(gripper, frame) -> the fingers' true gap (m)."""
    rows = read_csv_rows(folder / "truth" / f"{episode}.truth.csv", ("frame", "gripper", "width_m"), "truth.csv",
                         "make the session with fvla-collect synth")
    return {(r["gripper"], int(r["frame"])): float(r["width_m"]) for r in rows}


def clip_labels(truth: dict[int, tuple[int, np.ndarray]], gap: int) -> np.ndarray:
    """The truth as labelled ranges, ``gap`` frames either side of each change unlabelled."""
    states = np.array([truth[k][0] for k in range(len(truth))], dtype=np.int8)
    labels = states.copy()
    for k in transitions(states):
        labels[max(k - gap, 0):k + gap] = -1
    return labels


def jaw_visible(gripper: Gripper, T_cam_gripper: np.ndarray, is_open: int) -> bool:
    """Whether most of the fingers' distal part can be seen: no other part of the gripper, its
    grip or the hand holding it lies in front of it (the fingers may hide each other)."""
    actor = HandheldGripper(gripper, BoxBody())
    jaw = gripper.jaw
    gap = jaw.open_width_m if is_open else jaw.closed_width_m
    shapes = actor.shapes(T_cam_gripper, gap, fingers=False)[0]
    x = gap / 2 + actor.finger_thickness_m / 2
    z = -np.linspace(0.1, 0.6, 5) * jaw.finger_length_m
    points_g = np.array([[s * x, 0.0, zz] for s in (-1.0, 1.0) for zz in z])
    points = points_g @ T_cam_gripper[:3, :3].T + T_cam_gripper[:3, 3]
    dist = np.linalg.norm(points, axis=1)
    rays = (points / dist[:, None]).astype(np.float32)
    nearest = np.min([s.hit(rays) for s in shapes], axis=0)
    return bool(np.mean(nearest >= dist) >= 0.5)


def transition_errors(true_open: np.ndarray, decoded: np.ndarray, match: int) -> tuple[list[int], int, int]:
    """(signed errors in frames of the true changes that were matched, misses, spurious changes)."""
    t_true, t_dec = transitions(true_open), list(transitions(decoded))
    errors, misses = [], 0
    for k in t_true:
        same = [j for j in t_dec if decoded[j] == true_open[k] and abs(j - k) <= match]
        if not same:
            misses += 1
            continue
        j = min(same, key=lambda j: abs(j - k))
        errors.append(int(j - k))
        t_dec.remove(j)
    return errors, misses, len(t_dec)


def _rate(hits: list[bool]) -> float | None:
    return round(float(np.mean(hits)), 4) if hits else None


def evaluate(folder: Path, work: Path, episodes: list[str], camera, grippers: list[Gripper], models: dict,
             config: StateConfig, visible: dict) -> dict:
    """One method: classify and decode the test episodes, score them against the truth, and time it."""
    timer = ViewTimer()
    decoded, width_mm = {}, []
    for ep in episodes:
        decoded[ep] = classify_episode(work, ep, camera, grippers, models, config, timer)
        if any(g.finger_tags for g in grippers):
            gaps = truth_widths(folder, ep)
            width_mm += [1e3 * abs(w - gaps[(name, int(f))]) for name, s in decoded[ep][1].items()
                         for f, w in zip(s.frames, s.width_m) if np.isfinite(w)]

    def per_frame_ms(render_s: float) -> float:  # per frame with evidence: a view or a finger-tag fit
        return round(1e3 * (render_s + timer.classify_s + timer.fingers_s) / max(timer.views + timer.widths, 1), 3)

    return {**score(folder, decoded, visible),
            **({"frames_from_fingers": len(width_mm),
                "width_error_mm": {"median": round(float(np.median(width_mm)), 3),
                                   "p95": round(float(np.percentile(width_mm, 95)), 3),
                                   "max": round(float(np.max(width_mm)), 3)}} if width_mm else {}),
            **timer.ms_per_view(),
            "ms_per_frame": per_frame_ms(timer.render_s), "ms_per_frame_wall": per_frame_ms(timer.render_wall_s)}


def oracle(folder: Path, work: Path, episodes: list[str], grippers: list[Gripper], config: StateConfig,
           visible: dict, showable: dict) -> dict:
    """The most any per-frame classifier could give the decoder: the true state as the evidence of
    every tracked frame whose image could show it (``showable``: either state's fingers in sight
    at the true pose), none elsewhere, decoded by the same HMM with the same switch weights."""
    decoded = {}
    for ep in episodes:
        truth = truth_states(folder, ep)
        rows = read_track(episode_dir(work, ep) / "track.csv")
        states = {}
        for g in grippers:
            own = [r for r in rows if r["gripper"] == g.name]
            frames = np.array([int(r["frame"]) for r in own], dtype=np.int64)
            t_ns = np.array([int(r["t_ns"]) for r in own], dtype=np.int64)
            tracked = np.array([r["status"] != "lost" for r in own], dtype=bool)
            shows = tracked & np.array([showable[(ep, g.name, int(f))] for f in frames], dtype=bool)
            p = np.where(shows, [float(truth[g.name][int(f)][0]) for f in frames], np.nan)
            source = np.where(shows, "image", np.where(tracked, "hidden", "decoded")).astype(object)
            weights = track_switch_weights(own, t_ns, config, measured_poses(episode_dir(work, ep), g.name))
            is_open, posterior = decode_states(t_ns, p, config.switch_per_s, config.p_floor, weights)
            states[g.name] = GripperState(frames, t_ns, p, np.full(len(own), np.nan), source, posterior, is_open)
        decoded[ep] = (rows, states)
    return score(folder, decoded, visible)


def score(folder: Path, decoded: dict[str, tuple[list[dict[str, str]], dict[str, GripperState]]],
          visible: dict) -> dict:
    """Accuracy and transitions of each test episode's ``(track rows, decoded states)`` against the truth."""
    tracked, every, raw, seen_ok, seen_raw, errors = [], [], [], [], [], []
    by_views: dict[str, list[bool]] = {}  # "inside" / "outside" the clip's views -> the classifier right
    held: list[bool] = []  # frames whose open place showed the scene (P(open) held down): truly closed
    held_up: list[bool] = []  # frames whose open place had something in it (P(open) held up): truly open
    scene_tested = False  # whether any gripper had the open-place test (the baseline and the oracle have none)
    by_source: dict[str, list[int]] = {}  # source -> [tracked frames, errors among them]
    misses = spurious = 0
    for ep, (rows, states) in decoded.items():
        truth = truth_states(folder, ep)
        status = {(r["gripper"], int(r["frame"])): r["status"] for r in rows}
        for name, s in states.items():
            if not np.isfinite(s.p_open).any():
                continue
            scene_tested |= s.open_place_empty is not None
            t = np.array([truth[name][int(f)][0] for f in s.frames])
            ok = s.open == t.astype(bool)
            classified = np.isfinite(s.p_open)
            for k, f in enumerate(s.frames):
                every.append(bool(ok[k]))
                if status[(name, int(f))] != "lost":
                    tracked.append(bool(ok[k]))
                    counts = by_source.setdefault(str(s.source[k]), [0, 0])
                    counts[0] += 1
                    counts[1] += int(not ok[k])
                    if visible[(ep, name, int(f))]:
                        seen_ok.append(bool(ok[k]))
                if classified[k]:
                    right = bool((s.p_open[k] >= 0.5) == t[k])
                    raw.append(right)
                    if visible[(ep, name, int(f))]:
                        seen_raw.append(right)
                    if s.outside_clip_views is not None:
                        by_views.setdefault("outside" if s.outside_clip_views[k] else "inside", []).append(right)
                    if s.open_place_empty is not None and s.open_place_empty[k]:
                        held.append(not t[k])
                    if s.open_place_occupied is not None and s.open_place_occupied[k]:
                        held_up.append(bool(t[k]))
            e, m, sp = transition_errors(t, s.open, MATCH_FRAMES)
            errors += e
            misses += m
            spurious += sp
    abs_e = np.abs(errors) if errors else np.zeros(0)
    return {"accuracy_tracked": _rate(tracked), "accuracy_all_frames": _rate(every), "frames_tracked": len(tracked),
            "frame_errors_tracked": int(len(tracked) - sum(tracked)),
            "frames_and_errors_by_source": {k: by_source[k] for k in sorted(by_source)},
            "classifier_accuracy": _rate(raw), "accuracy_jaw_visible": _rate(seen_ok),
            "classifier_accuracy_jaw_visible": _rate(seen_raw), "frames_jaw_visible": len(seen_ok),
            **({"classifier_frames_and_accuracy_by_clip_views": {k: [len(v), _rate(v)] for k, v in sorted(by_views.items())}}
               if by_views else {}),
            **({"frames_open_place_empty_and_truly_closed": [len(held), int(sum(held))],
                "frames_open_place_occupied_and_truly_open": [len(held_up), int(sum(held_up))]} if scene_tested else {}),
            "transitions": len(errors) + misses, "transition_errors_frames": sorted(errors, key=abs),
            "transitions_within_2": _rate([bool(a <= 2) for a in abs_e] + [False] * misses),
            "transitions_missed": misses, "spurious_transitions": spurious}


METHODS = ("ours", "baseline", "ours_tag_box", "ours_body_only")  # what --methods may name


def bench_state_setup(setup: Setup, jaw: str, episodes: int, cache: Path, config: StateConfig,
                      label_gap: int, methods_wanted: tuple[str, ...] = METHODS, seed: int = SEED) -> dict:
    # another seed's session is kept beside the bench's own, which it would otherwise replace
    d = detected_session(cache / (jaw if seed == SEED else f"{jaw}-seed{seed}"), setup, episodes, 0.0, "work",
                         seed=seed, hands=2, **JAWS[jaw])
    smooth(d.work, d.camera, d.grippers, SmoothConfig())
    names = [r.episode for r in read_index(d.work)]
    clip, tests = names[0], names[1:]
    if not tests:
        raise FvlaError("bench-state needs at least two episodes: one clip and one to test on")
    clip_truth = truth_states(d.folder, clip)
    # ours_tag_box: a gripper.json that declares no body, whose tags' box stands in for it;
    # ours_body_only: one that declares no occluders (the grip, the hand), where the session's do
    variants = {"ours_tag_box": lambda g: replace(g, body=None)}
    if any(g.occluders for g in d.grippers):
        variants["ours_body_only"] = lambda g: replace(g, occluders=())
    kinds = {"ours": "jaw", "baseline": "crop", **{name: "jaw" for name in variants}}
    methods = {m: kind for m, kind in kinds.items() if m in methods_wanted}
    models: dict[str, dict] = {m: {} for m in methods}
    training = {}
    for g in d.grippers:
        if g.name not in clip_truth:
            continue
        labels = clip_labels(clip_truth[g.name], label_gap)
        for method, kind in methods.items():
            started = time.perf_counter()
            gripper = variants[method](g) if method in variants else g
            try:
                models[method][g.name] = train_state_model(d.work, clip, d.camera, gripper, labels, config, kind=kind)
            except FvlaError as exc:  # a gripper the clip shows in one state only
                training[f"{method}/{g.name}"] = str(exc)
                continue
            training[f"{method}/{g.name}"] = {**models[method][g.name].summary,
                                              "seconds": round(time.perf_counter() - started, 1)}
    visible, showable = {}, {}  # the true state's fingers in sight; either state's
    for ep in tests:
        for name, frames in truth_states(d.folder, ep).items():
            g = next(g for g in d.grippers if g.name == name)
            for k, (is_open, T) in frames.items():
                visible[(ep, name, k)] = jaw_visible(g, T, is_open)
                showable[(ep, name, k)] = visible[(ep, name, k)] or jaw_visible(g, T, 1 - is_open)
    result = {"video": f"{d.camera.width}x{d.camera.height}", "tag_mm": setup.tag_mm, "clip": clip,
              "test_episodes": tests, "jaw_visible_fraction": _rate(list(visible.values())), "training": training}
    bare = [replace(g, finger_tags=()) for g in d.grippers]  # what the classifiers see alone
    runs = {"ours": (d.grippers, models.get("ours")), "baseline": (bare, models.get("baseline")),
            **{name: ([vary(g) for g in d.grippers], models.get(name)) for name, vary in variants.items()}}
    if any(g.finger_tags for g in d.grippers):
        runs.update({"fingers_only": (d.grippers, {}), "jaw_only": (bare, models.get("ours"))})
    runs = {m: run for m, run in runs.items() if run[1] is not None}
    for method, (grippers, chosen) in runs.items():
        result[method] = evaluate(d.folder, d.work, tests, d.camera, grippers, chosen, config, visible)
    result["oracle"] = oracle(d.folder, d.work, tests, d.grippers, config, visible, showable)
    if "ours" in result and "baseline" in result:
        o, b = result["ours"], result["baseline"]
        result["frame_errors_ratio_baseline_to_ours"] = round(b["frame_errors_tracked"] / max(o["frame_errors_tracked"], 1), 2)
    return result


def main_bench_state(episodes: int, cache: Path, setups: str = "1944px-220deg-30mm", jaws: str = "all",
                     config: StateConfig = StateConfig(), label_gap: int = 2, methods: str = "all",
                     seed: int = SEED) -> dict:
    chosen = [s for s in SETUPS if setups == "all" or s.name in setups.split(",")]
    if not chosen:
        raise FvlaError(f"no bench setup named {setups!r}; choose from {', '.join(s.name for s in SETUPS)}")
    wanted = METHODS if methods == "all" else tuple(methods.split(","))
    unknown = set(wanted) - set(METHODS)
    if unknown:  # before any session is made
        raise FvlaError(f"no bench-state method named {', '.join(sorted(unknown))}; choose from {', '.join(METHODS)}")
    jaw_names = [j for j in JAWS if jaws == "all" or j in jaws.split(",")]
    if not jaw_names:
        raise FvlaError(f"no bench jaw named {jaws!r}; choose from {', '.join(JAWS)}")
    result = {"bench": "track-state", "cpu_cores": os.cpu_count(), "seed": seed, "label_gap_frames": label_gap,
              "targets": {"accuracy_tracked": 0.995, "transitions_within_2": 1.0, "ms_per_frame": 3.0,
                          "fewer_errors_than_baseline": True},
              **{f"{s.name}/{j}": bench_state_setup(s, j, episodes, cache, config, label_gap, wanted, seed)
                 for s in chosen for j in jaw_names}}
    print(json.dumps(result), flush=True)
    return result
