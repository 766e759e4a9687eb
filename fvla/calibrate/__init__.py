"""Rig geometry: the fisheye camera model, rotations, and (later) the calibrations of the
camera, the gripper's tag layout and each arm's base-to-camera transform. Imports nothing else
of the project."""

from fvla.calibrate.camera import FisheyeCamera, load_camera, paper_camera

__all__ = ["FisheyeCamera", "load_camera", "paper_camera"]
