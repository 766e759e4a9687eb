"""Robot recordings in MCAP: round trip, Foxglove schemas, and a writer killed mid-episode."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from mcap.reader import make_reader

from fvla.calibrate import se3
from fvla.calibrate.camera import paper_camera
from fvla.collect.recording import RobotRecordingWriter, read_robot_recording
from fvla.errors import FvlaError

T0 = 1_700_000_000_000_000_000


def pose_at(k: int, arm: str) -> np.ndarray:
    side = 1.0 if arm == "left" else -1.0
    return se3.transform(se3.rotation_from_rotvec(np.array([0.1, side * 0.02 * k, 0.3])),
                         np.array([0.4 + 0.001 * k, side * 0.2, 0.3]))


def test_round_trip_keeps_poses_grippers_calibration_and_arm_transforms(tmp_path):
    camera = paper_camera()
    T_cam_left = se3.transform(se3.rotation_about_z(0.4), np.array([-0.3, 0.2, 0.6]))
    path = tmp_path / "ep000.mcap"
    with RobotRecordingWriter(path, ["left", "right"], camera, {"left": T_cam_left}, t0_ns=T0) as rec:
        for k in range(90):
            t = T0 + k * 33_333_333
            for arm in ("left", "right"):
                rec.pose(arm, t, pose_at(k, arm))
                rec.gripper(arm, t, k / 89, 0.08 * k / 89 if arm == "left" else None)
    assert not path.with_name("ep000.mcap.part").exists()
    got = read_robot_recording(path)
    assert got.complete and got.arms == ("left", "right") and got.messages == 90 * 4 + 2
    for arm in got.arms:
        assert np.array_equal(got.poses[arm].t_ns, T0 + np.arange(90) * 33_333_333)
        want = np.stack([pose_at(k, arm) for k in range(90)])
        assert np.abs(got.poses[arm].T_base_ee - want).max() < 1e-12
    assert np.allclose(got.grippers["left"].command, np.arange(90) / 89)
    assert np.allclose(got.grippers["left"].width_m, 0.08 * np.arange(90) / 89)
    assert np.isnan(got.grippers["right"].width_m).all()
    assert np.abs(got.T_cam_base["left"] - T_cam_left).max() < 1e-12 and "right" not in got.T_cam_base
    assert got.camera.to_dict() == camera.to_dict()
    # opens in Foxglove as it is: its well-known schemas, protobuf-encoded, plus attachments
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        kinds = {c.topic: (summary.schemas[c.schema_id].name, c.message_encoding)
                 for c in summary.channels.values()}
        attachments = {a.name for a in reader.iter_attachments()}
    assert kinds["/left/ee_pose"] == ("foxglove.PoseInFrame", "protobuf")
    assert kinds["/camera/calibration"] == ("foxglove.CameraCalibration", "protobuf")
    assert kinds["/tf"] == ("foxglove.FrameTransform", "protobuf")
    assert kinds["/right/gripper"] == ("fvla.GripperState", "json")
    assert attachments == {"camera.json", "arms.json"}


WRITER = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {root!r})
    from tests.test_recording import pose_at, T0
    from fvla.collect.recording import RobotRecordingWriter
    rec = RobotRecordingWriter({path!r}, ["left"], chunk_bytes=4096)
    for k in range(3000):
        rec.pose("left", T0 + k * 1000, pose_at(k, "left"))
        if k == 2000:
            print("written", flush=True)
    time.sleep(60)  # killed here, before close()
""")


def test_a_killed_writer_leaves_a_recording_readable_up_to_its_last_chunk(tmp_path):
    path = tmp_path / "ep000.mcap"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.Popen([sys.executable, "-c", WRITER.format(root=root, path=str(path))],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "written"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert not path.exists() and path.with_name("ep000.mcap.part").exists()
    got = read_robot_recording(path)  # finds the .part
    assert not got.complete
    n = len(got.poses["left"].t_ns)
    assert 1000 < n <= 3000  # everything up to the last complete chunk (about 40 poses each)
    assert np.array_equal(got.poses["left"].t_ns, T0 + np.arange(n) * 1000)
    assert np.abs(got.poses["left"].T_base_ee[-1] - pose_at(n - 1, "left")).max() < 1e-12


def test_an_aborted_or_damaged_recording_is_refused_or_removed(tmp_path):
    path = tmp_path / "ep.mcap"
    with pytest.raises(RuntimeError):
        with RobotRecordingWriter(path, ["left"]) as rec:
            rec.pose("left", T0, pose_at(0, "left"))
            raise RuntimeError("the robot faulted")
    assert not path.exists() and not path.with_name("ep.mcap.part").exists()
    with RobotRecordingWriter(path, ["left"]) as rec:
        for k in range(500):
            rec.pose("left", T0 + k, pose_at(k, "left"))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # a finished file must read to its end
    with pytest.raises(FvlaError, match="damaged after"):
        read_robot_recording(path)
    path.write_bytes(b"not an mcap file at all")
    with pytest.raises(FvlaError, match="not a readable MCAP"):
        read_robot_recording(path)
