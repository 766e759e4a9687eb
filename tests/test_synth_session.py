"""A generated session is honest: tags and board corners are detected where the ground truth
puts them, files are laid out as DESIGN.md says, and the same seed gives the same files."""

from __future__ import annotations

import csv
import subprocess
import sys
from dataclasses import replace

import cv2
import numpy as np
import pytest

from conftest import small_camera
from fvla.calibrate import paper_camera, se3
from fvla.calibrate.camera import load_camera
from fvla.calibrate.gripper import load_gripper, tag_corners_tag
from fvla.calibrate.target import Checkerboard
from fvla.collect.cli import main
from fvla.collect.furniture import Tabletop, room
from fvla.collect.primitives import Plane, Quad
from fvla.collect.synth import SynthConfig, record_calibration, scaled_camera, synth
from fvla.collect.textures import tag_albedo
from fvla.collect.reader import read_frames
from fvla.collect.video import VideoWriter
from fvla.collect.world import World
from fvla.render import Renderer, RenderConfig
from fvla.render.views import VirtualView
from fvla.tracking.apriltag import TagDetector

SHARP = dict(exposure_s=0.0, occluder_prob=0.0, leave_field_prob=0.0, calibration_frames=0,
             robot_episodes=0)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def full_session(tmp_path_factory):
    """One second of two hands at the paper camera's full 1944x1944, without blur."""
    out = tmp_path_factory.mktemp("full")
    synth(out, SynthConfig(episodes=1, seconds=1.0, hands=2, seed=3, **SHARP), log=lambda m: None)
    return out / "handheld"


def test_session_is_a_raw_folder_with_truth(full_session):
    names = sorted(p.name for p in full_session.iterdir())
    assert names == ["camera.json", "ep000.frames.csv", "ep000.mp4", "ep000.objects.csv", "episodes.csv",
                     "left.gripper.json", "right.gripper.json", "truth"]
    stamps = [int(r["t_ns"]) for r in read_csv(full_session / "ep000.frames.csv")]
    frames = list(read_frames(full_session / "ep000.mp4"))
    assert len(frames) == len(stamps) == 31 and frames[0].shape == (1944, 1944, 3)
    assert np.all(np.diff(stamps) > 0) and abs(np.median(np.diff(stamps)) - 1e9 / 30) < 1e6
    truth = read_csv(full_session / "truth" / "ep000.truth.csv")
    assert len(truth) == 2 * len(frames)
    assert {r["gripper"] for r in truth} == {"left", "right"}
    assert all(r["status"] == "measured" and r["open"] in ("0", "1") for r in truth)
    assert all(int(r["visible_tags"]) == len(r["visible_ids"].split(";")) for r in truth if r["visible_ids"])
    episodes = read_csv(full_session / "episodes.csv")
    assert episodes[0]["episode"] == "ep000" and episodes[0]["domain"] == "human"
    assert "put the" in episodes[0]["instruction"]


def test_tags_in_the_video_are_where_the_truth_projects_them(full_session):
    """Detected through the H.264 encoder: median corner error below 0.3 px, and every tag
    the truth calls visible and that faces the lens within 60° is found."""
    camera = load_camera(full_session / "camera.json")
    grippers = {g.name: g for g in (load_gripper(full_session / f"{n}.gripper.json")
                                    for n in ("left", "right"))}
    truth = read_csv(full_session / "truth" / "ep000.truth.csv")
    detector = TagDetector(threads=2)
    errors, missed = [], 0
    for k, frame in enumerate(read_frames(full_session / "ep000.mp4")):
        if k % 15:
            continue
        found = {d.tag_id: d for d in detector.detect(cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY))}
        for row in (r for r in truth if int(r["frame"]) == k):
            g = grippers[row["gripper"]]
            T = se3.matrix_from_pose7([float(row[c]) for c in ("x", "y", "z", "qx", "qy", "qz", "qw")])
            corners = g.tag_corners_gripper()
            for tag_id in (int(i) for i in row["visible_ids"].split(";") if i):
                points = corners[tag_id] @ T[:3, :3].T + T[:3, 3]
                T_tag = T @ g.T_gripper_tag[g.tag_ids.index(tag_id)]
                facing = se3.normalize(T_tag[:3, 3]) @ T_tag[:3, 2]  # cos of the viewing angle
                if tag_id not in found:
                    missed += facing > 0.5  # grazing views may go unseen; a tag within 60° may not
                    continue
                uv, _ = camera.project(points)
                errors += list(np.linalg.norm(found[tag_id].corners_px - uv, axis=1))
    assert len(errors) >= 4 * 8 and missed == 0
    assert np.median(errors) < 0.3 and np.percentile(errors, 90) < 0.6


def test_a_tags_pose_from_a_rectified_view_matches_the_truth():
    """Render a tag, look at it through a local view of the project's renderer, detect it
    there and solve its pose with the view's pinhole intrinsics: it is the true pose."""
    cam = small_camera()
    world = World(cam, [Plane([0, 0, 1], 1.5, lambda p: np.full((len(p), 3), 0.5, np.float32))])
    size = 0.06
    d = se3.normalize(np.array([0.9, -0.3, 0.4]))  # ~66° off the optical axis
    R = se3.rotation_between([0, 0, 1.0], se3.normalize(d + [0.0, 0.3, 0.0])) @ se3.rotation_about_z(0.4)
    T_cam_tag = se3.transform(R, 0.4 * d)
    image = world.render([[Quad(T_cam_tag, size * 10 / 16, size * 10 / 16, tag_albedo("tag36h11", 5))]])
    view = VirtualView.from_fov(d, 40.0, 224, 224)
    local = Renderer(cam, RenderConfig()).local_view(image, view)
    (det,) = TagDetector().detect(cv2.cvtColor(local, cv2.COLOR_RGB2GRAY))
    ok, rvec, tvec = cv2.solvePnP(tag_corners_tag(size), det.corners_px, view.K, None,
                                  flags=cv2.SOLVEPNP_IPPE_SQUARE)
    assert ok and det.tag_id == 5
    R_view_tag, _ = cv2.Rodrigues(rvec)
    R_est = view.R_cam_view @ R_view_tag
    t_est = view.R_cam_view @ tvec.ravel()
    assert np.linalg.norm(t_est - T_cam_tag[:3, 3]) < 0.003
    assert np.degrees(np.linalg.norm(se3.rotvec_from_rotation(R_est.T @ R))) < 1.5


def test_checkerboard_corners_in_a_calibration_frame_match_the_truth(tmp_path):
    cam = scaled_camera(paper_camera(), 0.5)
    world = World(cam, room(Tabletop(), np.random.default_rng(0)))
    board = Checkerboard(rows=6, cols=8, square_m=0.04)
    config = replace(SynthConfig(**SHARP), calibration_frames=45)
    record_calibration(world, board, config, tmp_path, np.random.default_rng(1))
    truth = read_csv(tmp_path / "truth" / "calib.truth.csv")
    errors = []
    for k, frame in enumerate(read_frames(tmp_path / "calib.mp4")):
        if k % 15 != 3:  # a frame in each dwell
            continue
        gray = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
        found, corners = cv2.findChessboardCornersSB(gray, (board.cols, board.rows), cv2.CALIB_CB_ACCURACY)
        if not found:
            continue
        T = se3.matrix_from_pose7([float(truth[k][c]) for c in ("x", "y", "z", "qx", "qy", "qz", "qw")])
        uv, _ = cam.project(board.corners_target() @ T[:3, :3].T + T[:3, 3])
        c = corners.reshape(-1, 2)
        if np.linalg.norm(c[::-1] - uv, axis=1).mean() < np.linalg.norm(c - uv, axis=1).mean():
            c = c[::-1]  # OpenCV may number the corners from the other end of the board
        errors.append(np.linalg.norm(c - uv, axis=1))
    assert len(errors) >= 2
    assert np.median(np.concatenate(errors)) < 0.3
    assert (tmp_path / "target.json").exists() and (tmp_path / "camera.json").exists()


def test_same_seed_same_files_and_gaps_of_known_length(tmp_path):
    config = SynthConfig(episodes=1, seconds=0.0, scale=0.2, seed=11, hands=1, calibration_frames=0,
                         leave_field_prob=1.0, occluder_prob=0.0)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    # its first 13 s, no robot: the grasp, the put-down and 0.8 s outside the field
    synth(a, replace(config, seconds=13.0, robot_episodes=0), log=lambda m: None)
    # twice more, cut to 2 s so that the test stays short: once in this process, once by the
    # command, with the handheld and the robot episode made side by side in two forked workers
    # (a fresh process: this one has threads a fork could deadlock on)
    synth(b, replace(config, seconds=2.0), log=lambda m: None)
    subprocess.run([sys.executable, "-m", "fvla.collect.cli", "synth", "--out", str(c), "--episodes", "1",
                    "--seconds", "2", "--scale", "0.2", "--seed", "11", "--set", "hands=1", "calibration_frames=0",
                    "leave_field_prob=1.0", "occluder_prob=0.0", "workers=2"], check=True, capture_output=True)
    for name in ("handheld/ep000.mp4", "handheld/ep000.frames.csv", "handheld/truth/ep000.truth.csv",
                 "handheld/episodes.csv", "handheld/ep000.objects.csv", "robot/ep000.mp4", "robot/ep000.mcap",
                 "robot/truth/arms.json"):
        assert (b / name).read_bytes() == (c / name).read_bytes(), name
    truth = read_csv(a / "handheld" / "truth" / "ep000.truth.csv")
    # objects.csv: the hand's fruit where the TCP grasps it, and the box it is put on
    from fvla.collect.raw import read_objects_csv

    fruit, box = read_objects_csv(a / "handheld" / "ep000.objects.csv")
    path = np.array([[float(r[c]) for c in "xyz"] for r in truth if r["gripper"] == fruit.slot])
    assert fruit.slot == box.slot == truth[0]["gripper"] and box.name.endswith("box")
    assert np.linalg.norm(path - fruit.p_cam, axis=1).min() < 0.005
    assert np.linalg.norm(path - box.p_cam, axis=1).min() < 0.04
    camera = load_camera(a / "handheld" / "camera.json")
    tcp = np.array([[float(r[c]) for c in "xyz"] for r in truth])
    _, in_field = camera.project(tcp)
    visible = np.array([int(r["visible_tags"]) for r in truth])
    assert (~in_field).sum() >= 10  # the hand left the field for a while
    assert np.all(visible[~in_field] == 0) and visible[in_field].max() >= 3
    speed = np.linalg.norm(np.diff(tcp, axis=0), axis=1) * 30
    assert 0.2 <= speed.max() <= 0.5 * 1.3  # human peak speeds (the arcs add a little)


def test_a_failed_recording_leaves_nothing_behind(tmp_path):
    with pytest.raises(RuntimeError):
        with VideoWriter(tmp_path / "ep.mp4", 64, 64, 30) as video:
            video.write(np.zeros((64, 64, 3), np.uint8), 0)
            raise RuntimeError("camera unplugged")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args, message", [
    (["synth", "--out", "OUT", "--set", "region=R9"], "region must be one of R1, R2, R3"),
    (["synth", "--out", "OUT", "--set", "hands=3"], "hands must be 1, 2 or 0"),
    (["synth", "--out", "OUT", "--set", "colour=red"], "unknown setting(s) colour"),
    (["synth", "--out", "OUT", "--camera", "MISSING"], "MISSING"),
])
def test_bad_input_gets_one_line(tmp_path, capsys, args, message):
    args = [str(tmp_path / a) if a in ("OUT", "MISSING") else a for a in args]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fvla-collect: error:") and message in err and "\n" not in err
    assert not (tmp_path / "OUT").exists()


def test_cli_writes_a_small_session(tmp_path, capsys):
    # in-process, so no forked workers (the command's default; this process has threads)
    assert main(["synth", "--out", str(tmp_path), "--episodes", "1", "--seconds", "0.5",
                 "--scale", "0.15", "--set", "calibration_frames=0", "workers=1"]) == 0
    assert (tmp_path / "handheld" / "ep000.mp4").exists() and (tmp_path / "synth.json").exists()
    assert '"episodes": 1' in capsys.readouterr().out


def test_robot_session_logs_end_effector_poses_that_match_the_truth(tmp_path):
    import json as _json

    from mcap.reader import make_reader

    from fvla.collect.recording import read_robot_recording
    synth(tmp_path, SynthConfig(episodes=0, robot_episodes=1, seconds=1.0, scale=0.2,
                                calibration_frames=0, seed=5), log=lambda m: None)
    robot = tmp_path / "robot"
    assert read_csv(robot / "episodes.csv")[0]["domain"] == "robot"
    arms = _json.loads((robot / "truth" / "arms.json").read_text())
    bases = {k: se3.matrix_from_pose7(v["T_cam_base"]) for k, v in arms.items()}
    T_ee_gripper = se3.matrix_from_pose7(arms["left"]["T_ee_gripper"])
    truth = read_csv(robot / "truth" / "ep000.truth.csv")
    with open(robot / "ep000.mcap", "rb") as f:
        channels = {c.topic: s.name for s, c, m in make_reader(f).iter_messages()}
    assert channels["/left/ee_pose"] == channels["/right/ee_pose"] == "foxglove.PoseInFrame"
    assert channels["/camera/calibration"] == "foxglove.CameraCalibration"
    assert channels["/left/gripper"] == "fvla.GripperState"
    recording = read_robot_recording(robot / "ep000.mcap")
    assert recording.complete and recording.arms == ("left", "right")
    assert recording.camera.width == 388 and not recording.T_cam_base  # what calibration finds
    poses = recording.poses["left"]
    assert abs(np.median(np.diff(poses.t_ns)) - 1e9 / 30) < 1e3
    rows = [r for r in truth if r["gripper"] == "left"]
    t_truth = np.array([int(r["t_ns"]) for r in rows])
    for t_ns, T_base_ee in list(zip(poses.t_ns, poses.T_base_ee))[::7]:
        p_cam = (bases["left"] @ T_base_ee @ T_ee_gripper)[:3, 3]
        k = int(np.argmin(np.abs(t_truth - t_ns)))
        tcp = np.array([float(rows[k][c]) for c in "xyz"])
        # the robot's clock is offset from the camera's by under a frame: peak 0.5 m/s x 17 ms
        assert np.linalg.norm(p_cam - tcp) < 0.5 * abs(t_truth[k] - t_ns) * 1e-9 + 1e-6


def test_a_users_own_gripper_layout_is_drawn_where_its_truth_says(tmp_path):
    """A gripper.json that is not the nominal layout (smaller tags of another family, other
    ids, a body fitted around them) renders, and its tags land where the truth projects them."""
    from fvla.calibrate.gripper import BoxBody, Jaw, box_tag_layout
    mine = box_tag_layout("mine", 20, tag_size_m=0.028, body=BoxBody(0.09, 0.05, 0.06),
                          jaw=Jaw(0.07, 0.01, 0.06), family="tag25h9")
    mine.save(tmp_path / "mine.json")
    out = tmp_path / "s"
    assert main(["synth", "--out", str(out), "--episodes", "1", "--seconds", "0.2",
                 "--gripper", str(tmp_path / "mine.json"), "--set", "calibration_frames=0",
                 "--set", "robot_episodes=0", "--set", "exposure_s=0"]) == 0
    truth = read_csv(out / "handheld" / "truth" / "ep000.truth.csv")
    assert {r["gripper"] for r in truth} == {"mine"}
    camera = load_camera(out / "handheld" / "camera.json")
    frame = next(read_frames(out / "handheld" / "ep000.mp4"))
    found = {d.tag_id: d for d in TagDetector("tag25h9").detect(cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY))}
    T = se3.matrix_from_pose7([float(truth[0][c]) for c in ("x", "y", "z", "qx", "qy", "qz", "qw")])
    corners = mine.tag_corners_gripper()
    checked = 0
    for tag_id in (int(i) for i in truth[0]["visible_ids"].split(";") if i):
        if tag_id in found:
            uv, _ = camera.project(corners[tag_id] @ T[:3, :3].T + T[:3, 3])
            assert np.median(np.linalg.norm(found[tag_id].corners_px - uv, axis=1)) < 0.2
            checked += 1
    assert checked >= 1 and set(found) <= set(range(20, 26))


def test_recordings_made_side_by_side_come_back_in_order_and_pass_their_errors_on():
    script = """
from functools import partial
from fvla.collect.workers import run_recordings
from fvla.errors import FvlaError
print(run_recordings([partial(int, 3), partial(int, 5), partial(int, 7)], workers=2))
def full_disk():
    raise FvlaError("no space left on /out: free some and run synth again")
try:
    run_recordings([partial(int, 1), full_disk], workers=2)
except FvlaError as e:
    print("error:", e)
"""
    out = subprocess.run([sys.executable, "-c", script], check=True, capture_output=True, text=True).stdout
    assert out.splitlines() == ["[3, 5, 7]", "error: no space left on /out: free some and run synth again"]
