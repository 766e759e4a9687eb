"""Camera intrinsics: the fit against known cameras, the real Fisheye1 images against OpenCV,
a rendered synthetic AprilGrid recording end to end, and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import FISHEYE1
from fvla.calibrate import se3
from fvla.calibrate.board import BoardDetector, BoardView
from fvla.calibrate.camera import FisheyeCamera, load_camera, paper_camera
from fvla.calibrate.cli import main
from fvla.calibrate.intrinsics import calibrate_intrinsics
from fvla.calibrate.target import AprilGrid, Checkerboard, load_target
from fvla.calibrate.views import TargetInput, ViewSelection, find_views
from fvla.collect.synth import SynthConfig, board_poses, scaled_camera, synth
from fvla.errors import FvlaError


def projected_views(camera: FisheyeCamera, board, n: int, noise_px: float, seed: int = 0,
                    reach: float = 1.0) -> list[BoardView]:
    """Board views as a perfect detector with Gaussian noise would give them."""
    rng = np.random.default_rng(seed)
    cam = FisheyeCamera(width=camera.width, height=camera.height, K=camera.K.tolist(),
                        D=camera.D.tolist(), max_fov_deg=camera.max_fov_deg * reach)
    points = board.corners_target() if isinstance(board, Checkerboard) else np.concatenate(
        list(board.tag_corners_target().values()))
    views = []
    for k, T in enumerate(board_poses(cam, board, n, rng)):
        uv, valid = camera.project(points @ T[:3, :3].T + T[:3, 3])
        inside = valid & (uv >= 0).all(1) & (uv[:, 0] < camera.width) & (uv[:, 1] < camera.height)
        views.append(BoardView(k, f"view {k}", points[inside], uv[inside] + rng.normal(0, noise_px, uv[inside].shape),
                               partial=not inside.all()))
    return views


def test_fit_recovers_a_220_degree_camera_from_corners_past_90_degrees():
    truth = scaled_camera(paper_camera(), 0.5)
    views = projected_views(truth, AprilGrid(), 24, noise_px=0.1)
    calib = calibrate_intrinsics(views, truth.width, truth.height)
    K = calib.camera.K
    assert abs(K[0, 0] / truth.K[0, 0] - 1) < 2e-4 and abs(K[1, 1] / truth.K[1, 1] - 1) < 2e-4
    assert np.hypot(*(K[:2, 2] - truth.K[:2, 2])) < 0.1
    assert calib.theta_max_seen_deg > 100  # the corners reach well past 90°
    assert 0.08 < calib.rms_px < 0.16  # the noise, √2 · 0.1 for a 2-D error
    # the model agrees with the truth everywhere it was calibrated, to about the noise
    rays = se3.normalize(np.random.default_rng(1).normal(size=(2000, 3)) * [1, 1, 0.5] + [0, 0, 0.1])
    rays = rays[se3.angle_from_axis(rays) < np.radians(calib.theta_max_seen_deg)]
    a, _ = calib.camera.project(rays)
    b, _ = truth.project(rays)
    assert np.percentile(np.linalg.norm(a - b, axis=1), 99) < 0.2
    assert calib.camera.extras["images_used"] == len(views) and set(calib.std) >= {"fx", "k4"}
    assert calib.std["fx"] < 0.1


def test_synthetic_boards_stay_on_a_sensor_that_crops_the_image_circle():
    """A full-frame fisheye (1920x1080, 200°: the sensor cuts the circle above and below): the
    synthetic world's calibration boards land on the sensor, a checkerboard wholly inside the
    field (it is found only whole), and they still spread over the image."""
    cam = FisheyeCamera(width=1920, height=1080, K=[[560.0, 0, 958.2], [0, 561.0, 541.7], [0, 0, 1]],
                        D=[0.04, -0.01, 0.002, -0.0003], max_fov_deg=200.0)
    assert not cam.field_inside_image()
    rng = np.random.default_rng(5)
    for board in (AprilGrid(), Checkerboard(rows=6, cols=8, square_m=0.04)):
        w, h = board.size_m()
        outline = np.array([[x * w, y * h, 0.0] for x in np.linspace(0, 1, 9) for y in np.linspace(0, 1, 9)])
        centres = []
        for T in board_poses(cam, board, 24, rng):
            uv, valid = cam.project(outline @ T[:3, :3].T + T[:3, 3])
            assert cam.in_image(uv[valid]).all()
            assert valid.all() or isinstance(board, AprilGrid)
            centres.append(uv[valid].mean(axis=0))
        c = np.array(centres)
        assert np.ptp(c[:, 0]) > 0.6 * cam.width and np.ptp(c[:, 1]) > 0.5 * cam.height


def test_outlier_corners_and_a_wrong_view_are_rejected_and_reported():
    truth = scaled_camera(paper_camera(), 0.5)
    views = projected_views(truth, Checkerboard(rows=6, cols=8, square_m=0.04), 16, noise_px=0.1, seed=3)
    rng = np.random.default_rng(0)
    bad = views[2]
    uv = bad.uv_px.copy()
    uv[[3, 17, 30]] += rng.normal(0, 6.0, (3, 2))  # three corners that a detector got wrong
    views[2] = BoardView(bad.frame, bad.name, bad.points_target, uv, bad.partial)
    w = views[5]  # a view whose ordering is scrambled: it must go as a whole
    views[5] = BoardView(w.frame, w.name, w.points_target, w.uv_px[rng.permutation(len(w.uv_px))], w.partial)
    calib = calibrate_intrinsics(views, truth.width, truth.height)
    assert "view 5" in calib.rejected_views and calib.rejected_corners >= 3
    # the rest fits as the clean views do: within three of its reported standard deviations
    assert abs(calib.camera.K[0, 0] - truth.K[0, 0]) < 3 * calib.std["fx"] and calib.rms_px < 0.2


def test_too_few_views_and_a_target_never_seen_get_clear_errors(tmp_path):
    truth = scaled_camera(paper_camera(), 0.5)
    views = projected_views(truth, AprilGrid(), 2, noise_px=0.1)
    with pytest.raises(FvlaError, match="only 2 usable view"):
        calibrate_intrinsics(views, truth.width, truth.height)
    images = tmp_path / "blank"
    images.mkdir()
    import cv2
    for k in range(4):
        cv2.imwrite(str(images / f"{k}.png"), np.full((120, 160), 128, np.uint8))
    (tmp_path / "target.json").write_text(json.dumps({"type": "checkerboard", "rows": 6, "cols": 4, "square_m": 0.03}))
    assert main(["camera", str(images), "--target", str(tmp_path / "target.json"),
                 "--out", str(tmp_path / "camera.json")]) == 2
    assert not (tmp_path / "camera.json").exists()
    assert main(["camera", str(tmp_path / "nothing.mp4"), "--target", str(tmp_path / "target.json"),
                 "--out", str(tmp_path / "camera.json")]) == 2


def test_a_board_seen_only_near_the_centre_warns_that_the_edge_is_uncalibrated():
    truth = scaled_camera(paper_camera(), 0.5)
    views = projected_views(truth, AprilGrid(), 12, noise_px=0.1, reach=0.45)
    calib = calibrate_intrinsics(views, truth.width, truth.height)
    assert calib.theta_max_seen_deg < 70
    assert calib.warnings and "extrapolated" in calib.warnings[0]
    assert calib.camera.max_fov_deg <= 2 * calib.theta_max_seen_deg  # the valid field is what was seen


@pytest.mark.skipif(not (FISHEYE1 / "target.json").exists(), reason="needs ../shared/data")
def test_real_fisheye1_images_match_opencv_and_use_the_partial_boards_too():
    from fvla.calibrate.bench import opencv_calibrate

    target = load_target(FISHEYE1 / "target.json")
    source = TargetInput(FISHEYE1)
    quick = find_views(source, BoardDetector(target, partial=False, exhaustive=False), ViewSelection())
    assert len(quick) == 9  # the README's nine full-board images
    ours = calibrate_intrinsics(quick, *source.size)
    cv = opencv_calibrate(quick, source.size)
    assert ours.rms_px <= cv["rms_px"] + 1e-6 and abs(cv["rms_px"] - 0.388) < 0.001
    K = ours.camera.K
    for got, want in ((K[0, 0], cv["fx"]), (K[1, 1], cv["fy"]), (K[0, 2], cv["cx"]), (K[1, 2], cv["cy"])):
        assert abs(got - want) < 0.5
    every = find_views(source, BoardDetector(target), ViewSelection())
    assert len(every) == 15 and sum(v.partial for v in every) >= 1
    all_views = calibrate_intrinsics(every, *source.size)
    assert len(all_views.views) == 15 and all_views.rms_px < 0.4
    assert abs(all_views.camera.K[0, 0] - K[0, 0]) < 2.0


def test_cli_calibrates_a_rendered_aprilgrid_recording_end_to_end(tmp_path, capsys):
    """The synthetic world's 220° camera at half size (972², tags half as many pixels as in the
    benchmark's full-size recording, where the focal comes within 0.01 %): focal and centre
    from a video, through frame selection and re-detection in rectified views."""
    synth(tmp_path / "s", SynthConfig(episodes=0, robot_episodes=0, calibration_frames=110, scale=0.5,
                                      calibration_targets="aprilgrid", seed=4), log=lambda m: None)
    folder = tmp_path / "s" / "calibration" / "aprilgrid"
    out = tmp_path / "camera.json"
    assert main(["camera", str(folder / "calib.mp4"), "--target", str(folder / "target.json"),
                 "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1].split(": ", 1)[1])
    truth, ours = load_camera(folder / "camera.json"), load_camera(out)
    assert abs(ours.K[0, 0] / truth.K[0, 0] - 1) < 4e-3 and abs(ours.K[1, 1] / truth.K[1, 1] - 1) < 4e-3
    assert np.hypot(*(ours.K[:2, 2] - truth.K[:2, 2])) < 0.5
    assert ours.extras["rms_px"] == summary["rms_px"] < 0.5 and ours.max_fov_deg > 200
    report = json.loads((tmp_path / "camera.report.json").read_text())
    assert report["theta_max_seen_deg"] > 100 and (tmp_path / "camera.report.png").exists()
    assert sum(n for k, n in report["corners_by_angle_deg"].items() if float(k.split("-")[0]) >= 90) > 50
