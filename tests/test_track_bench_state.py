"""The state bench's scoring (tracking/bench_state.py): the figures the README reports come from
these functions, so they are checked on hand-made episodes whose answers are known."""

from __future__ import annotations

import numpy as np

from fvla.tracking.bench_state import clip_labels, score, transition_errors
from fvla.tracking.state import GripperState

TRUTH_COLUMNS = "frame,t_ns,gripper,x,y,z,qx,qy,qz,qw,status,open,n_tags,reproj_px,width_m"


def test_transition_errors_match_misses_and_spurious_changes():
    truth = np.array([1] * 10 + [0] * 10 + [1] * 10)  # closes at 10, opens at 20
    exact = truth.copy()
    assert transition_errors(truth, exact, match=5) == ([0, 0], 0, 0)
    late = np.array([1] * 12 + [0] * 7 + [1] * 11)  # closes 2 late, opens 1 early
    assert transition_errors(truth, late, match=5) == ([2, -1], 0, 0)
    never_closed = np.ones(30, int)
    assert transition_errors(truth, never_closed, match=5) == ([], 2, 0)
    # a blip in the open stretch is two spurious changes; the real ones are still matched
    blip = truth.copy()
    blip[3:5] = 0
    assert transition_errors(truth, blip, match=5) == ([0, 0], 0, 2)
    # a change farther than `match` is a miss and a spurious change, not an error of 8 frames
    far = np.array([1] * 18 + [0] * 2 + [1] * 10)
    errors, misses, spurious = transition_errors(truth, far, match=5)
    assert (errors, misses, spurious) == ([0], 1, 1)


def test_clip_labels_leave_the_frames_around_each_change_unlabelled():
    truth = {k: (int(k < 6), np.eye(4)) for k in range(12)}  # closes at frame 6
    labels = clip_labels(truth, gap=2)
    assert labels.tolist() == [1, 1, 1, 1, -1, -1, -1, -1, 0, 0, 0, 0]  # two frames of each state


def _write_truth(folder, episode, open_by_frame):
    (folder / "truth").mkdir(parents=True, exist_ok=True)
    lines = [TRUTH_COLUMNS] + [f"{k},{k * 33_000_000},right,0,0,0.5,0,0,0,1,measured,{s},5,0.0,0.08"
                               for k, s in enumerate(open_by_frame)]
    (folder / "truth" / f"{episode}.truth.csv").write_text("\n".join(lines) + "\n")


def _state(p_open, decoded, source, held=None, held_up=None):
    n = len(decoded)
    return GripperState(np.arange(n), np.arange(n) * 33_000_000, np.asarray(p_open, float), np.full(n, np.nan),
                        np.asarray(source, dtype=object), np.asarray(decoded, float), np.asarray(decoded, bool),
                        None, held, held_up)


def test_score_counts_frame_errors_on_tracked_frames_and_the_held_frames(tmp_path):
    truth = [1] * 6 + [0] * 6
    _write_truth(tmp_path, "ep001", truth)
    decoded = [1] * 7 + [0] * 5  # one frame late
    p = [0.9] * 6 + [0.2, np.nan, 0.1, 0.1, 0.1, 0.1]  # frame 6 judged right, frame 7 hidden
    source = ["image"] * 7 + ["hidden"] + ["image"] * 4
    status = ["measured"] * 11 + ["lost"]
    rows = [{"gripper": "right", "frame": str(k), "status": s} for k, s in enumerate(status)]
    held = np.zeros(12, bool)
    held[[8, 9]] = True  # frames whose open place showed the scene: both truly closed
    held_up = np.zeros(12, bool)
    held_up[[2, 6]] = True  # frames with something in the open place: one truly open, one not
    visible = {("ep001", "right", k): k != 7 for k in range(12)}

    out = score(tmp_path, {"ep001": (rows, {"right": _state(p, decoded, source, held, held_up)})}, visible)
    assert out["frames_tracked"] == 11  # the lost frame is left out
    assert out["frame_errors_tracked"] == 1  # frame 6, decoded open while truly closed
    assert out["frames_and_errors_by_source"] == {"hidden": [1, 0], "image": [10, 1]}
    assert out["classifier_accuracy"] == 1.0  # every classified frame's P(open) was on the right side
    assert out["transition_errors_frames"] == [1]
    assert out["transitions_within_2"] == 1.0
    assert out["frames_open_place_empty_and_truly_closed"] == [2, 2]
    assert out["frames_open_place_occupied_and_truly_open"] == [2, 1]

    # a method without the open-place test (the baseline, the oracle) reports no held frames at all
    out = score(tmp_path, {"ep001": (rows, {"right": _state(p, decoded, source)})}, visible)
    assert "frames_open_place_empty_and_truly_closed" not in out
    assert "frames_open_place_occupied_and_truly_open" not in out
