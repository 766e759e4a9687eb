"""The open/closed state: jaw views normalised by the pose (the same image wherever the gripper
is in the field), the HMM's decoding (one bad frame does not flip it), labels and state models
checked, and ``fvla-calibrate state`` + ``fvla-track state`` on synthetic episodes."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from conftest import looking_at
from fvla.calibrate import se3
from fvla.calibrate.camera import load_camera, paper_camera
from fvla.calibrate.cli import main as calibrate_main
from fvla.calibrate.gripper import BodyBounds, BoxBody, Jaw, box_tag_layout, load_gripper
from fvla.collect.actors import HandheldGripper
from fvla.collect.motion import min_jerk
from fvla.collect.synth import SynthConfig, scaled_camera, synth
from fvla.collect.world import World
from fvla.errors import FvlaError
from fvla.trackfile import POSE_COLUMNS, TRACK_COLUMNS, read_track, track_row
from fvla.tracking.background import cover_mask, read_scene, scene_gain
from fvla.tracking.cli import main as track_main
from fvla.tracking.config import StateConfig
from fvla.tracking.coverage import ClipViews, view_direction_gripper
from fvla.tracking.jaw import JawRenderer, JawViewConfig, jaw_centre_gripper, jaw_span_m, jaw_view
from fvla.tracking.state import (STATE_COLUMNS, ViewTimer, classify_episode, episode_frames, measured_poses,
                                 track_switch_weights)
from fvla.tracking.state_decode import decode_states, still_weights, tempered, transitions
from fvla.tracking.state_model import JawEnsemble, JawNet, StateModel, load_state_model
from fvla.tracking.state_train import read_labels

JAW = Jaw()
LEFT, RIGHT = box_tag_layout("left", 0), box_tag_layout("right", 6)


def facing_pose(direction_cam, distance_m: float, spin_rad: float, flip: bool = False) -> np.ndarray:
    """The jaw's centre at ``distance_m`` along ``direction_cam``, its x-z plane facing the
    lens (its +y toward the camera, or away when ``flip``), turned by ``spin_rad`` in that plane."""
    d = se3.normalize(np.asarray(direction_cam, dtype=np.float64))
    y = d if flip else -d  # the gripper's +y (flip: -y) looks back at the lens
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = se3.normalize(np.cross(y, helper))
    z = np.cross(x, y)
    c, s = np.cos(spin_rad), np.sin(spin_rad)
    x, z = c * x + s * z, -s * x + c * z
    R = np.column_stack((x, y, z))
    centre = d * distance_m
    return se3.transform(R, centre - R @ jaw_centre_gripper(JAW))


@pytest.mark.parametrize("theta_deg", [0.0, 45.0, 100.0])
@pytest.mark.parametrize("flip", [False, True])
def test_jaw_view_looks_at_the_fingers_upright_and_at_a_fixed_scale(theta_deg, flip):
    config = JawViewConfig()
    for spin in (0.3, 2.0, -2.5):
        for dist in (0.4, 0.9):
            phi = 1.1
            t = np.radians(theta_deg)
            d = [np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.cos(t)]
            T = facing_pose(d, dist, spin, flip)
            jv = jaw_view(T, JAW, config)
            assert jv.mirrored == flip
            v = jv.view
            size = config.size_px * config.supersample
            assert v.focal_px == pytest.approx(size * dist / (jaw_span_m(JAW) * config.margin))
            centre = T[:3, :3] @ jaw_centre_gripper(JAW) + T[:3, 3]
            uv, front = v.project_to_view(np.stack([centre, centre + T[:3, 0] * 0.01, centre + T[:3, 2] * 0.01]))
            assert front.all()
            np.testing.assert_allclose(uv[0], [(size - 1) / 2] * 2, atol=1e-6)
            a_x, a_z = uv[1] - uv[0], uv[2] - uv[0]
            sign = -1.0 if flip else 1.0  # mirrored back after rendering
            assert np.degrees(np.arctan2(a_x[1], sign * a_x[0])) == pytest.approx(0.0, abs=0.5)
            assert np.degrees(np.arctan2(a_z[1], a_z[0])) == pytest.approx(90.0, abs=0.5)


def test_the_fingers_look_the_same_anywhere_in_the_field_but_plain_crops_do_not():
    """Turning the gripper about the lens's centre changes nothing a central camera could
    tell apart from its own rotation: the jaw views must agree, from the axis to past 90°."""
    cam = scaled_camera(paper_camera(), 0.4)
    world = World(cam, [], supersample=1)
    actor = HandheldGripper(LEFT, BoxBody(), held_by_hand=False)
    T0 = facing_pose([0.1, -0.2, 1.0], 0.45, 0.7)
    T0 = T0 @ se3.transform(se3.rotation_from_rotvec([0.5, 0.2, 0.0]), np.zeros(3))  # oblique
    crop_side = 60.0
    views, masked, crops = [], [], []
    for axis, angle in (((1, 0, 0), 0.0), ((1, 1, 0), 1.0), ((0, 1, 0), -1.75)):
        R = se3.rotation_from_rotvec(se3.normalize(np.array(axis, float)) * angle)
        T = se3.transform(R, np.zeros(3)) @ T0
        grey = cv2.cvtColor(world.render([actor.shapes(T, JAW.open_width_m)[0]]), cv2.COLOR_RGB2GRAY)
        views.append(JawRenderer(cam, LEFT, JawViewConfig(mask=False, priors=False)).render(grey, T)[0])
        masked.append(JawRenderer(cam, LEFT, JawViewConfig()).render(grey, T))  # grey, closed, open
        crops.append(JawRenderer(cam, LEFT, JawViewConfig(kind="crop", crop_px=crop_side)).render(grey, T)[0])

    def corr(a, b):
        return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])

    for k in (1, 2):
        assert corr(views[0], views[k]) > 0.95
        assert corr(masked[0][0], masked[k][0]) > 0.93  # the blanked pixels' grey follows the kept ones' mean
        blank = [m[0] == m[0][0, 0] for m in (masked[0], masked[k])]
        assert np.mean(blank[0] != blank[1]) < 0.01
        assert np.mean(masked[0][1:] != masked[k][1:]) < 0.01  # the fingers' places agree too
        assert corr(crops[0], crops[k]) < 0.85


# -- decoding ---------------------------------------------------------------------------------------

STAMPS = np.arange(120) * 33_333_333


def test_one_corrupted_frame_does_not_flip_the_state_but_a_real_change_does():
    p = np.where(np.arange(120) < 60, 0.95, 0.05)
    p[30] = 0.0  # one blurred frame, confidently wrong
    p[90] = 1.0
    states, posterior = decode_states(STAMPS, p, StateConfig().switch_per_s, StateConfig().p_floor)
    assert transitions(states).tolist() == [60]
    assert states[:60].all() and not states[60:].any()
    assert posterior[30] > 0.5 and posterior[90] < 0.5


def test_frames_without_a_view_take_their_neighbours_state_and_the_change_sits_where_the_views_change():
    p = np.full(120, np.nan)
    p[:40] = 0.9
    p[70:] = 0.1
    p[55] = 0.9  # the last view before the change
    p[64] = 0.1
    states, posterior = decode_states(STAMPS, p, 0.2, 0.02)
    assert states[:56].all() and not states[64:].any()
    assert 56 <= transitions(states)[0] <= 64
    assert 0.0 < posterior[60] < 1.0  # uncertain in the gap, and says so
    assert len(transitions(states)) == 1


def test_middling_evidence_from_outside_the_clips_views_flips_nothing_but_confident_evidence_does():
    # Nine frames at the P(open) a network gave a closed jaw with a dark sleeve passing behind its
    # open place, seen from a side its clip never showed: counted in full they outweigh the
    # switch prior; tempered, they do not, while a confident change still lands at once.
    config = StateConfig()
    p = np.full(120, 0.03)
    run = slice(40, 49)
    p[run] = [0.92, 0.88, 0.75, 0.67, 0.71, 0.77, 0.64, 0.82, 0.81]
    p[90:] = 0.999
    full, _ = decode_states(STAMPS, p, config.switch_per_s, config.p_floor)
    assert full[run].all()
    q = p.copy()
    q[run], q[90:] = tempered(p[run], config.outside_evidence), tempered(p[90:], config.outside_evidence)
    states, posterior = decode_states(STAMPS, q, config.switch_per_s, config.p_floor)
    assert transitions(states).tolist() == [90]
    assert posterior[run].max() < 0.5


def test_tempering_scales_the_log_odds_and_keeps_what_it_cannot_judge():
    p = np.array([0.02, 0.3, 0.5, 0.9, 0.999, np.nan])
    t = tempered(p, 0.5)
    assert np.allclose(np.log(t[:5] / (1 - t[:5])), 0.5 * np.log(p[:5] / (1 - p[:5])))
    assert np.isnan(t[5]) and t[2] == 0.5
    assert np.allclose(tempered(p[:5], 1.0), p[:5])
    assert np.allclose(tempered(1 - p[:5], 0.5), 1 - t[:5])  # the states are treated alike
    assert t[4] > 0.96  # a confident frame keeps most of its say (the floor clips it to 0.98)


def test_decoding_follows_the_time_stamps_not_the_frame_count():
    # a long dropout between two frames makes a change there likelier than between neighbours
    p = np.array([0.9] * 10 + [0.3] + [0.9] * 10)
    t = np.arange(21) * 33_333_333
    states, _ = decode_states(t, p, 0.2, 0.02)
    assert states.all()


# -- labels and models ----------------------------------------------------------------------------

def write_labels(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["start_frame", "end_frame", "state"])
        w.writerows(rows)
    return path


def test_labels_are_read_per_frame_and_bad_ranges_are_refused(tmp_path):
    labels = read_labels(write_labels(tmp_path / "ok.csv", [(0, 9, "open"), (15, 19, "closed")]), 25)
    assert labels[:10].tolist() == [1] * 10 and labels[10:15].tolist() == [-1] * 5
    assert labels[15:20].tolist() == [0] * 5 and labels[20:].tolist() == [-1] * 5
    for rows, message in (([(0, 9, "open"), (5, 12, "closed")], "overlaps the range on line 2"),
                          ([(0, 30, "open")], "leaves the clip"),
                          ([(5, 2, "open")], "start_frame <= end_frame"),
                          ([(0, 3, "half")], "must be open or closed"),
                          ([("a", 3, "open")], "whole frame numbers")):
        with pytest.raises(FvlaError, match=message):
            read_labels(write_labels(tmp_path / "bad.csv", rows), 25)
    (tmp_path / "cols.csv").write_text("first,last,label\n0,3,open\n")
    with pytest.raises(FvlaError, match="missing column"):
        read_labels(tmp_path / "cols.csv", 25)


def test_a_state_model_round_trips_and_refuses_another_gripper(tmp_path):
    seen = ClipViews(np.array([[0.6, 0.0, -0.8]]), np.array([[0.0, 0.6, -0.8], [0.8, 0.0, -0.6]]))
    torch.manual_seed(0)
    nets = [JawNet(channels=JawViewConfig().channels).eval() for _ in range(2)]
    model = StateModel.for_gripper(LEFT, JawViewConfig(), JawEnsemble(nets), {"note": 1}, seen, 0.45, 0.3)
    path = tmp_path / "left.state"
    model.save(path)
    back = load_state_model(path)
    views = np.random.default_rng(0).random((5, 3, 48, 48), dtype=np.float32)
    np.testing.assert_allclose(back.predict(views), model.predict(views), atol=1e-6)
    with torch.inference_mode():  # the ensemble's logit is its networks' mean
        logits = [net(torch.from_numpy(views)).numpy() for net in nets]
    np.testing.assert_allclose(back.predict(views), 1 / (1 + np.exp(-np.mean(logits, axis=0))), atol=1e-6)
    assert abs(logits[0] - logits[1]).max() > 1e-3 and len(back.net.members) == 2
    assert back.gripper == "left" and back.view == JawViewConfig() and back.summary == {"note": 1}
    assert (back.scene_threshold, back.occupied_threshold) == (0.45, 0.3)
    np.testing.assert_allclose(back.clip_views.closed, seen.closed)
    np.testing.assert_allclose(back.clip_views.open, seen.open)
    back.check_gripper(LEFT)
    with pytest.raises(FvlaError, match="trained for gripper 'left'.*not for 'right'"):
        back.check_gripper(RIGHT)
    hand = BodyBounds(np.array([-0.03, -0.11, -0.15]), np.array([0.03, -0.04, -0.09]))
    with pytest.raises(FvlaError, match="body or occluders .* differ .* recalibrate"):
        back.check_gripper(replace(LEFT, occluders=(hand,)))  # the views would be masked otherwise
    data = torch.load(path, weights_only=True)
    del data["occupied_threshold"]
    torch.save(data, tmp_path / "old.state")
    with pytest.raises(FvlaError, match="damaged state model .*recalibrate"):
        load_state_model(tmp_path / "old.state")
    (tmp_path / "junk.state").write_bytes(b"not a model")
    with pytest.raises(FvlaError, match="not a state model"):
        load_state_model(tmp_path / "junk.state")


def test_a_frame_is_outside_the_clips_views_when_one_state_was_never_labelled_from_near_its_side():
    """The clip saw the closed jaw from behind and above, the open one from there and from the
    side: a frame from behind is inside, one from the side is outside (the closed state was never
    seen from there), its mirror in x too (the training flips x), and the angle is measured from
    the fingers' centre, not the TCP."""
    jaw = LEFT.jaw

    def seen_from(azimuth_deg: float, elevation_deg: float, distance_m: float = 0.5) -> np.ndarray:
        """T_cam_gripper with the camera at that direction from the fingers' centre (gripper frame)."""
        a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
        d = np.array([np.sin(a) * np.cos(e), np.sin(e), -np.cos(a) * np.cos(e)])
        centre = jaw_centre_gripper(jaw)
        return looking_at(centre + distance_m * d, centre)

    behind = [seen_from(a, 30.0) for a in np.linspace(-10.0, 10.0, 9)]
    side = [seen_from(80.0, 10.0)]
    clip = ClipViews(np.array([view_direction_gripper(T, jaw) for T in behind]),
                     np.array([view_direction_gripper(T, jaw) for T in behind + side]))
    tests = [seen_from(4.0, 36.0), seen_from(80.0, 10.0), seen_from(-80.0, 10.0), seen_from(0.0, 30.0, 2.0)]
    directions = np.array([view_direction_gripper(T, jaw) for T in tests])
    nearest = clip.nearest_deg(directions)
    assert nearest[0].max() < 7.0 and nearest[3].max() < 1e-6  # near the clip's views; farther off on the same ray
    assert nearest[1, 1] < 1e-6 and nearest[1, 0] > 60.0  # the open jaw was seen from the side, the closed never
    np.testing.assert_allclose(nearest[2], nearest[1], atol=1e-9)
    assert clip.outside(directions, 10.0).tolist() == [False, True, True, False]
    assert ClipViews(np.zeros((0, 3)), clip.open).outside(directions, 170.0).all()  # no closed frame at all


def test_the_classifier_reads_what_fills_the_fingers_places_not_where_they_fall_in_the_view():
    """The head pools the features inside each finger channel's place and outside them all:
    moving the whole view by one feature cell (4 px) leaves P(open) as it was, and what fills
    the open fingers' place is what changes it."""
    net = JawNet(channels=3).eval()
    for module in net.modules():  # a trained network's statistics, not the identity of a fresh one
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)

    def view(dx: int, filled: bool) -> np.ndarray:
        v = np.zeros((3, 48, 48), np.float32)
        v[0] = 0.4  # the masked background
        y, x = slice(14, 30), slice(14 + dx, 22 + dx)  # the open fingers' place ...
        v[2, y, x] = 1.0
        v[1, 22:30, 24 + dx:28 + dx] = 1.0  # ... and the closed ones'
        v[0, y, x] = 0.1 if filled else 0.4  # a dark finger there, or nothing
        v[0, 22:30, 24 + dx:28 + dx] = 0.7
        return v

    p = net(torch.from_numpy(np.stack([view(0, True), view(4, True), view(0, False), view(4, False)])))
    p = p.detach().numpy()
    assert abs(p[0] - p[1]) < 1e-4 and abs(p[2] - p[3]) < 1e-4
    assert abs(p[0] - p[2]) > 100 * abs(p[0] - p[1])


# -- the commands on synthetic episodes -----------------------------------------------------------

@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """Two one-handed episodes, their first 9 s (the first grasps and lets go, the second
    grasps), with a jaw that opens past its body's sides."""
    root = tmp_path_factory.mktemp("state")
    wide = box_tag_layout("left", 0, jaw=Jaw(open_width_m=0.13, closed_width_m=0.02, finger_length_m=0.10))
    synth(root / "s", SynthConfig(episodes=2, seconds=9.0, scale=0.5, seed=4, calibration_frames=0,
                                  robot_episodes=0, leave_field_prob=0.0, occluder_prob=0.0),
          log=lambda m: None, grippers=[wide])
    raw, work = root / "s" / "handheld", root / "work"
    RIGHT.save(raw / "right.gripper.json")
    truth = {ep: read_track(raw / "truth" / f"{ep}.truth.csv") for ep in ("ep000", "ep001")}
    name, other = "left", "right"
    labels = []
    states = [int(r["open"]) for r in truth["ep000"] if r["gripper"] == name]
    start = 0
    for k in list(transitions(np.array(states))) + [len(states)]:
        labels.append((start, k - 3, "open" if states[start] else "closed"))  # a few frames left unlabelled
        start = k + 2
    write_labels(root / "labels.csv", [r for r in labels if r[0] <= r[1]])
    return root, raw, work, truth, name, other


def test_calibrate_on_one_clip_and_classify_another_episode(session, capsys):
    root, raw, work, truth, name, other = session
    gripper = raw / f"{name}.gripper.json"
    model = root / f"{name}.state"
    assert calibrate_main(["state", str(raw / "ep000.mp4"), "--camera", str(raw / "camera.json"), "--gripper",
                           str(gripper), "--labels", str(root / "labels.csv"), "--out", str(model),
                           "--set", "augment_copies=2", "epochs=8", "ensemble=2"]) == 0
    trained = json.loads(capsys.readouterr().out.strip().splitlines()[-1].split(": ", 1)[1])
    assert trained["gripper"] == name and trained["labelled_tracked_frames"]["closed"] >= 10
    assert trained["networks"] == 2 and len(load_state_model(model).net.members) == 2
    assert 0.0 <= trained["holdout_accuracy"] <= 1.0
    assert model.exists() and not list(root.glob(".state-clip.*"))  # its temporary tracking is gone
    args = ["run", str(raw), "--camera", str(raw / "camera.json"), "--gripper", str(gripper), "--out", str(work),
            "--episodes", "ep001", "--state-model", str(model)]
    assert track_main(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1].split(": ", 1)[1])
    assert summary["state"]["done"] == 1 and summary["state"]["render_ms"] + summary["state"]["classify_ms"] < 10
    rows = [r for r in read_track(work / "ep001" / "track.csv") if r["gripper"] == name]
    true_open = {r["frame"]: r["open"] for r in truth["ep001"] if r["gripper"] == name}
    assert all(r["open"] in ("0", "1") for r in rows)  # every row, lost ones too, gets the decoded state
    right = [r["open"] == true_open[r["frame"]] for r in rows]
    assert np.mean(right) > 0.85
    decoded = np.array([int(r["open"]) for r in rows])
    assert len(transitions(decoded)) <= len(transitions(np.array([int(true_open[r["frame"]]) for r in rows]))) + 1
    with open(work / "ep001" / "state.csv", newline="") as f:
        state_rows = list(csv.DictReader(f))
    assert tuple(state_rows[0]) == STATE_COLUMNS and len(state_rows) == len(rows)
    assert {r["source"] for r in state_rows} <= {"image", "hidden", "decoded"}
    assert all((r["source"] == "image") == (r["p_open"] != "") for r in state_rows)
    record = json.loads((work / "ep001" / "state.json").read_text())["summary"][name]
    assert 0 <= record["outside_clip_views"] <= record["classified"]  # the model knows its clip's views
    # The detect stage's scene behind the grippers is the frames' own pixels wherever no gripper covers them.
    scene = read_scene(work / "ep001")
    assert trained["scene_threshold"] is not None and 0 <= record["open_place_empty"] <= record["classified"]
    assert record["open_place_empty"] + record["open_place_occupied"] <= record["classified"]  # never both
    poses = measured_poses(work / "ep001", name)
    camera = load_camera(raw / "camera.json")
    grippers = [load_gripper(raw / f"{g}.gripper.json") for g in (name,)]
    for k, grey in episode_frames(work, "ep001"):
        if k in poses and k % 40 == 0:
            free = ~cover_mask(camera, grippers[0], poses[k], 0.02, grey.shape) & (scene > 0)
            diff = np.abs(grey[free] - scene_gain(grey, scene) * scene[free])  # the exposure wanders
            assert np.median(diff) <= 2 and np.mean(diff > 20) < 0.02, k
    # Again: nothing to do.
    assert track_main(args) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1].split(": ", 1)[1])
    assert again["state"]["unchanged"] == 1
    # A model for another gripper is refused before anything runs.
    code = track_main(["state", str(raw), "--camera", str(raw / "camera.json"), "--gripper",
                       str(raw / f"{other}.gripper.json"), "--out", str(work), "--state-model", str(model)])
    assert code != 0
    assert f"trained for gripper {name!r}, which none of the --gripper files names" in capsys.readouterr().err
    # Frames whose track the smoother distrusts (lost) get no view, though the detect stage measured them.
    track = work / "ep001" / "track.csv"
    original = track.read_text()
    with open(track, newline="") as f:
        all_rows = list(csv.DictReader(f))
    distrusted = sorted(poses)[20:40]
    for r in all_rows:
        if r["gripper"] == name and int(r["frame"]) in distrusted:
            r.update({c: "" for c in POSE_COLUMNS}, status="lost")
    with open(track, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=TRACK_COLUMNS)
        writer.writeheader()
        writer.writerows(all_rows)
    try:
        _, states = classify_episode(work, "ep001", camera, grippers, {name: load_state_model(model)}, StateConfig(),
                                     ViewTimer())
    finally:
        track.write_text(original)
    s = states[name]
    source = dict(zip(s.frames.tolist(), s.source))
    assert all(source[k] == "decoded" for k in distrusted)
    assert sum(v == "image" for v in source.values()) > 20


def test_a_clip_where_the_gripper_is_never_tracked_is_refused(session, capsys):
    root, raw, work, truth, name, other = session
    code = calibrate_main(["state", str(raw / "ep000.mp4"), "--camera", str(raw / "camera.json"), "--gripper",
                           str(raw / f"{other}.gripper.json"), "--labels", str(root / "labels.csv"),
                           "--out", str(root / "other.state")])
    assert code != 0 and not (root / "other.state").exists()
    assert f"gripper {other!r} is never tracked in the clip" in capsys.readouterr().err


def test_a_hidden_change_goes_to_the_pause_not_to_where_a_reach_slows_to_zero_between_two_moves():
    fps = 30.0
    t = (np.arange(150) / fps * 1e9).astype(np.int64)
    x = np.zeros(150)
    # Five reaches of 15 cm, each from rest to rest (minimum jerk, 1 s: 0.28 m/s at the peak),
    # one after another, and one pause of 0.4 s (frames 80-91) between the third and the fourth.
    for n, (a, b) in enumerate(((0, 20), (20, 50), (50, 80), (92, 122), (122, 149))):
        k = np.arange(a, b + 1)
        x[a:b + 1] = 0.15 * (n + min_jerk((k - a) / (b - a)))
    x[80:92] = x[80]
    positions = np.column_stack([x, np.zeros(150), np.zeros(150)])
    p = np.full(150, np.nan)
    p[:15], p[135:] = 0.95, 0.05  # open, then the jaw hidden through three stops and the pause, then closed
    config = StateConfig()
    weights = still_weights(t, positions, config.speed_window_s, config.still_speed_mps, config.still_switch_boost)
    assert weights[[20, 50, 122]].max() < 1 + config.still_switch_boost / 2 < weights[84:88].min()
    states, _ = decode_states(t, p, config.switch_per_s, config.p_floor, weights)
    assert len(transitions(states)) == 1 and 80 <= transitions(states)[0] <= 92


def test_the_switch_rate_takes_the_measured_poses_where_the_smoother_distrusts_the_track():
    """A hand reaches fast away from the camera to grasp, pauses, and comes back; the smoother
    distrusts the far, fast frames (lost in track.csv) while the detect stage measured them. The
    change no frame shows goes to the pause only when those poses give the speed there."""
    fps, n = 30.0, 120
    t = (np.arange(n) / fps * 1e9).astype(np.int64)
    z = np.zeros(n)
    z[25:46] = 0.12 * min_jerk(np.arange(21) / 20)  # out (0.34 m/s at the peak) ...
    z[46:75] = 0.12  # ... the pause ...
    z[75:96] = 0.12 * (1 - min_jerk(np.arange(21) / 20))  # ... and back
    poses = [se3.transform(np.eye(3), [0.0, 0.0, 0.5 + zz]) for zz in z]
    lost = (t >= t[38]) & (t <= t[82])
    rows = [dict(zip(TRACK_COLUMNS, map(str, track_row(k, int(t[k]), "g", None if lost[k] else poses[k],
                                                          "lost" if lost[k] else "measured", 4, 0.3))))
            for k in range(n)]
    p = np.full(n, np.nan)
    p[:26], p[95:] = 0.95, 0.05  # open, the jaw hidden from the reach's start to its end, then closed
    config = StateConfig()
    measured = {k: poses[k] for k in range(n)}
    changes = {}
    for name, known in (("measured", measured), ("track only", {})):
        weights = track_switch_weights(rows, t, config, known)
        states, _ = decode_states(t, p, config.switch_per_s, config.p_floor, weights)
        assert len(transitions(states)) == 1
        changes[name] = int(transitions(states)[0])
    assert 50 <= changes["measured"] <= 72, changes  # in the pause
    assert not 46 <= changes["track only"] <= 75, changes  # the lost stretch counted as moving


def test_a_change_no_frame_shows_is_placed_where_the_hand_is_still_and_one_bad_still_frame_flips_nothing():
    t = np.arange(120) * 33_333_333
    p = np.full(120, np.nan)
    p[:30], p[90:] = 0.95, 0.05  # open, then 60 frames with the jaw hidden, then closed
    positions = np.zeros((120, 3))
    positions[:, 0] = 0.3 * t * 1e-9  # moving at 0.3 m/s ...
    positions[70:, 0] = positions[70, 0]  # ... until the hand stops at frame 70
    config = StateConfig()
    weights = still_weights(t, positions, config.speed_window_s, config.still_speed_mps, config.still_switch_boost)
    still_from = 70 + int(np.ceil(config.speed_window_s / 2 * 30))  # half a speed window after the stop
    assert weights[:60].max() < 1.01 and weights[still_from:].min() > 9.9
    states, posterior = decode_states(t, p, config.switch_per_s, config.p_floor, weights)
    assert len(transitions(states)) == 1 and 70 <= transitions(states)[0] <= 90  # in the still stretch
    assert posterior[75] < posterior[65] < posterior[35]  # the stretch is uncertain, less so where still
    # A lost track (NaN positions) keeps the plain rate.
    positions[40:50] = np.nan
    assert np.allclose(still_weights(t, positions, 0.2, 0.05, 9.0)[41:48], 1.0)
    # While the hand is still, one confidently wrong frame still flips nothing.
    q = np.full(120, 0.05)
    q[60] = 1.0
    states, _ = decode_states(t, q, config.switch_per_s, config.p_floor, np.full(119, 1 + config.still_switch_boost))
    assert not states.any()
