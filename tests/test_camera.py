"""The fisheye model: OpenCV's numbers where OpenCV is right, correct past 90°, and clear
errors for bad camera files."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from conftest import rays_at, small_camera
from fvla.calibrate.camera import FisheyeCamera, load_camera
from fvla.calibrate.se3 import angle_between
from fvla.errors import FvlaError


@pytest.mark.parametrize("camera", ["cam_small", "cam_paper", "cam_real", "skewed"])
def test_project_matches_opencv_below_89_degrees(camera, request):
    cam = small_camera(skew=1.7) if camera == "skewed" else request.getfixturevalue(camera)
    rng = np.random.default_rng(1)
    theta_max = min(math.radians(89.0), cam.theta_max_rad)
    rays = rays_at(rng.uniform(0, theta_max, 5000), rng.uniform(-math.pi, math.pi, 5000))
    points = rays * rng.uniform(0.05, 20.0, (5000, 1))
    uv, valid = cam.project(points)
    alpha = cam.K[0, 1] / cam.K[0, 0]
    K_cv = cam.K.copy()
    K_cv[0, 1] = 0.0
    uv_cv, _ = cv2.fisheye.projectPoints(points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                         K_cv, cam.D, alpha=alpha)
    assert valid.all()
    assert np.abs(uv - uv_cv.reshape(-1, 2)).max() < 1e-6


@pytest.mark.parametrize("camera", ["cam_small", "cam_paper", "cam_real"])
def test_round_trip_over_the_whole_valid_field(camera, request):
    cam = request.getfixturevalue(camera)
    theta = np.linspace(0.0, cam.theta_max_rad, 2001)
    phi = np.linspace(-math.pi, math.pi, 2001)
    rays = rays_at(theta, phi)
    uv, valid = cam.project(rays)
    back, valid_back = cam.unproject(uv)
    assert valid.all() and valid_back.all()
    assert angle_between(back, rays).max() < 1e-9
    uv_again, _ = cam.project(back)
    assert np.abs(uv_again - uv).max() < 1e-6


def test_rays_past_90_degrees_are_not_folded(cam_paper):
    theta = np.radians([80.0, 90.0, 100.0, 110.0])
    uv, valid = cam_paper.project(rays_at(theta, np.zeros(4)))
    radius = uv[:, 0] - cam_paper.K[0, 2]
    assert valid.all() and np.all(np.diff(radius) > 0)
    # OpenCV (x/z) sends the 100° ray to the mirror image of the 80° one, across the centre.
    uv_cv, _ = cv2.fisheye.projectPoints(rays_at(theta, np.zeros(4)).reshape(-1, 1, 3),
                                         np.zeros(3), np.zeros(3), cam_paper.K, cam_paper.D)
    assert abs(uv_cv.reshape(-1, 2)[2, 0] - (2 * cam_paper.K[0, 2] - uv[0, 0])) < 1e-6
    assert uv[2, 0] - uv[0, 0] > 100


def test_validity_masks(cam_paper):
    _, valid = cam_paper.project(rays_at(np.radians([109.9, 110.1, 180.0]), np.zeros(3)))
    assert valid.tolist() == [True, False, False]
    _, valid = cam_paper.project(np.zeros((1, 3)))
    assert not valid[0]
    rays, valid = cam_paper.unproject([[971.5, 971.5], [0.0, 0.0], [971.5, 15.0]])
    assert valid.tolist() == [True, False, True]
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    assert np.allclose(rays[0], [0, 0, 1])


def test_non_monotonic_distortion_is_refused():
    with pytest.raises(FvlaError, match="not monotonic") as info:
        FisheyeCamera(width=800, height=800, K=np.diag([250.0, 250.0, 1.0]) + [[0, 0, 400], [0, 0, 400], [0, 0, 0]],
                      D=[0.0, -0.08, 0.0, 0.0], max_fov_deg=220.0)
    assert "\n" not in str(info.value)
    # The same lens is fine when its valid field stops before θd turns over.
    FisheyeCamera(width=800, height=800, K=[[250.0, 0, 400], [0, 250.0, 400], [0, 0, 1]],
                  D=[0.0, -0.08, 0.0, 0.0], max_fov_deg=120.0)


def test_camera_json_round_trip_keeps_extra_fields(tmp_path, cam_small):
    data = cam_small.to_dict() | {"rms_px": 0.21, "images_used": 14}
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(data))
    loaded = load_camera(path)
    loaded.save(tmp_path / "again.json")
    assert json.loads((tmp_path / "again.json").read_text()) == data
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again.json", "camera.json"]


@pytest.mark.parametrize("change, message", [
    (lambda d: d.pop("D"), "missing 'D'"),
    (lambda d: d.pop("max_fov_deg"), "missing 'max_fov_deg'"),
    (lambda d: d.update(model="pinhole"), "model 'pinhole' is not supported"),
    (lambda d: d.update(K=[[1, 0], [0, 1]]), "3x3"),
    (lambda d: d.update(D=[0.1, 0.2]), "four finite numbers"),
    (lambda d: d.update(width="wide"), "malformed"),
])
def test_bad_camera_json_gives_one_line_errors(tmp_path, cam_small, change, message):
    data = cam_small.to_dict()
    change(data)
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(data))
    with pytest.raises(FvlaError, match=message) as info:
        load_camera(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)


def test_unreadable_camera_files(tmp_path):
    with pytest.raises(FvlaError, match="not found"):
        load_camera(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{model: ")
    with pytest.raises(FvlaError, match="not valid JSON"):
        load_camera(tmp_path / "bad.json")


def test_image_size_mismatch(cam_small):
    with pytest.raises(FvlaError, match="640x600") as info:
        cam_small.check_image_size(1032, 778)
    assert "1032x778" in str(info.value)
