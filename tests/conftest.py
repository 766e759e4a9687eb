"""Shared fixtures: small cameras made here, poses looking at a gripper, and the real data in
../shared/data when present."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fvla.calibrate import se3
from fvla.calibrate.camera import FisheyeCamera, load_camera, paper_camera

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
FISHEYE1 = SHARED_DATA / "ocamcalib-fisheye1"


def small_camera(fov_deg: float = 220.0, skew: float = 0.0) -> FisheyeCamera:
    """A 640x600 camera (not square, principal point off-centre) so that tests run fast."""
    return FisheyeCamera(width=640, height=600,
                         K=[[175.0, skew, 322.3], [0.0, 176.5, 297.8], [0.0, 0.0, 1.0]],
                         D=[-0.015, 0.002, -0.0004, 0.00002], max_fov_deg=fov_deg)


@pytest.fixture
def cam_small() -> FisheyeCamera:
    return small_camera()


@pytest.fixture
def cam_paper() -> FisheyeCamera:
    return paper_camera()


@pytest.fixture
def cam_real() -> FisheyeCamera:
    if not FISHEYE1.exists():
        pytest.skip("shared/data/ocamcalib-fisheye1 is not beside this checkout")
    return load_camera(FISHEYE1 / "opencv-camera.json")


def rays_at(theta_rad: np.ndarray, phi_rad: np.ndarray) -> np.ndarray:
    """Unit rays at angle θ from the optical axis and azimuth φ."""
    s = np.sin(theta_rad)
    return np.stack((s * np.cos(phi_rad), s * np.sin(phi_rad), np.cos(theta_rad)), axis=-1)


def looking_at(camera_gripper: np.ndarray, target_gripper: np.ndarray) -> np.ndarray:
    """T_cam_gripper for a camera at ``camera_gripper`` whose optical axis points at ``target_gripper``."""
    z = se3.normalize(np.asarray(target_gripper, float) - camera_gripper)
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = se3.normalize(np.cross(helper, z))
    R_gripper_cam = np.column_stack((x, np.cross(z, x), z))
    return se3.invert(se3.transform(R_gripper_cam, camera_gripper))
