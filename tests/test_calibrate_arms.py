"""Each arm's base in the camera and its gripper on the flange, from robot episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fvla.calibrate import se3
from fvla.calibrate.arms import ArmPair, calibrate_arm, interpolate_pose
from fvla.calibrate.calibrate_arms import arms_errors
from fvla.calibrate.camera import paper_camera
from fvla.calibrate.cli import main
from fvla.collect.recording import PoseTrack
from fvla.collect.synth import SynthConfig, scaled_camera, synth
from fvla.errors import FvlaError


def test_interpolated_robot_pose_lies_between_its_samples_and_not_across_gaps():
    A = se3.transform(np.eye(3), np.zeros(3))
    B = se3.transform(se3.rotation_about_z(0.4), np.array([0.1, 0.0, 0.0]))
    track = PoseTrack(np.array([0, 10_000_000, 500_000_000]), np.stack([A, B, B]))
    mid = interpolate_pose(track, 5_000_000, 0.1)
    assert np.allclose(mid[:3, 3], [0.05, 0, 0]) and np.allclose(mid[:3, :3], se3.rotation_about_z(0.2))
    assert interpolate_pose(track, 200_000_000, 0.1) is None  # inside a 0.49 s gap
    assert interpolate_pose(track, -1, 0.1) is None and interpolate_pose(track, 600_000_000, 0.1) is None


def test_a_wrist_that_never_turns_is_refused():
    camera = scaled_camera(paper_camera(), 0.5)
    pairs = [ArmPair(f"e:{k}", np.eye(4), se3.transform(np.eye(3), [0.01 * k, 0, 0]), np.zeros((4, 3)),
                     np.zeros((4, 2))) for k in range(20)]
    with pytest.raises(FvlaError, match="turns only 0°"):
        calibrate_arm(camera, "left", pairs)
    with pytest.raises(FvlaError, match="only 3 frames"):
        calibrate_arm(camera, "left", pairs[:3])


def test_cli_recovers_both_arms_from_a_synthetic_calibration_motion(tmp_path, capsys):
    """Half-size images (972²) at 7.5 frames a second (the bench records 30; this keeps the test
    short); the robot takes each gripper through ten wrist poses in view, its recording reports
    the flange 19 cm behind the gripper frame."""
    synth(tmp_path / "s", SynthConfig(episodes=0, robot_episodes=0, calibration_frames=0, scale=0.5,
                                      arm_calibration_poses=10, fps=7.5), log=lambda m: None)
    robot = tmp_path / "s" / "robot"
    out = tmp_path / "arms.json"
    assert main(["arms", str(robot), "--out", str(out)]) == 0
    ours, truth = json.loads(out.read_text()), json.loads((robot / "truth" / "arms.json").read_text())
    errors = arms_errors(ours, truth)
    closed = arms_errors({a: ours[a]["closed_form"] for a in ours}, truth)
    for arm in ("left", "right"):
        for key in ("T_cam_base", "T_ee_gripper"):  # the 1 mm and 0.2°
            assert errors[arm][f"{key}_mm"] < 1.0 and errors[arm][f"{key}_deg"] < 0.2
            assert errors[arm][f"{key}_mm"] < 3 * ours[arm]["std_mm"][key] + 0.3  # honest sigmas
        assert errors[arm]["T_cam_base_mm"] <= closed[arm]["T_cam_base_mm"] + 0.1  # GTSAM refines
        assert ours[arm]["tcp_reproj_px"] < 1.0
    assert (tmp_path / "arms.report.json").exists()
    (tmp_path / "empty").mkdir()
    assert main(["arms", str(tmp_path / "empty"), "--out", str(tmp_path / "a.json"),
                 "--camera", str(robot / "camera.json"), "--gripper", str(robot / "left.gripper.json")]) == 2
    assert "no robot episodes" in capsys.readouterr().err
