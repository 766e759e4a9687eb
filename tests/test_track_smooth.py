"""The GTSAM smoother on tracks made here: exact on clean corners, deaf to one wrong detection,
gaps bridged or split by length, dropped frames handled by the stamps; ``fvla-track run`` on a
synthetic session."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from fvla.calibrate import se3
from fvla.calibrate.camera import paper_camera
from fvla.calibrate.gripper import box_tag_layout
from fvla.collect.synth import SynthConfig, synth
from fvla.config import load_configs
from fvla.errors import FvlaError
from fvla.trackfile import TRACK_COLUMNS, read_track
from fvla.tracking.cli import main
from fvla.tracking.config import DetectConfig
from fvla.tracking.smoother import (FrameCorners, SmoothConfig, corner_covariance_px, smooth_gripper, tag_motion_px,
                                    track_gripper_fixed_lag)
from fvla.tracking.views import facing_tags

CAM = paper_camera()
GRIPPER = box_tag_layout("left", 0)
PERIOD_NS = 33_333_333


def true_pose(t: float) -> np.ndarray:
    """A gripper weaving 0.5 m before the lens, turning as it goes."""
    p = np.array([0.15 * np.sin(t), 0.05 * np.cos(0.7 * t), 0.5 + 0.05 * np.sin(1.3 * t)])
    R = se3.rotation_between([0.0, 0.0, -1.0], se3.normalize(-p))
    return se3.transform(R @ se3.rotation_from_rotvec([0.4 + 0.2 * np.sin(t), 0.3 * np.cos(t), 0.2]), p)


def observe(stamps_ns, noise_px, rng, skip=()):
    """Corners of the tags facing the lens (with noise) and rough per-frame starting poses."""
    truth, corners, seeds = {}, {}, {}
    obj = GRIPPER.tag_corners_gripper()
    for k, t_ns in enumerate(stamps_ns):
        T = true_pose(t_ns * 1e-9)
        truth[k] = T
        if k in skip:
            continue
        ids = facing_tags(GRIPPER, T, CAM)
        uv = np.concatenate([CAM.project(obj[i] @ T[:3, :3].T + T[:3, 3])[0] for i in ids])
        uv = uv + rng.normal(0.0, noise_px, uv.shape)
        corners[k] = FrameCorners(k, tuple(ids), uv, CAM.unproject(uv)[0])
        seeds[k] = T @ se3.transform(se3.rotation_from_rotvec(rng.normal(0, 0.02, 3)), rng.normal(0, 0.005, 3))
    return truth, corners, seeds


def position_errors_mm(result, truth, status=None):
    return np.array([np.linalg.norm(f.T_cam_gripper[:3, 3] - truth[f.frame][:3, 3]) * 1000
                     for f in result.frames if f.T_cam_gripper is not None and (status is None or f.status == status)])


def test_clean_corners_give_the_exact_track():
    stamps = np.arange(90) * PERIOD_NS
    truth, corners, seeds = observe(stamps, 0.0, np.random.default_rng(0))
    result = smooth_gripper(CAM, GRIPPER, stamps, corners, seeds)
    assert result.segments == 1 and {f.status for f in result.frames} == {"measured"}
    assert position_errors_mm(result, truth).max() < 0.05
    for f in result.frames:
        d = truth[f.frame][:3, :3].T @ f.T_cam_gripper[:3, :3]
        assert np.degrees(np.linalg.norm(se3.rotvec_from_rotation(d))) < 0.01
        assert f.reproj_px < 0.01 and f.trusted


def test_one_wrong_detection_barely_moves_the_track():
    """A tag misread in one frame pulls the track by less than a millimetre away from where it
    would be had that detection never been made (its loss of information aside)."""
    stamps = np.arange(90) * PERIOD_NS
    rng = np.random.default_rng(1)
    truth, corners, seeds = observe(stamps, 0.2, rng)
    c = corners[45]
    without = dict(corners)
    without[45] = FrameCorners(45, c.tag_ids[1:], c.uv_px[4:], c.rays_cam[4:])
    reference = smooth_gripper(CAM, GRIPPER, stamps, without, seeds)
    bad_uv = c.uv_px.copy()
    bad_uv[:4] += [14.0, -9.0]  # the first tag's corners misplaced in this frame
    corners[45] = FrameCorners(45, c.tag_ids, bad_uv, CAM.unproject(bad_uv)[0])
    dirty = smooth_gripper(CAM, GRIPPER, stamps, corners, seeds)
    moved = [np.linalg.norm(a.T_cam_gripper[:3, 3] - b.T_cam_gripper[:3, 3]) * 1000
             for a, b in zip(reference.frames, dirty.frames)]
    assert max(moved) < 1.0
    plain = smooth_gripper(CAM, GRIPPER, stamps, corners, seeds, SmoothConfig(robust_loss="huber"))
    assert np.linalg.norm(plain.frames[45].T_cam_gripper[:3, 3] - reference.frames[45].T_cam_gripper[:3, 3]) * 1000 > max(moved)


def test_short_gaps_are_interpolated_and_long_ones_split_the_track():
    stamps = np.arange(240) * PERIOD_NS
    short = set(range(60, 72))  # 0.4 s
    long = set(range(140, 200))  # 2 s
    truth, corners, seeds = observe(stamps, 0.2, np.random.default_rng(2), skip=short | long)
    result = smooth_gripper(CAM, GRIPPER, stamps, corners, seeds, SmoothConfig(max_gap_s=0.5))
    status = [f.status for f in result.frames]
    assert result.segments == 2
    assert all(status[k] == "interpolated" for k in short)
    assert all(status[k] == "lost" for k in long)
    gap = position_errors_mm(result, truth, "interpolated")
    assert np.median(gap) < 5.0
    sigma_in_gap = max(result.frames[k].pos_sigma_mm for k in short)
    assert sigma_in_gap > np.median([f.pos_sigma_mm for f in result.frames if f.status == "measured"])


def test_a_dropped_frame_is_bridged_by_the_time_stamps():
    """The camera dropped a frame: the stamps jump by two periods and the motion model follows."""
    stamps = np.concatenate((np.arange(50), np.arange(51, 100))) * PERIOD_NS
    truth, corners, seeds = observe(stamps, 0.2, np.random.default_rng(3))
    result = smooth_gripper(CAM, GRIPPER, stamps, corners, seeds)
    assert np.median(position_errors_mm(result, truth)) < 1.0
    assert position_errors_mm(result, truth)[48:52].max() < 3.0


def test_the_fixed_lag_mode_is_causal_and_close_to_the_batch_solve():
    stamps = np.arange(120) * PERIOD_NS
    truth, corners, seeds = observe(stamps, 0.2, np.random.default_rng(4), skip=set(range(60, 66)))
    live = track_gripper_fixed_lag(CAM, GRIPPER, stamps, corners, seeds, SmoothConfig(mode="fixed_lag", lag_s=0.5))
    batch = smooth_gripper(CAM, GRIPPER, stamps, corners, seeds)
    assert [f.status for f in live.frames] == [f.status for f in batch.frames]
    assert np.median(position_errors_mm(live, truth)) < 1.5 * np.median(position_errors_mm(batch, truth)) + 0.2
    # Causal: the estimate of frame 80 is the same whether or not later frames exist.
    early = {k: c for k, c in corners.items() if k <= 80}
    cut = track_gripper_fixed_lag(CAM, GRIPPER, stamps, early, seeds, SmoothConfig(mode="fixed_lag", lag_s=0.5))
    np.testing.assert_allclose(cut.frames[80].T_cam_gripper, live.frames[80].T_cam_gripper, atol=1e-9)


def test_settings_of_two_stages_come_from_one_set_of_overrides(tmp_path):
    detect, smooth = load_configs((DetectConfig, SmoothConfig), None, ["max_gap_s=1.5", "target_tag_px=24"])
    assert smooth.max_gap_s == 1.5 and detect.target_tag_px == 24
    with pytest.raises(FvlaError, match="unknown setting"):
        load_configs((DetectConfig, SmoothConfig), None, ["max_gapp=1"])


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    synth(root / "s", SynthConfig(episodes=1, seconds=2.0, hands=2, scale=0.5, seed=5, calibration_frames=0,
                                  robot_episodes=0, leave_field_prob=0.0), log=lambda m: None)
    raw, work = root / "s" / "handheld", root / "work"
    args = ["run", str(raw), "--camera", str(raw / "camera.json"), "--gripper", str(raw / "left.gripper.json"),
            "--gripper", str(raw / "right.gripper.json"), "--out", str(work)]
    return raw, work, args


def test_run_writes_smoothed_tracks_with_sigmas(tracked, capsys):
    raw, work, args = tracked
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1].split(": ", 1)[1])
    assert summary["detect"]["done"] == 1 and summary["smooth"]["done"] == 1
    rows = read_track(work / "ep000" / "track.csv")
    assert tuple(rows[0]) == TRACK_COLUMNS
    truth = {(r["frame"], r["gripper"]): r for r in read_track(raw / "truth" / "ep000.truth.csv")}
    assert len(rows) == len(truth)
    errs = []
    for r in rows:
        assert r["t_ns"] == truth[(r["frame"], r["gripper"])]["t_ns"] and r["open"] == ""
        if r["status"] != "lost":
            t = truth[(r["frame"], r["gripper"])]
            errs.append(np.linalg.norm([float(r[c]) - float(t[c]) for c in "xyz"]) * 1000)
    assert len(errs) > 0.9 * len(rows) and np.median(errs) < 2.5
    sigma = (work / "ep000" / "track_sigma.csv").read_text().splitlines()
    assert sigma[0] == "frame,t_ns,gripper,pos_sigma_mm,rot_sigma_deg,trusted" and len(sigma) == len(rows) + 1
    state = json.loads((work / "ep000" / "smooth.json").read_text())["summary"]
    assert set(state) == {"left", "right"} and all(s["segments"] >= 1 for s in state.values())
    # Run again: both stages find nothing to do.
    assert main(args) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1].split(": ", 1)[1])
    assert again["detect"]["unchanged"] == 1 and again["smooth"]["unchanged"] == 1


def rrd_rows(path) -> dict[str, int]:
    """Rows per entity in a saved recording, read back with Rerun's own reader."""
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for line in RrdReader(path).store().summary().splitlines():
        entity, count = line.split()[0], int(line.split("rows=")[1].split()[0])
        rows[entity] = rows.get(entity, 0) + count
    return rows


def test_the_rerun_recording_holds_frames_detections_poses_and_plots(tracked, capsys):
    raw, work, args = tracked
    if not (work / "ep000" / "track.csv").exists():
        assert main(args) == 0
    out = work / "view.rrd"
    code = main(["view", str(work / "ep000"), "--camera", str(raw / "camera.json"), "--gripper",
                 str(raw / "left.gripper.json"), "--gripper", str(raw / "right.gripper.json"), "--out", str(out),
                 "--set", "every=2"])
    assert code == 0 and out.exists() and not list(work.glob(".view.rrd.part"))
    rows = rrd_rows(out)
    track = read_track(work / "ep000" / "track.csv")
    frames = len({r["frame"] for r in track})
    assert rows["/fisheye/image"] == (frames + 1) // 2
    for name in ("left", "right"):
        posed = [r for r in track if r["gripper"] == name and r["status"] != "lost"]
        assert rows[f"/world/{name}/track"] == len(posed) + 1  # and its static axes
        assert rows[f"/fisheye/{name}/reprojected"] == frames
        assert rows[f"/fisheye/{name}/detected"] == frames
        assert rows[f"/world/{name}/trajectory"] == 1
        assert rows[f"/views/{name}"] == sum(int(r["frame"]) % 2 == 0 for r in posed)
        assert rows[f"/plots/{name}/pos_sigma_mm"] > 0.9 * frames
    assert main(["view", str(work), "--camera", str(raw / "camera.json"), "--gripper",
                 str(raw / "left.gripper.json")]) == 2
    assert "not an episode folder" in capsys.readouterr().err


def test_smoothing_an_episode_never_detected_is_reported_and_skipped(tracked, tmp_path):
    from fvla.calibrate.camera import load_camera
    from fvla.calibrate.gripper import load_gripper
    from fvla.collect.ingest import ingest
    from fvla.tracking.smooth import smooth

    raw, _, _ = tracked
    camera = load_camera(raw / "camera.json")
    ingest(raw, tmp_path / "w", camera)
    lines = []
    summary = smooth(tmp_path / "w", camera, [load_gripper(raw / "left.gripper.json")], log=lines.append)
    assert summary["failed"] == 1 and "run fvla-track detect" in summary["failures"]["ep000"]
    assert len(lines) == 1 and not (tmp_path / "w" / "ep000" / "track.csv").exists()


def test_a_bound_that_distrusts_many_frames_says_how_to_loosen_it(tracked, tmp_path):
    from fvla.calibrate.camera import load_camera
    from fvla.calibrate.gripper import load_gripper
    from fvla.tracking.smooth import smooth

    raw, work, args = tracked
    if not (work / "ep000" / "detect.json").exists():
        assert main(args) == 0
    copy = tmp_path / "w"
    shutil.copytree(work, copy)
    lines = []
    grippers = [load_gripper(raw / f"{side}.gripper.json") for side in ("left", "right")]
    summary = smooth(copy, load_camera(raw / "camera.json"), grippers, SmoothConfig(max_sigma_mm=0.01), log=lines.append)
    assert summary["done"] == 1
    assert "max_sigma_mm=0.01" in lines[-1] and "--set max_sigma_mm" in lines[-1]
    assert all(r["status"] == "lost" for r in read_track(copy / "ep000" / "track.csv"))


def test_a_frame_that_pins_nothing_is_not_trusted():
    """An isolated frame whose corners all look along one ray pins neither the depth nor the
    rotation: its sigma says so (or GTSAM gives up on it), and the rest of the track is unaffected."""
    stamps = np.arange(60) * PERIOD_NS
    truth, corners, seeds = observe(stamps, 0.0, np.random.default_rng(5), skip=set(range(30, 59)))
    ray = corners[0].rays_cam[0]
    corners[59] = FrameCorners(59, (0,), np.repeat(corners[0].uv_px[:1], 4, axis=0), np.repeat(ray[None], 4, axis=0))
    seeds[59] = seeds[0]
    for solve in (smooth_gripper, track_gripper_fixed_lag):
        result = solve(CAM, GRIPPER, stamps, corners, seeds, SmoothConfig())
        assert not result.frames[59].trusted
        assert position_errors_mm(result, truth)[:30].max() < 0.1


def test_corner_noise_grows_along_the_tags_motion_more_than_across_it():
    config = SmoothConfig()
    still = corner_covariance_px(np.zeros(2), config)
    assert np.allclose(still, config.corner_sigma_px ** 2 * np.eye(2))
    d = se3.normalize(np.array([3.0, 4.0, 0.0]))[:2]
    cov = corner_covariance_px(10.0 * d, config)
    along, across = d @ cov @ d, np.array([-d[1], d[0]]) @ cov @ np.array([-d[1], d[0]])
    assert along == pytest.approx(config.corner_sigma_px ** 2 * (1 + (10 / config.motion_ref_px) ** 2))
    assert across == pytest.approx(config.corner_sigma_px ** 2 * (1 + (10 / config.across_motion_ref_px) ** 2))
    assert along > across
    # A tag's motion is its shorter step: a misread neighbour (one long step) does not count.
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    frames = {k: FrameCorners(k, (0,), uv + shift, np.zeros((4, 3)))
              for k, shift in ((0, [0.0, 0.0]), (1, [2.0, 0.0]), (2, [30.0, 9.0]))}
    assert np.allclose(tag_motion_px(frames, 1, 0, causal=False), [2.0, 0.0])
    assert np.allclose(tag_motion_px(frames, 2, 0, causal=True), [28.0, 9.0])
    assert np.allclose(tag_motion_px(frames, 0, 0, causal=True), [0.0, 0.0])
