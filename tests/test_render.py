"""The renderer against ground truth: perspective views of known scenes, maps against the exact
per-pixel map and OpenCV, token rays between views, the torch path against the CPU path."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from conftest import FISHEYE1, rays_at
from fvla.calibrate.camera import FisheyeCamera, paper_camera
from fvla.calibrate.se3 import angle_between, normalize
from fvla.collect.scene import great_circle_shader, render_fisheye
from fvla.errors import FvlaError
from fvla.render import Renderer, RenderConfig, VirtualView, front_camera_view, point_view, random_view
from fvla.render.batched import BatchedRenderer
from fvla.render.renderer import remap_grid_steps
from fvla.render.warp import OUTSIDE_PX, exact_source_map, fixed_point_maps, source_map, source_maps, view_cos_theta

DARK, LIGHT = 0.1, 0.9


def direction(theta_deg: float, phi_deg: float) -> np.ndarray:
    return rays_at(np.radians(theta_deg), np.radians(phi_deg))


@pytest.fixture(scope="module")
def edge_scene():
    """A small 220° camera looking at one great circle: a straight line in every view."""
    from conftest import small_camera
    cam = small_camera()
    normal = normalize(np.array([0.93, 0.2, -0.3]))
    image = render_fisheye(cam, great_circle_shader(normal[None], edge_width_rad=6.0 / 175.0))
    return cam, normal, image


@pytest.mark.parametrize("theta_deg, phi_deg", [(0, 0), (40, 80), (75, 100), (95, 85), (104, -95)])
def test_a_great_circle_stays_a_straight_line(edge_scene, theta_deg, phi_deg):
    cam, normal, image = edge_scene
    # Point the view at a spot on the circle so the edge crosses it.
    d = direction(theta_deg, phi_deg)
    d = normalize(d - (d @ normal) * normal)
    view = VirtualView.from_fov(d, 60.0, 224, 224, roll_rad=0.3)
    rendered = Renderer(cam).local_view(image, view)[..., 0].astype(np.float64) / 255.0
    src = exact_source_map(cam, view)  # the small camera's image circle is cut by its frame
    inside = ((view_cos_theta(view) > math.cos(cam.theta_max_rad) + 0.02)
              & (src[..., 0] > 2) & (src[..., 0] < cam.width - 3)
              & (src[..., 1] > 2) & (src[..., 1] < cam.height - 3))
    level = (rendered - DARK) / (LIGHT - DARK)
    # The line n·(U A⁻¹ ū) = 0 in view pixels: m0 (u - c) + m1 (v - c) + m2 f = 0.
    m = view.R_cam_view.T @ normal
    c = (224 - 1) / 2.0
    errors = []
    for v in range(10, 214):
        u_true = c - (m[1] * (v - c) + m[2] * view.focal_px) / m[0]
        if not 12 < u_true < 211:
            continue
        k = int(round(u_true))
        if not inside[v, k - 8:k + 9].all():  # near the black outside the valid field
            continue
        seg = level[v, k - 8:k + 9] - 0.5
        crossings = np.nonzero(np.sign(seg[:-1]) != np.sign(seg[1:]))[0]
        assert len(crossings) == 1
        i = crossings[0]
        u_found = k - 8 + i + seg[i] / (seg[i] - seg[i + 1])
        errors.append(u_found - u_true)
    assert len(errors) > 60
    assert np.abs(errors).max() < 0.1


@pytest.mark.parametrize("theta_deg, phi_deg", [(0, 0), (50, 30), (89, 200), (97, 120), (108, -40)])
def test_the_centre_pixel_looks_along_the_requested_direction(cam_small, theta_deg, phi_deg):
    d = direction(theta_deg, phi_deg)
    spot = 0.03  # a bright disc 1.7° in radius around d, nothing else
    image = render_fisheye(cam_small, lambda r: np.repeat(
        np.clip((spot - angle_between(r, d)) / 0.01, 0, 1)[:, None], 3, 1), supersample=3)
    view = VirtualView.from_fov(d, 40.0, 224, 224)
    assert np.allclose(view.rays_cam([[111.5, 111.5]])[0], d)
    out = Renderer(cam_small).local_view(image, view)[..., 0].astype(np.float64)
    v, u = np.mgrid[0:224, 0:224]
    centroid = np.array([(out * u).sum(), (out * v).sum()]) / out.sum()
    assert np.abs(centroid - 111.5).max() < 0.1


@pytest.mark.parametrize("camera", ["cam_paper", "cam_real", "cam_small"])
@pytest.mark.parametrize("focal_px", [120.0, 190.0, 300.0, 700.0])
def test_coarse_map_matches_the_exact_map(camera, focal_px, request):
    cam = request.getfixturevalue(camera)
    worst = 0.0
    for theta_deg in (0, 35, 70, 88, 96, 104, 109):
        view = VirtualView(direction(min(theta_deg, cam.max_fov_deg / 2), 37), focal_px)
        map_x, map_y = source_map(cam, view)
        coarse = np.stack((map_x, map_y), -1).astype(np.float64)
        exact = exact_source_map(cam, view)
        inside = (exact[..., 0] != OUTSIDE_PX) & (coarse[..., 0] != OUTSIDE_PX)
        # The valid-field mask is the same, up to pixels whose rays graze the rim.
        assert ((exact[..., 0] != OUTSIDE_PX) != (coarse[..., 0] != OUTSIDE_PX)).mean() < 1e-3
        if inside.any():
            worst = max(worst, np.abs(coarse - exact)[inside].max())
    assert worst < 0.05


def test_views_past_90_degrees_are_right_where_opencv_is_not(cam_paper):
    # In front, OpenCV's own rectification is our map: the conventions agree.
    ahead = VirtualView(direction(40, 20), 190.0)
    cv_x, cv_y = cv2.fisheye.initUndistortRectifyMap(cam_paper.K, cam_paper.D, ahead.R_cam_view.T,
                                                     ahead.K, (224, 224), cv2.CV_32FC1)
    assert np.abs(np.stack((cv_x, cv_y), -1) - exact_source_map(cam_paper, ahead)).max() < 0.01
    # Past 90° OpenCV folds the rays and samples the wrong side of the image.
    behind = VirtualView(direction(100, 20), 190.0)
    cv_x, cv_y = cv2.fisheye.initUndistortRectifyMap(cam_paper.K, cam_paper.D, behind.R_cam_view.T,
                                                     behind.K, (224, 224), cv2.CV_32FC1)
    exact = exact_source_map(cam_paper, behind)
    coarse = np.stack(source_map(cam_paper, behind), -1)
    assert np.abs(coarse - exact).max() < 0.05
    assert np.median(np.linalg.norm(np.stack((cv_x, cv_y), -1) - exact, axis=-1)) > 100
    # And the exact map really is the projection of each pixel's ray.
    inside = exact[..., 0] != OUTSIDE_PX
    assert 0.3 < inside.mean() < 1.0  # the view reaches over the rim of the 220° field
    rays, _ = cam_paper.unproject(exact[inside])
    assert angle_between(rays, behind.pixel_rays_cam()[inside]).max() < 1e-9


def test_local_token_rays_agree_with_the_global_view(cam_paper):
    renderer = Renderer(cam_paper)
    view = VirtualView.from_fov(direction(88, 150), 30.0)  # corners reach 109°
    rays, valid = renderer.local_token_rays(view)
    assert rays.shape == (256, 3) and valid.all()
    src, _ = cam_paper.project(rays)
    g = renderer.source_to_global_px(src)  # where the global view samples the same point
    global_rays, ok = cam_paper.unproject(renderer.global_to_source_px(g))
    assert ok.all() and angle_between(rays, global_rays).max() < 1e-9
    # The global view's pixel-to-source convention is cv2.resize's own.
    xs = np.tile(np.arange(cam_paper.width, dtype=np.float32), (cam_paper.height, 1))
    resized = cv2.resize(xs, (224, 224), interpolation=cv2.INTER_LINEAR)
    expected = renderer.global_to_source_px(np.stack(np.meshgrid(np.arange(224), np.arange(224)), -1))
    assert np.abs(resized - expected[..., 0])[:, 1:-1].max() < 1e-2


def test_global_token_rays(cam_paper):
    renderer = Renderer(cam_paper)
    rays, valid = renderer.global_token_rays_cam, renderer.global_token_valid
    assert rays.shape == (256, 3) and np.allclose(np.linalg.norm(rays, axis=1), 1)
    assert not valid[0] and not valid[-1]  # the corners of a square frame lie outside the circle
    centre = [7 * 16 + 7, 7 * 16 + 8, 8 * 16 + 7, 8 * 16 + 8]  # around the principal point
    assert valid[centre].all() and angle_between(normalize(rays[centre].sum(0)), [0, 0, 1]) < 1e-9
    # Tokens along the middle row sweep the field from one rim to the other, past 90°.
    theta = np.degrees(np.arctan2(np.hypot(rays[:, 0], rays[:, 1]), rays[:, 2]))
    assert theta[valid].max() > 100


def full_frame_camera() -> FisheyeCamera:
    """A 4:3 sensor that crops a 190° image circle at its top and bottom (a full-frame fisheye)."""
    return FisheyeCamera(width=640, height=480, K=[[186.0, 0.0, 322.6], [0.0, 187.2, 239.4], [0.0, 0.0, 1.0]],
                         D=[0.012, -0.004, 0.0008, -0.0001], max_fov_deg=190.0)


def test_a_non_square_frame_keeps_its_aspect_in_the_global_view():
    camera = full_frame_camera()
    renderer = Renderer(camera)
    layout = renderer.global_layout
    assert (layout.width_px, layout.height_px, layout.x0_px, layout.y0_px) == (224, 168, 0, 28)
    image = np.random.default_rng(0).integers(1, 255, (480, 640, 3), dtype=np.uint8)
    g = renderer.global_view(image)
    assert (g[:28] == 0).all() and (g[196:] == 0).all()  # the bars
    assert np.array_equal(g[28:196], cv2.resize(image, (224, 168), interpolation=cv2.INTER_LINEAR))
    xs = np.tile(np.arange(640, dtype=np.float32), (480, 1))  # the mapping is cv2.resize's inside the bars
    ys = np.tile(np.arange(480, dtype=np.float32)[:, None], (1, 640))
    grid = np.stack(np.meshgrid(np.arange(224), np.arange(28, 196)), -1)
    expected = renderer.global_to_source_px(grid)
    assert np.abs(cv2.resize(xs, (224, 168)) - expected[..., 0])[:, 1:-1].max() < 1e-2
    assert np.abs(cv2.resize(ys, (224, 168)) - expected[..., 1])[1:-1].max() < 1e-2
    src = np.array([[0.0, 0.0], [639.0, 479.0], [320.5, 100.25]])
    np.testing.assert_allclose(renderer.global_to_source_px(renderer.source_to_global_px(src)), src, atol=1e-9)
    # Tokens whose patch centre lies in a bar see nothing; the rest see the frame.
    rows = np.repeat(np.arange(16), 16) * 14 + 6.5
    assert not renderer.global_token_valid[rows < 27.5].any() and not renderer.global_token_valid[rows > 195.5].any()
    assert renderer.global_token_valid[(rows > 60) & (rows < 160)].mean() > 0.8
    stretched = Renderer(camera, RenderConfig(global_fit="stretch")).global_view(image)
    assert np.array_equal(stretched, cv2.resize(image, (224, 224), interpolation=cv2.INTER_LINEAR))


def test_local_tokens_off_the_sensor_are_not_valid():
    camera = full_frame_camera()
    assert not camera.field_inside_image() and paper_camera().field_inside_image()
    renderer = Renderer(camera)
    view = VirtualView.from_fov(direction(55, 90), 50.0)  # toward the cropped bottom of the circle
    rays, valid = renderer.local_token_rays(view)
    uv, in_field = camera.project(rays)
    assert in_field.all() and 0 < valid.sum() < len(valid)  # all inside 190°, some off the sensor
    assert np.array_equal(valid, camera.in_image(uv))
    image = np.full((480, 640, 3), 200, np.uint8)
    local = renderer.local_view(image, view)
    centres = np.round(np.array([[u, v] for v in np.arange(16) * 14 + 6.5 for u in np.arange(16) * 14 + 6.5])).astype(int)
    shade = local[centres[:, 1], centres[:, 0], 0]
    assert (shade[~valid] == 0).mean() > 0.9 and (shade[valid] == 200).mean() > 0.9  # edge tokens straddle it


def test_observation_layout(cam_small):
    image = np.random.default_rng(0).integers(0, 255, (600, 640, 3), dtype=np.uint8)
    views = [point_view([0.2, 0.1, 0.5], 50.0), front_camera_view()]
    obs = Renderer(cam_small).observe(image, views)
    assert obs.global_image.shape == (224, 224, 3)
    assert [im.shape for im in obs.local_images] == [(224, 224, 3)] * 2
    assert obs.token_rays_cam.shape == (3, 256, 3) and obs.token_valid.shape == (3, 256)
    # Token 0 of a local view is its top-left patch centre, (6.5, 6.5).
    assert np.allclose(obs.token_rays_cam[1, 0], views[0].rays_cam([[6.5, 6.5]])[0])


def test_views_rendered_together_are_the_views_rendered_alone(cam_paper):
    # A narrow view, a wide one that sets the shared knot grid, one near the rim, and one wide
    # enough for the exact map: together, each is within the coarse map's bound of its exact map,
    # and the rays and images equal those of the view rendered alone.
    views = [VirtualView.from_fov(direction(30, 10), 30.0), VirtualView.from_fov(direction(60, 200), 70.0),
             VirtualView.from_fov(direction(106, 45), 50.0), VirtualView.from_fov(direction(20, 90), 100.0)]
    renderer = Renderer(cam_paper)
    map_x, map_y = source_maps(cam_paper, views)
    assert map_x.shape == map_y.shape == (4, 224, 224) and map_x.flags.c_contiguous
    for k, view in enumerate(views):
        exact = exact_source_map(cam_paper, view)
        inside = (exact[..., 0] != OUTSIDE_PX) & (map_x[k] != OUTSIDE_PX)
        assert ((exact[..., 0] != OUTSIDE_PX) != (map_x[k] != OUTSIDE_PX)).mean() < 1e-3
        assert np.abs(np.stack((map_x[k], map_y[k]), -1) - exact)[inside].max() < 0.05
    assert (map_x[2] == OUTSIDE_PX).any() and (map_x[3] == exact_source_map(cam_paper, views[3])[..., 0].astype(np.float32)).all()
    noise = np.random.default_rng(1).normal(size=(cam_paper.height // 8, cam_paper.width // 8, 3))
    smooth = cv2.resize(cv2.GaussianBlur(noise, (0, 0), 2.0), (cam_paper.width, cam_paper.height))
    image = np.clip(128 + 600 * smooth, 0, 255).astype(np.uint8)  # a few grey levels per source pixel
    obs = renderer.observe(image, views)
    for k, view in enumerate(views):
        rays, valid = renderer.local_token_rays(view)
        assert np.allclose(obs.token_rays_cam[1 + k], rays, atol=1e-12) and np.array_equal(obs.token_valid[1 + k], valid)
        # Alone, a view may get fewer knots: the images differ by what the maps do, under 0.05 px.
        alone = renderer.local_view(image, view).astype(int)
        assert np.abs(obs.local_images[k].astype(int) - alone).max() <= 1
    with pytest.raises(ValueError, match="views of one size"):
        source_maps(cam_paper, [views[0], VirtualView.from_fov(direction(0, 0), 40.0, 112, 112)])


@pytest.mark.parametrize("camera_name", ["cam_paper", "cam_small"])
def test_fixed_point_maps_are_opencvs_conversion_of_the_float_maps(camera_name, request):
    """The colour path's maps, made straight from the knots, are what cv2.convertMaps makes of
    the float maps, bit for bit: the cubics, the rim test and the exact maps of wide views alike."""
    cam = request.getfixturevalue(camera_name)
    views = [VirtualView.from_fov(direction(30, 10), 30.0), VirtualView.from_fov(direction(60, 200), 70.0),
             VirtualView.from_fov(direction(106, 45), 50.0), VirtualView.from_fov(direction(20, 90), 100.0),
             VirtualView.from_fov(direction(0, 0), 40.0)]
    map_x, map_y = source_maps(cam, views)
    map_xy, map_frac = fixed_point_maps(cam, views)
    assert map_xy.shape == (5, 224, 224, 2) and map_xy.dtype == np.int16
    assert map_frac.shape == (5, 224, 224) and map_frac.dtype == np.uint16
    for k in range(len(views)):
        cv_xy, cv_frac = cv2.convertMaps(map_x[k], map_y[k], cv2.CV_16SC2)
        assert np.array_equal(map_xy[k], cv_xy) and np.array_equal(map_frac[k], cv_frac), k
    assert (map_xy[2] == OUTSIDE_PX).any() and (map_frac.max() > 1000)


def test_bad_images_and_views(cam_small):
    renderer = Renderer(cam_small)
    with pytest.raises(FvlaError, match="calibrated at 640x600"):
        renderer.global_view(np.zeros((778, 1032, 3), np.uint8))
    with pytest.raises(FvlaError, match="224x224"):
        renderer.observe(np.zeros((600, 640, 3), np.uint8), [VirtualView([0, 0, 1], 100.0, 100, 100)])
    with pytest.raises(FvlaError, match="direction"):
        VirtualView([0, 0, 0], 100.0)
    with pytest.raises(FvlaError, match="field of view"):
        VirtualView.from_fov([0, 0, 1], 180.0)


def test_random_views_cover_the_valid_field(cam_paper):
    rng = np.random.default_rng(3)
    dirs = np.array([random_view(cam_paper, rng, 50.0).direction_cam for _ in range(4000)])
    theta = np.arctan2(np.hypot(dirs[:, 0], dirs[:, 1]), dirs[:, 2])
    assert theta.max() <= cam_paper.theta_max_rad and theta.max() > math.radians(105)
    # Uniform by solid angle: cos θ is uniform on [cos θmax, 1].
    cos_median = np.median(np.cos(theta))
    assert abs(cos_median - (1 + math.cos(cam_paper.theta_max_rad)) / 2) < 0.05


@pytest.mark.parametrize("global_filter,channels", [("bilinear", 3), ("area", 3), ("bilinear", 1)])
def test_torch_path_matches_the_cpu_path(cam_small, global_filter, channels):
    scene = great_circle_shader(normalize(np.array([[1.0, 0.3, 0.2], [0.1, 1.0, -0.4], [0.3, -0.2, 1.0]])),
                                edge_width_rad=3.0 / 175.0)
    frames = np.stack([render_fisheye(cam_small, scene),
                       np.random.default_rng(1).integers(0, 256, (600, 640, 3), dtype=np.uint8)])
    if channels == 1:  # grey frames take the CPU path's other sampler (float maps)
        frames = np.ascontiguousarray(frames[..., 1])
    config = RenderConfig(global_filter=global_filter)
    cpu = Renderer(cam_small, config)
    views = [[VirtualView.from_fov(direction(30, 10), 55.0), VirtualView.from_fov(direction(100, 200), 70.0)],
             [front_camera_view(), VirtualView.from_fov(direction(60, -70), 40.0)]]
    batched = BatchedRenderer(cam_small, config, device="cpu")
    local = batched.local_views(torch.from_numpy(frames), views).numpy()
    glob = batched.global_views(frames).numpy()
    for b in range(2):
        cpu_global = cpu.global_view(frames[b])
        assert np.abs(glob[b].reshape(cpu_global.shape).astype(int) - cpu_global.astype(int)).max() <= 1
        cpu_local = cpu.local_views(frames[b], views[b])  # a frame's views together, as both paths make them
        for k in range(2):
            diff = np.abs(local[b, k].reshape(cpu_local[k].shape).astype(int) - cpu_local[k].astype(int))
            assert diff.max() <= 1, (b, k, diff.max())


def test_grey_views_are_sampled_where_the_map_says(cam_small):
    """A grey frame's local view is the bilinear interpolation at the map's own positions
    (where this OpenCV samples float maps exactly), within rounding: no 1/32 px grid, whose
    error on a frame of random pixels reaches several grey levels."""
    if remap_grid_steps(1):
        pytest.skip("this OpenCV samples float maps on a 1/32 px grid")
    frame = np.random.default_rng(2).integers(0, 256, (600, 640), dtype=np.uint8)
    view = VirtualView.from_fov(direction(40, 30), 60.0)
    map_x, map_y = source_map(cam_small, view)
    x0, y0 = np.floor(map_x).astype(int), np.floor(map_y).astype(int)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 < 639) & (y0 < 599)
    fx, fy, x0, y0 = map_x[inside] - x0[inside], map_y[inside] - y0[inside], x0[inside], y0[inside]
    g = frame.astype(float)
    exact = (g[y0, x0] * (1 - fx) * (1 - fy) + g[y0, x0 + 1] * fx * (1 - fy)
             + g[y0 + 1, x0] * (1 - fx) * fy + g[y0 + 1, x0 + 1] * fx * fy)
    grey = Renderer(cam_small).local_view(frame, view)[inside].astype(float)
    assert inside.mean() > 0.9 and np.abs(grey - exact).max() <= 0.51
    colour = Renderer(cam_small).local_view(np.repeat(frame[..., None], 3, axis=2), view)[inside][:, 0]
    assert np.abs(colour - exact).max() > 2  # the colour path's fixed-point maps: on the 1/32 px grid


def _worst_line_residual_px(corners: np.ndarray, rows: int, cols: int) -> float:
    """RMS distance of a board's corners from the best line through each row and column."""
    grid = corners.reshape(rows, cols, 2).astype(np.float64)
    worst = 0.0
    for line in list(grid) + list(grid.transpose(1, 0, 2)):
        centred = line - line.mean(axis=0)
        worst = max(worst, np.linalg.svd(centred, compute_uv=False)[-1] / math.sqrt(len(line)))
    return worst


@pytest.mark.skipif(not FISHEYE1.exists(), reason="shared/data is not beside this checkout")
def test_real_checkerboard_is_straight_in_a_rendered_view(cam_real):
    """A view rendered from a real fisheye photograph is a perspective image: the board's
    corners along each row and column lie on straight lines (in the raw image they bend)."""
    image = cv2.imread(str(FISHEYE1 / "Fisheye1_6.jpg"))
    flags = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    found, raw = cv2.findChessboardCornersSB(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), (8, 6), flags=flags)
    assert found and _worst_line_residual_px(raw, 6, 8) > 3.0
    # Look at the board's middle with a view wide enough to hold it, at the source's scale.
    centre_ray, _ = cam_real.unproject(raw.reshape(-1, 2).mean(axis=0))
    view = VirtualView.from_fov(centre_ray, 110.0, 900, 900)
    renderer = Renderer(cam_real, RenderConfig(view_size_px=900, patch_px=20))
    grey = cv2.cvtColor(renderer.local_view(image, view), cv2.COLOR_BGR2GRAY)
    found, corners = cv2.findChessboardCornersSB(grey, (8, 6), flags=flags)
    assert found
    # Fisheye1's OpenCV calibration reprojects with 0.39 px RMS in the source image.
    assert _worst_line_residual_px(corners, 6, 8) < 0.4


def test_the_render_bench_line_holds_its_own_ratios(cam_small):
    """A few repeats of ``fvla-render bench``: each ratio is what the line's own timings give,
    the baseline is the faster of OpenCV's two map types, and the map stays within its error
    target."""
    from fvla.render.bench import run_bench

    image = np.random.default_rng(0).integers(0, 256, (cam_small.height, cam_small.width, 3), dtype=np.uint8)
    r = run_bench(cam_small, image, repeats=5)
    assert r["speedup_vs_opencv"] == pytest.approx(r["opencv_baseline_ms"] / r["local_view_ms"], abs=0.011)
    assert r["opencv_baseline_ms"] == min(r["opencv_fixed_maps_ms"], r["opencv_float_maps_ms"])
    fastest = r["fastest_ms"]
    assert r["speedup_vs_opencv_fastest"] == pytest.approx(
        min(fastest["baseline_fixed"], fastest["baseline_float"]) / fastest["local"], abs=0.011)
    assert r["map_error_px_max"] < r["targets"]["map_error_px_max"]
