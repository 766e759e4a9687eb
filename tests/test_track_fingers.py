"""Finger tags: their place in gripper.json (round trips, bad entries refused), the opening they
measure against the true one anywhere in the 220° field (past 90° too), a wrong tag dropped, and
``fvla-track run`` with no state model filling the open/closed state from them."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import numpy as np
import pytest

from fvla.calibrate import se3
from fvla.calibrate.gripper import Gripper, Jaw, box_tag_layout, finger_tag_layout, load_gripper
from fvla.collect.synth import SynthConfig, synth
from fvla.errors import FvlaError
from fvla.trackfile import read_track, row_pose
from fvla.tracking.cli import main as track_main
from fvla.tracking.fingers import measure_width, open_probability
from fvla.tracking.state_decode import transitions
from fvla.tracking.tracker import check_disjoint

FINGERED = finger_tag_layout(box_tag_layout("left", 0), 12, 0.025)
SETTINGS = dict(max_rms_px=1.5, noise_px=0.5, sigma_floor_m=0.001, slack_m=0.01)


def test_finger_tags_round_trip_through_gripper_json(tmp_path):
    FINGERED.save(tmp_path / "left.gripper.json")
    back = load_gripper(tmp_path / "left.gripper.json")
    assert back.all_tag_ids() == (0, 1, 2, 3, 4, 5, 12, 13) and back.tag_ids == (0, 1, 2, 3, 4, 5)
    for a, b in zip(FINGERED.finger_tags, back.finger_tags):
        for w in (0.0, 0.05):
            assert np.allclose(a.corners_gripper(w), b.corners_gripper(w), atol=1e-8)
    # A jaw with one moving finger: its travel is written out as such.
    one = replace(FINGERED, finger_tags=(replace(FINGERED.finger_tags[0], travel_gripper=np.array([1.0, 0.0, 0.0])),))
    entry = one.to_dict()["finger_tags"][0]
    assert entry["travel"] == [1.0, 0.0, 0.0] and "finger" not in entry
    assert np.allclose(Gripper.from_dict(one.to_dict()).finger_tags[0].travel_gripper, [1.0, 0.0, 0.0])


@pytest.mark.parametrize("face", ["-z", "+y"])
def test_the_two_finger_tags_part_by_the_opening_and_never_overlap(face):
    g = finger_tag_layout(box_tag_layout("left", 0), 12, 0.025, face=face)
    plus, minus = g.finger_tags
    for w in (0.0, 0.012, 0.084):
        a, b = plus.corners_gripper(w), minus.corners_gripper(w)
        assert np.isclose(a[:, 0].mean() - b[:, 0].mean(), w + 0.025 * 10 / 8)  # each moves w/2 outward
        assert a[:, 0].min() > w / 2 - 1e-9 and b[:, 0].max() < -w / 2 + 1e-9  # outboard of the inner faces
    assert np.allclose(plus.corners_gripper(0.05)[:, 1:], plus.corners_gripper(0.0)[:, 1:])  # along x only


def test_bad_finger_tags_are_refused():
    base = FINGERED.to_dict()

    def with_finger(**entry):
        data = json.loads(json.dumps(base))
        data["finger_tags"][0] = {k: v for k, v in {**data["finger_tags"][0], **entry}.items() if v is not None}
        return data

    with pytest.raises(FvlaError, match="give either 'finger'"):
        Gripper.from_dict(with_finger(travel=[1.0, 0.0, 0.0]))
    with pytest.raises(FvlaError, match="'finger' must be \\+x or -x"):
        Gripper.from_dict(with_finger(finger="+y"))
    with pytest.raises(FvlaError, match="non-zero travel"):
        Gripper.from_dict(with_finger(finger=None, travel=[0.0, 0.0, 0.0]))
    with pytest.raises(FvlaError, match="lists a tag id twice"):
        Gripper.from_dict(with_finger(id=3))
    with pytest.raises(FvlaError, match="face"):
        finger_tag_layout(box_tag_layout("left", 0), 12, 0.02, face="+x")
    right = box_tag_layout("right", 12)  # its body tags take the left's finger tag ids
    with pytest.raises(FvlaError, match="tag id 12 is on both gripper 'left' and 'right'"):
        check_disjoint([FINGERED, right])


def behind_pose(theta_deg: float, distance_m: float = 0.6) -> np.ndarray:
    """The gripper ``distance_m`` from the lens at ``theta_deg`` off the axis, pointing away from
    it (the camera behind it, as a person's head is), a little turned and pitched."""
    d = np.array([np.sin(np.radians(theta_deg)), 0.0, np.cos(np.radians(theta_deg))])
    z = d
    x = se3.normalize(np.cross([0.0, 1.0, 0.0], z))
    R = np.column_stack((x, np.cross(z, x), z)) @ se3.rotation_from_rotvec(np.array([0.35, 0.2, 0.1]))
    return se3.transform(R, distance_m * d)


def seen_corners(camera, gripper, T_cam_gripper, width_m, rng, noise_px=0.3):
    out = {}
    for f in gripper.finger_tags:
        uv, ok = camera.project(f.corners_gripper(width_m) @ T_cam_gripper[:3, :3].T + T_cam_gripper[:3, 3])
        assert ok.all()
        out[f.tag_id] = uv + rng.normal(0.0, noise_px, uv.shape)
    return out


@pytest.mark.parametrize("theta_deg", [0.0, 60.0, 102.0])
def test_the_opening_is_measured_anywhere_in_the_field(cam_paper, theta_deg):
    rng = np.random.default_rng(int(theta_deg))
    T = behind_pose(theta_deg)
    for true_w in (0.012, 0.05, 0.084):
        m = measure_width(cam_paper, FINGERED, T, seen_corners(cam_paper, FINGERED, T, true_w, rng), **SETTINGS)
        assert m is not None and m.tag_ids == (12, 13)
        assert abs(m.width_m - true_w) < 0.001 and 0.001 <= m.sigma_m < 0.003 and m.rms_px < 1.0
        threshold = FINGERED.jaw.width_m(0.75)
        assert (open_probability(m, threshold) > 0.99) == (true_w > threshold)


def test_a_finger_tag_that_disagrees_is_dropped_and_an_impossible_opening_is_no_measurement(cam_paper):
    rng = np.random.default_rng(1)
    T = behind_pose(30.0)
    corners = seen_corners(cam_paper, FINGERED, T, 0.04, rng)
    corners[13] = corners[13] + [6.0, -4.0]  # a wrong detection (or a tag glued elsewhere)
    m = measure_width(cam_paper, FINGERED, T, corners, **SETTINGS)
    assert m is not None and m.tag_ids == (12,) and abs(m.width_m - 0.04) < 0.001
    far = seen_corners(cam_paper, FINGERED, T, 0.084 + 0.03, rng)  # 3 cm wider than the jaw opens
    assert measure_width(cam_paper, FINGERED, T, far, **SETTINGS) is None
    assert measure_width(cam_paper, FINGERED, T, {0: corners[12]}, **SETTINGS) is None  # a body tag: not a finger's


def test_run_without_a_state_model_takes_the_state_from_the_finger_tags(tmp_path, capsys):
    """One synthetic episode whose gripper carries finger tags: ``fvla-track run`` (no state model)
    measures the opening against the truth and decodes open/closed from it."""
    g = finger_tag_layout(box_tag_layout("left", 0, jaw=Jaw()), 12, 0.03)
    synth(tmp_path / "s", SynthConfig(episodes=1, seconds=9.0, scale=0.7, seed=4, calibration_frames=0,
                                      robot_episodes=0, leave_field_prob=0.0, occluder_prob=0.0),
          log=lambda m: None, grippers=[g])
    raw, work = tmp_path / "s" / "handheld", tmp_path / "work"
    assert track_main(["run", str(raw), "--camera", str(raw / "camera.json"), "--gripper",
                       str(raw / "left.gripper.json"), "--out", str(work)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1].split(": ", 1)[1])
    assert summary["state"]["done"] == 1 and summary["state"]["views"] == 0 and summary["state"]["widths"] > 0
    with open(raw / "truth" / "ep000.truth.csv", newline="") as f:
        truth = {int(r["frame"]): r for r in csv.DictReader(f)}
    with open(work / "ep000" / "state.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    measured = [r for r in rows if r["width_m"]]
    assert {r["source"] for r in rows} <= {"fingers", "decoded"} and len(measured) > 0.5 * len(rows)
    errors_mm = [1e3 * abs(float(r["width_m"]) - float(truth[int(r["frame"])]["width_m"])) for r in measured]
    assert np.median(errors_mm) < 1.0 and np.percentile(errors_mm, 90) < 3.0
    decoded = np.array([int(r["open"]) for r in rows])
    true_open = np.array([int(truth[int(r["frame"])]["open"]) for r in rows])
    assert np.mean(decoded == true_open) > 0.97
    assert len(transitions(decoded)) == len(transitions(true_open))
    assert np.all(np.abs(transitions(decoded) - transitions(true_open)) <= 3)
    # The finger tags never make the pose: the tracked poses match the truth as a plain gripper's do.
    track = [r for r in read_track(work / "ep000" / "track.csv") if r["status"] == "measured"]
    err = [np.linalg.norm(row_pose(r)[:3, 3] - row_pose(truth[int(r["frame"])])[:3, 3]) for r in track]
    assert np.median(err) < 0.005
    # state with no model and no finger tags: a clear error.
    box_tag_layout("left", 0).save(tmp_path / "plain.gripper.json")
    assert track_main(["state", str(raw), "--camera", str(raw / "camera.json"), "--gripper",
                       str(tmp_path / "plain.gripper.json"), "--out", str(work)]) != 0
    assert "or declare finger_tags in the gripper.json" in capsys.readouterr().err


@pytest.mark.parametrize("object_m", [0.0, 0.03, 0.049, 0.06])
def test_a_measured_change_lands_where_the_command_crosses_half_way_or_the_fingers_meet_the_object(object_m):
    """A jaw closing on an object (none, narrower than half the travel, about half, wider) and
    opening again, its width measured every frame: the decoded changes lie within a frame of
    where the command crosses half-way, or (an object wider than that) where the fingers meet
    it and leave it; with the first pass's threshold above every object alone, a change is early."""
    from fvla.collect.motion import min_jerk
    from fvla.tracking.config import StateConfig
    from fvla.tracking.fingers import FingerWidth
    from fvla.tracking.state import decode_gripper

    jaw, fps, jaw_s = FINGERED.jaw, 30.0, 0.35
    t_s = np.arange(0, 6.0, 1 / fps)
    s_close, s_open = np.clip((t_s - 2.0) / jaw_s, 0, 1), np.clip((t_s - 4.0) / jaw_s, 0, 1)
    command = 1.0 - min_jerk(s_close) + min_jerk(s_open)
    width = np.maximum(jaw.width_m(command), object_m)
    rng = np.random.default_rng(3)
    fitted = {k: FingerWidth(float(w + rng.normal(0, 0.0005)), 0.001, (12, 13), 0.3) for k, w in enumerate(width)}
    truth = command >= 0.5
    if object_m > jaw.width_m(0.5):  # closed from contact to release
        truth = width > object_m + 1e-9
    t_ns = (t_s * 1e9).astype(np.int64)
    weights = np.ones(len(t_s) - 1)
    config = StateConfig()
    decoded, _ = decode_gripper(t_ns, np.full(len(t_s), np.nan), fitted, FINGERED, config, weights)
    first, _ = decode_gripper(t_ns, np.full(len(t_s), np.nan), fitted, FINGERED,
                              replace(config, finger_closed_fraction=config.finger_open_fraction,
                                      finger_hold_margin_sigma=100.0), weights)
    for got in (decoded, first):
        assert len(transitions(got)) == 2
    errors = transitions(decoded) - transitions(truth)
    assert np.abs(errors).max() <= 1, errors
    first_errors = transitions(first) - transitions(truth)
    assert np.abs(errors).sum() <= np.abs(first_errors).sum()
    if object_m < jaw.width_m(0.6):  # where the 75% threshold is two frames early
        assert first_errors[0] <= -2, first_errors
