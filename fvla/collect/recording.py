"""Robot recordings in MCAP: a robot episode's end-effector poses and gripper states beside
its video, in Foxglove's well-known schemas so that a recording opens in Foxglove as it is.

Channels (log time = capture time, on the same clock as the camera's ``frames.csv``):

- ``/<arm>/ee_pose``, ``foxglove.PoseInFrame`` (protobuf): the TCP (the gripper frame of
  DESIGN.md) in the frame ``<arm>_base``, at the control rate;
- ``/<arm>/gripper``, ``fvla.GripperState`` (JSON; Foxglove has no gripper schema):
  ``command`` (0 closed .. 1 open) and, when the robot reports it, the measured ``width_m``;
- ``/camera/calibration``, ``foxglove.CameraCalibration`` with the ``kannala_brandt`` model
  (this camera's), once at the start;
- ``/tf``, ``foxglove.FrameTransform``: ``camera`` -> ``<arm>_base`` for each calibrated arm, once.

``camera.json`` and ``arms.json`` also go in as attachments, so that the exact files travel with
the recording. The writer streams to ``<name>.part`` in small chunks and renames the file into
place when it closes: a recorder that dies leaves a ``.part`` file that reads back up to its last
complete chunk (:func:`read_robot_recording` says so with ``complete=False``).
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from fvla.calibrate import se3
from fvla.calibrate.camera import FisheyeCamera
from fvla.errors import FvlaError
from fvla.files import CommitOnSuccess

GRIPPER_SCHEMA = {
    "type": "object", "title": "fvla.GripperState",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "command": {"type": "number", "description": "commanded opening, 0 closed .. 1 open"},
        "width_m": {"type": "number", "description": "measured finger gap, when reported"},
    },
}
PART_SUFFIX = ".part"


def _set_stamp(msg, t_ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(t_ns), 1_000_000_000)


class RobotRecordingWriter(CommitOnSuccess):
    """``with RobotRecordingWriter(path, ["left", "right"], camera) as rec: rec.pose(...)``.

    ``chunk_bytes`` bounds what a crash can lose: at the control rate of two arms a 16 kB
    chunk is about a second of data.
    """

    def __init__(self, path: str | Path, arms: list[str], camera: FisheyeCamera | None = None,
                 T_cam_base: dict[str, np.ndarray] | None = None, t0_ns: int = 0,
                 chunk_bytes: int = 16 * 1024):
        self.path = Path(path)
        self.arms = list(arms)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._part = self.path.with_name(self.path.name + PART_SUFFIX)
        # mcap's writer flushes the file after every chunk: a chunk is on disk once emitted.
        self._file = open(self._part, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="fisheye-vla")
        pose_schema = register_schema(self._writer, PoseInFrame)
        gripper_schema = self._writer.register_schema(
            "fvla.GripperState", "jsonschema", json.dumps(GRIPPER_SCHEMA).encode())
        self._pose = {a: self._writer.register_channel(f"/{a}/ee_pose", "protobuf", pose_schema) for a in self.arms}
        self._gripper = {a: self._writer.register_channel(f"/{a}/gripper", "json", gripper_schema) for a in self.arms}
        self._sequence = 0
        if camera is not None:
            self._write_calibration(camera, t0_ns)
        if T_cam_base:
            self._write_arms(T_cam_base, t0_ns)

    def _add(self, channel: int, t_ns: int, data: bytes) -> None:
        self._writer.add_message(channel, int(t_ns), data, int(t_ns), sequence=self._sequence)
        self._sequence += 1

    def _write_calibration(self, camera: FisheyeCamera, t_ns: int) -> None:
        K = np.asarray(camera.K, dtype=np.float64)
        msg = CameraCalibration(frame_id="camera", width=camera.width, height=camera.height,
                                distortion_model="kannala_brandt", D=[float(d) for d in camera.D],
                                K=K.ravel().tolist(), R=np.eye(3).ravel().tolist(),
                                P=np.hstack((K, np.zeros((3, 1)))).ravel().tolist())
        _set_stamp(msg, t_ns)
        channel = self._writer.register_channel("/camera/calibration", "protobuf",
                                                register_schema(self._writer, CameraCalibration))
        self._add(channel, t_ns, msg.SerializeToString())
        self._writer.add_attachment(t_ns, t_ns, "camera.json", "application/json",
                                    json.dumps(camera.to_dict(), indent=1).encode())

    def _write_arms(self, T_cam_base: dict[str, np.ndarray], t_ns: int) -> None:
        channel = self._writer.register_channel("/tf", "protobuf", register_schema(self._writer, FrameTransform))
        arms_json = {}
        for arm, T in T_cam_base.items():
            x, y, z, qx, qy, qz, qw = (float(v) for v in se3.pose7_from_matrix(np.asarray(T)))
            msg = FrameTransform(parent_frame_id="camera", child_frame_id=f"{arm}_base")
            _set_stamp(msg, t_ns)
            msg.translation.x, msg.translation.y, msg.translation.z = x, y, z
            msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = qx, qy, qz, qw
            self._add(channel, t_ns, msg.SerializeToString())
            arms_json[arm] = {"T_cam_base": [x, y, z, qx, qy, qz, qw]}
        self._writer.add_attachment(t_ns, t_ns, "arms.json", "application/json",
                                    json.dumps(arms_json, indent=1).encode())

    def pose(self, arm: str, t_ns: int, T_base_ee: np.ndarray) -> None:
        """The arm's TCP pose in its base frame at capture time ``t_ns``."""
        msg = PoseInFrame(frame_id=f"{arm}_base")
        _set_stamp(msg, t_ns)
        x, y, z, qx, qy, qz, qw = (float(v) for v in se3.pose7_from_matrix(np.asarray(T_base_ee)))
        p, q = msg.pose.position, msg.pose.orientation
        p.x, p.y, p.z, q.x, q.y, q.z, q.w = x, y, z, qx, qy, qz, qw
        self._add(self._pose[arm], t_ns, msg.SerializeToString())

    def gripper(self, arm: str, t_ns: int, command: float, width_m: float | None = None) -> None:
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        msg = {"timestamp": {"sec": sec, "nsec": nsec}, "command": float(command)}
        if width_m is not None:
            msg["width_m"] = float(width_m)
        self._add(self._gripper[arm], t_ns, json.dumps(msg).encode())

    def close(self) -> None:
        self._writer.finish()
        self._file.close()
        os.replace(self._part, self.path)

    def abort(self) -> None:
        """Give up: the partial file is removed (a crash, unlike an abort, leaves it)."""
        self._file.close()
        self._part.unlink(missing_ok=True)


@dataclass(frozen=True)
class PoseTrack:
    t_ns: np.ndarray  # (N,) int64
    T_base_ee: np.ndarray  # (N, 4, 4)


@dataclass(frozen=True)
class GripperTrack:
    t_ns: np.ndarray  # (N,) int64
    command: np.ndarray  # (N,) 0 closed .. 1 open
    width_m: np.ndarray  # (N,), NaN where not reported


@dataclass(frozen=True)
class RobotRecording:
    arms: tuple[str, ...]
    poses: dict[str, PoseTrack]
    grippers: dict[str, GripperTrack]
    camera: FisheyeCamera | None  # from the camera.json attachment
    T_cam_base: dict[str, np.ndarray]  # from /tf, for the arms it calibrates
    complete: bool  # False for a recording whose writer never finished (a .part file)
    messages: int


def read_robot_recording(path: str | Path) -> RobotRecording:
    """Read a robot episode's MCAP (or what a crashed writer left in ``<name>.part``)."""
    path = Path(path)
    if not path.exists() and path.with_name(path.name + PART_SUFFIX).exists():
        path = path.with_name(path.name + PART_SUFFIX)
    if not path.exists():
        raise FvlaError(f"{path}: no such robot recording")
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    poses: dict[str, list] = {}
    grippers: dict[str, list] = {}
    T_cam_base: dict[str, np.ndarray] = {}
    camera = None
    complete, count = False, 0
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    count += 1
                    _decode(channels[record.channel_id], schemas, record, poses, grippers, T_cam_base)
                elif isinstance(record, Attachment) and record.name == "camera.json":
                    camera = FisheyeCamera.from_dict(json.loads(record.data))
            complete = True
        except (McapError, EOFError, ValueError, KeyError, struct.error) as exc:
            reason = str(exc) or type(exc).__name__
            if path.suffix != PART_SUFFIX:
                if not count:
                    raise FvlaError(f"{path}: not a readable MCAP file ({reason}); re-record or "
                                    "re-export it") from None
                raise FvlaError(f"{path}: damaged after {count} messages ({reason}); a finished "
                                "recording should read to its end") from None
    arms = tuple(sorted(set(poses) | set(grippers)))
    return RobotRecording(
        arms=arms,
        poses={a: PoseTrack(np.array([t for t, _ in poses.get(a, [])], dtype=np.int64),
                            np.array([T for _, T in poses.get(a, [])]).reshape(-1, 4, 4)) for a in arms},
        grippers={a: GripperTrack(np.array([g[0] for g in grippers.get(a, [])], dtype=np.int64),
                                  np.array([g[1] for g in grippers.get(a, [])], dtype=np.float64),
                                  np.array([g[2] for g in grippers.get(a, [])], dtype=np.float64))
                  for a in arms},
        camera=camera, T_cam_base=T_cam_base, complete=complete, messages=count)


def _decode(channel: Channel, schemas: dict[int, Schema], message: Message, poses: dict,
            grippers: dict, T_cam_base: dict) -> None:
    schema = schemas.get(channel.schema_id)
    name = schema.name if schema else ""
    if name == "foxglove.PoseInFrame" and channel.topic.endswith("/ee_pose"):
        msg = PoseInFrame.FromString(message.data)
        p, q = msg.pose.position, msg.pose.orientation
        T = se3.matrix_from_pose7(np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w]))
        poses.setdefault(channel.topic.split("/")[1], []).append((message.log_time, T))
    elif name == "fvla.GripperState":
        msg = json.loads(message.data)
        grippers.setdefault(channel.topic.split("/")[1], []).append(
            (message.log_time, float(msg["command"]), float(msg.get("width_m", float("nan")))))
    elif name == "foxglove.FrameTransform":
        msg = FrameTransform.FromString(message.data)
        if msg.parent_frame_id == "camera" and msg.child_frame_id.endswith("_base"):
            t, r = msg.translation, msg.rotation
            T_cam_base[msg.child_frame_id[: -len("_base")]] = se3.matrix_from_pose7(
                np.array([t.x, t.y, t.z, r.x, r.y, r.z, r.w]))
