"""Robot recordings in MCAP: end-effector poses and gripper commands beside the video.

Until the recording issue defines its schema, the synthetic world writes what that stage
needs, readable in Foxglove: JSON-encoded channels with Foxglove's well-known schema names.

- ``/<arm>/ee_pose`` (``foxglove.PoseInFrame``): the TCP (gripper frame) in ``<arm>_base``;
- ``/<arm>/gripper`` (``fvla.GripperCommand``): the commanded opening, 0 closed .. 1 open;
- ``/camera/calibration`` (``foxglove.CameraCalibration``, ``kannala_brandt``), once.

The base-to-camera transforms are what the arm calibration has to find, so they are not in
the recording: the synthetic world keeps them in its truth (``truth/arms.json``).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
from mcap.writer import Writer

from fvla.calibrate import se3
from fvla.calibrate.camera import FisheyeCamera
from fvla.files import write_bytes_atomic

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
SCHEMAS = {
    "foxglove.PoseInFrame": {"type": "object", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}}},
    "fvla.GripperCommand": {"type": "object", "properties": {
        "timestamp": _TIME, "open": {"type": "number", "description": "0 closed .. 1 open"},
        "width_m": {"type": "number"}}},
    "foxglove.CameraCalibration": {"type": "object", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "width": {"type": "integer"},
        "height": {"type": "integer"}, "distortion_model": {"type": "string"},
        "D": {"type": "array"}, "K": {"type": "array"}, "R": {"type": "array"}, "P": {"type": "array"}}},
}


def _stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // 1_000_000_000), "nsec": int(t_ns % 1_000_000_000)}


class RobotLog:
    """Collects a robot episode's messages, then writes the .mcap atomically."""

    def __init__(self, camera: FisheyeCamera, arms: list[str]):
        self.camera = camera
        self.arms = arms
        self.messages: list[tuple[str, int, dict]] = []

    def add(self, arm: str, t_ns: int, T_base_ee: np.ndarray, open_fraction: float, width_m: float):
        x, y, z, qx, qy, qz, qw = (float(v) for v in se3.pose7_from_matrix(T_base_ee))
        self.messages.append((f"/{arm}/ee_pose", t_ns, {
            "timestamp": _stamp(t_ns), "frame_id": f"{arm}_base",
            "pose": {"position": {"x": x, "y": y, "z": z},
                     "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}}))
        self.messages.append((f"/{arm}/gripper", t_ns, {
            "timestamp": _stamp(t_ns), "open": float(open_fraction), "width_m": float(width_m)}))

    def write(self, path: str | Path) -> None:
        buf = io.BytesIO()
        writer = Writer(buf)
        writer.start(profile="", library="fisheye-vla")
        ids = {name: writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
               for name, schema in SCHEMAS.items()}
        channels = {"/camera/calibration": writer.register_channel(
            "/camera/calibration", "json", ids["foxglove.CameraCalibration"])}
        for arm in self.arms:
            channels[f"/{arm}/ee_pose"] = writer.register_channel(f"/{arm}/ee_pose", "json", ids["foxglove.PoseInFrame"])
            channels[f"/{arm}/gripper"] = writer.register_channel(f"/{arm}/gripper", "json", ids["fvla.GripperCommand"])
        cam = self.camera
        t0 = min(t for _, t, _ in self.messages) if self.messages else 0
        K = np.asarray(cam.K, dtype=np.float64)
        calibration = {"timestamp": _stamp(t0), "frame_id": "camera", "width": cam.width,
                       "height": cam.height, "distortion_model": "kannala_brandt",
                       "D": [float(d) for d in cam.D], "K": K.ravel().tolist(),
                       "R": np.eye(3).ravel().tolist(),
                       "P": np.hstack((K, np.zeros((3, 1)))).ravel().tolist()}
        writer.add_message(channels["/camera/calibration"], t0, json.dumps(calibration).encode(), t0)
        for seq, (topic, t_ns, msg) in enumerate(sorted(self.messages, key=lambda m: m[1])):
            writer.add_message(channels[topic], t_ns, json.dumps(msg).encode(), t_ns, sequence=seq)
        writer.finish()
        write_bytes_atomic(path, buf.getvalue())
