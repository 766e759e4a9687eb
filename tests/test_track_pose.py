"""Per-frame gripper poses from tag corners: bearing-vector PnP past 90°, the planar flip settled
by the prediction, a wrong tag dropped, and the search tiles covering the whole image circle."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fvla.calibrate import se3
from fvla.calibrate.camera import paper_camera, project_jacobian, project_kannala_brandt
from fvla.calibrate.gripper import box_tag_layout as nominal_gripper
from fvla.errors import FvlaError
from fvla.tracking.config import DetectConfig
from fvla.calibrate.pnp import pnp_on_rays
from fvla.tracking.pose import fit_gripper_pose, refine_pose
from fvla.tracking.tracker import check_disjoint
from fvla.tracking.views import facing_tags, gripper_view, predict_pose, search_tiles

CONFIG = DetectConfig()


def looking_at_camera(position: np.ndarray, roll_deg: float = 20.0, tilt_deg: float = 25.0,
                      turn_deg: float = 0.0) -> np.ndarray:
    """T_cam_gripper at ``position`` with the gripper's back (its -z) turned toward the lens and
    then tilted (about its x: its +y face comes into view) and turned (about its y: a side face)."""
    back = se3.normalize(-position)
    R = se3.rotation_between([0.0, 0.0, -1.0], back)
    R = R @ se3.rotation_from_rotvec(np.radians([tilt_deg, turn_deg, roll_deg]))
    return se3.transform(R, position)


def observed_corners(camera, gripper, T, rng, noise_px=0.1, only=None):
    corners = {}
    for tag_id in facing_tags(gripper, T, camera):
        if only is not None and tag_id not in only:
            continue
        p = gripper.tag_corners_gripper()[tag_id] @ T[:3, :3].T + T[:3, 3]
        uv, valid = camera.project(p)
        assert valid.all()
        corners[tag_id] = uv + rng.normal(0.0, noise_px, uv.shape)
    return corners


def errors(T_est, T_true):
    d = T_true[:3, :3].T @ T_est[:3, :3]
    return (np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) * 1000,
            np.degrees(np.linalg.norm(se3.rotvec_from_rotation(d))))


def direction(theta_deg: float, phi_deg: float) -> np.ndarray:
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def test_projection_jacobian_matches_differences():
    cam = paper_camera()
    rng = np.random.default_rng(0)
    p = rng.normal(size=(40, 3))
    p[:, 2] = rng.uniform(-0.4, 1.0, 40)  # past 90° too
    uv, J = project_jacobian(cam.K, cam.D, p)
    eps = 1e-6
    numeric = np.stack([(project_kannala_brandt(cam.K, cam.D, p + eps * e)[0] -
                         project_kannala_brandt(cam.K, cam.D, p - eps * e)[0]) / (2 * eps) for e in np.eye(3)], -1)
    np.testing.assert_allclose(uv, project_kannala_brandt(cam.K, cam.D, p)[0], atol=1e-9)
    np.testing.assert_allclose(J, numeric, rtol=1e-5, atol=1e-3)
    K = np.array(cam.K, dtype=np.float64)
    K[0, 1] = 0.8  # a skewed sensor: the x row mixes in the y derivative
    uv, J = project_jacobian(K, cam.D, p)
    numeric = np.stack([(project_kannala_brandt(K, cam.D, p + eps * e)[0] -
                         project_kannala_brandt(K, cam.D, p - eps * e)[0]) / (2 * eps) for e in np.eye(3)], -1)
    np.testing.assert_allclose(J, numeric, rtol=1e-5, atol=1e-3)


@pytest.mark.parametrize("theta_deg", [20.0, 100.0])
def test_refinement_reaches_the_exact_pose_from_a_rough_start(theta_deg):
    # It stops once a step would move no corner (1e-6 rad, 1 µm): the pose must then lie within
    # that of the exact one, from a start 15 mm and 4° away.
    cam = paper_camera()
    gripper = nominal_gripper("left", 0)
    T = looking_at_camera(0.5 * direction(theta_deg, 60.0), turn_deg=25.0)
    ids = facing_tags(gripper, T, cam)
    points = np.concatenate([gripper.tag_corners_gripper()[i] for i in ids])
    uv, _ = cam.project(points @ T[:3, :3].T + T[:3, 3])
    start = se3.transform(se3.rotation_from_rotvec(np.radians([2.0, -1.5, 3.0])), [0.008, -0.005, 0.012]) @ T
    fitted = refine_pose(cam, start, points, uv, CONFIG.huber_px, CONFIG.refine_iterations)
    mm, deg = errors(fitted, T)
    assert mm < 2e-3 and deg < 2e-4, (mm, deg)


@pytest.mark.parametrize("theta_deg", [0.0, 45.0, 85.0, 100.0, 104.0])
def test_pose_from_all_tags_is_accurate_at_any_angle_including_past_90_degrees(theta_deg):
    cam = paper_camera()
    gripper = nominal_gripper("left", 0)
    rng = np.random.default_rng(1)
    T = looking_at_camera(0.55 * direction(theta_deg, 30.0), turn_deg=30.0)
    corners = observed_corners(cam, gripper, T, rng)
    assert len(corners) >= 2
    fit = fit_gripper_pose(cam, gripper, corners, None, CONFIG)
    mm, deg = errors(fit.T_cam_gripper, T)
    assert mm < 1.5 and deg < 0.5, (theta_deg, mm, deg)
    assert fit.rejected_ids == () and fit.reproj_px < 0.3


def test_undistorting_to_a_pinhole_cannot_see_past_90_degrees():
    """Why PnP runs on rays: OpenCV's undistortion folds a ray 100° off-axis back in front."""
    import cv2
    cam = paper_camera()
    ray = direction(100.0, 0.0)
    uv, _ = cam.project(ray[None])
    xy = cv2.fisheye.undistortPoints(uv.reshape(1, 1, 2), np.asarray(cam.K), np.asarray(cam.D)).ravel()
    folded = se3.normalize(np.array([xy[0], xy[1], 1.0]))
    assert np.degrees(se3.angle_between(folded, ray)) > 10.0


def test_single_tag_flip_is_settled_by_the_prediction():
    """A small tag's two IPPE solutions fit its corners almost equally: alone, the smaller
    error often picks the flipped one; the previous pose picks the right one far more often."""
    cam = paper_camera()
    gripper = nominal_gripper("left", 0)
    rng = np.random.default_rng(2)
    flipped_without, flipped_with = 0, 0
    for k in range(60):
        T = looking_at_camera(0.7 * direction(rng.uniform(0, 80), rng.uniform(0, 360)),
                              roll_deg=rng.uniform(-40, 40), tilt_deg=rng.uniform(0, 15))
        tag = facing_tags(gripper, T, cam)[0]
        corners = observed_corners(cam, gripper, T, rng, noise_px=0.25, only={tag})
        prior = se3.transform(se3.rotation_from_rotvec(np.radians(rng.normal(0, 2, 3))) @ T[:3, :3],
                              T[:3, 3] + rng.normal(0, 0.005, 3))
        plain = fit_gripper_pose(cam, gripper, corners, None, CONFIG)
        guided = fit_gripper_pose(cam, gripper, corners, prior, CONFIG)
        flipped_without += errors(plain.T_cam_gripper, T)[1] > 10.0
        flipped_with += errors(guided.T_cam_gripper, T)[1] > 10.0
    assert flipped_without >= 10  # the ambiguity is real at this size (23 px) and noise
    assert flipped_with <= flipped_without / 2


def test_an_older_pose_settles_a_flip_only_when_one_lies_within_the_turn_since():
    """A gripper lost for half a second and seen again by one tag: it can have turned 15° (30°/s)
    since its last pose. The flip is settled, and never wrongly, where the two planar solutions
    lie over three times that apart; a last pose halfway between them settles nothing."""
    cam = paper_camera()
    gripper = nominal_gripper("left", 0)
    obj = gripper.tag_corners_gripper()
    rng = np.random.default_rng(4)
    bound = np.radians(15.0)
    far = settled_far = wrong = ambiguous = halfway_settled = 0
    for k in range(80):
        T = looking_at_camera(0.7 * direction(rng.uniform(0, 80), rng.uniform(0, 360)),
                              roll_deg=rng.uniform(-40, 40), tilt_deg=rng.uniform(0, 50))
        tag = facing_tags(gripper, T, cam)[0]
        corners = observed_corners(cam, gripper, T, rng, noise_px=0.25, only={tag})
        if fit_gripper_pose(cam, gripper, corners, None, CONFIG).ambiguity != "unresolved":
            continue
        ambiguous += 1
        flip = max(pnp_on_rays(cam.unproject(corners[tag])[0], obj[tag]), key=lambda P: errors(P, T)[1])
        turned = se3.rotation_from_rotvec(se3.normalize(rng.normal(size=3)) * rng.uniform(0.3, 0.95) * bound)
        old = se3.transform(turned @ T[:3, :3], T[:3, 3] + rng.normal(0, 0.02, 3))
        fit = fit_gripper_pose(cam, gripper, corners, old, CONFIG, prior_turn_rad=bound)
        wrong += fit.ambiguity == "resolved" and errors(fit.T_cam_gripper, T)[1] > errors(fit.T_cam_gripper, flip)[1]
        if np.radians(errors(flip, T)[1]) > 3.2 * bound:
            far += 1
            settled_far += fit.ambiguity == "resolved"
        half = T[:3, :3] @ se3.rotation_from_rotvec(se3.rotvec_from_rotation(T[:3, :3].T @ flip[:3, :3]) / 2)
        middle = fit_gripper_pose(cam, gripper, corners, se3.transform(half, T[:3, 3]), CONFIG, prior_turn_rad=bound)
        halfway_settled += middle.ambiguity == "resolved"
    assert ambiguous >= 10 and far >= 5, (ambiguous, far)
    assert wrong == 0 and settled_far == far
    assert halfway_settled <= 0.1 * ambiguous


def test_a_prediction_every_tag_agrees_with_is_refined_alone_to_the_full_fits_pose():
    """A recent prediction that explains every tag is refined without PnP, to the pose the full
    candidate search finds; one that a tag contradicts goes through the search."""
    cam = paper_camera()
    gripper = nominal_gripper("left", 0)
    rng = np.random.default_rng(6)
    for k in range(20):
        T = looking_at_camera(0.6 * direction(rng.uniform(0, 100), rng.uniform(0, 360)),
                              roll_deg=rng.uniform(-40, 40), tilt_deg=rng.uniform(0, 50))
        corners = observed_corners(cam, gripper, T, rng, noise_px=0.2)
        near = se3.transform(se3.rotation_from_rotvec(np.radians(rng.normal(0, 0.15, 3))) @ T[:3, :3],
                             T[:3, 3] + rng.normal(0, 0.0005, 3))
        fast = fit_gripper_pose(cam, gripper, corners, near, CONFIG)
        full = fit_gripper_pose(cam, gripper, corners, near, CONFIG, prior_turn_rad=np.radians(5.0))
        assert fast.ambiguity == "predicted" and full.ambiguity != "predicted"
        assert fast.tag_ids == full.tag_ids
        assert errors(fast.T_cam_gripper, full.T_cam_gripper)[0] < 0.1  # mm: where LM stops
        assert abs(fast.reproj_px - full.reproj_px) < 1e-3
        far = se3.transform(T[:3, :3], T[:3, 3] + [0.03, 0.0, 0.0])  # 3 cm off: no tag agrees
        assert fit_gripper_pose(cam, gripper, corners, far, CONFIG).ambiguity != "predicted"


def test_a_tag_inconsistent_with_the_body_is_dropped():
    cam = paper_camera()
    gripper = nominal_gripper("left", 0)
    rng = np.random.default_rng(3)
    T = looking_at_camera(0.5 * direction(40.0, 200.0), turn_deg=35.0)
    corners = observed_corners(cam, gripper, T, rng)
    assert len(corners) >= 3
    bad = sorted(corners)[0]
    corners[bad] = corners[bad] + [9.0, -6.0]  # a misread or misplaced tag
    fit = fit_gripper_pose(cam, gripper, corners, None, CONFIG)
    assert fit.rejected_ids == (bad,)
    mm, deg = errors(fit.T_cam_gripper, T)
    assert mm < 1.5 and deg < 0.5


def test_pnp_on_rays_returns_both_planar_solutions():
    gripper = nominal_gripper("left", 0)
    cam = paper_camera()
    T = looking_at_camera(np.array([0.1, 0.0, 0.6]))
    tag = facing_tags(gripper, T, cam)[0]
    p = gripper.tag_corners_gripper()[tag]
    rays = se3.normalize(p @ T[:3, :3].T + T[:3, 3])
    solutions = pnp_on_rays(rays, p)
    assert len(solutions) == 2
    assert min(errors(S, T)[0] for S in solutions) < 1e-3


def test_prediction_extrapolates_constant_velocity_and_caps_it():
    T0 = looking_at_camera(np.array([0.0, 0.0, 0.5]))
    step = se3.transform(se3.rotation_from_rotvec([0.0, 0.02, 0.0]), [0.01, 0.0, 0.0])
    T1 = step @ T0
    dt = 33_000_000
    T2 = predict_pose([(0, T0), (dt, T1)], 2 * dt, 0.25)
    np.testing.assert_allclose(T2[:3, 3], T1[:3, 3] + (T1[:3, 3] - T0[:3, 3]), atol=1e-9)
    far = predict_pose([(0, T0), (dt, T1)], dt + 10 * 10**9, 0.25)  # 10 s later: capped at 0.25 s
    per_frame = np.linalg.norm(T1[:3, 3] - T0[:3, 3])
    assert np.isclose(np.linalg.norm(far[:3, 3] - T1[:3, 3]), per_frame * 0.25 / 0.033)


def test_gripper_view_holds_the_tags_and_magnifies_small_ones():
    cam = paper_camera()
    gripper = nominal_gripper("left", 0)
    for theta in (10.0, 100.0):
        T = looking_at_camera(0.8 * direction(theta, 60.0))
        view = gripper_view(cam, gripper, T, CONFIG)
        for tag_id in facing_tags(gripper, T, cam):
            p = gripper.tag_corners_gripper()[tag_id] @ T[:3, :3].T + T[:3, 3]
            uv, ok = view.project_to_view(p)
            assert ok.all() and (uv >= 0).all() and (uv <= view.width_px - 1).all()
            edge = np.linalg.norm(uv - np.roll(uv, 1, axis=0), axis=1).mean()
            assert edge > 0.8 * CONFIG.target_tag_px or view.width_px >= CONFIG.track_max_px
    behind = looking_at_camera(np.array([0.0, 0.0, -0.5]))  # behind the lens: nothing to look at
    assert gripper_view(cam, gripper, behind, CONFIG) is None


def test_search_tiles_cover_the_image_circle_with_overlap():
    cam = paper_camera()
    tiles = search_tiles(cam, 512, 80)
    rng = np.random.default_rng(4)
    rays = se3.normalize(rng.normal(size=(4000, 3)))
    rays = rays[se3.angle_from_axis(rays) <= cam.theta_max_rad]
    uv, _ = cam.project(rays)
    half = 39.0  # a tag up to 78 px wide centred anywhere lies whole inside some tile
    inside = np.zeros(len(uv), bool)
    for t in tiles:
        inside |= ((uv[:, 0] - half >= t.x0) & (uv[:, 0] + half <= t.x1 - 1) &
                   (uv[:, 1] - half >= t.y0) & (uv[:, 1] + half <= t.y1 - 1))
    edge = (uv[:, 0] < half) | (uv[:, 1] < half) | (uv[:, 0] > cam.width - 1 - half) | (uv[:, 1] > cam.height - 1 - half)
    assert inside[~edge].all()
    assert sum((t.x1 - t.x0) * (t.y1 - t.y0) for t in tiles) < 1.4 * cam.width * cam.height


def test_grippers_sharing_a_tag_id_are_refused():
    a, b = nominal_gripper("left", 0), nominal_gripper("right", 3)  # ids 0-5 and 3-8
    with pytest.raises(FvlaError, match="tag id 3 is on both"):
        check_disjoint([a, b])


def test_blurred_corners_weighted_along_their_motion_give_the_depth_back():
    # Motion blur smears tags along their motion, and the detected quads shrink along it (the
    # bench measures 0.1-0.3 px at 6-16 px a frame): the pose then lies too far along the ray.
    cam, gripper = paper_camera(), nominal_gripper("g", 0, 0.026)
    T = looking_at_camera(np.array([0.15, -0.1, 0.8]), turn_deg=30.0)
    rng = np.random.default_rng(3)
    exact = observed_corners(cam, gripper, T, rng, noise_px=0.0)
    motion_dir = se3.normalize(np.array([1.0, 0.3, 0.0]))[:2]
    blurred, motion = {}, {}
    for tag_id, uv in exact.items():
        inward = (uv.mean(axis=0) - uv) @ motion_dir
        blurred[tag_id] = uv + 0.3 * np.sign(inward)[:, None] * motion_dir + rng.normal(0.0, 0.03, uv.shape)
        motion[tag_id] = np.tile(12.0 * motion_dir, (4, 1))
    los = T[:3, 3] / np.linalg.norm(T[:3, 3])

    def depth_error_mm(config, motion_px):
        fit = fit_gripper_pose(cam, gripper, blurred, T, config, motion_px=motion_px)
        return abs((fit.T_cam_gripper[:3, 3] - T[:3, 3]) @ los) * 1000

    plain = depth_error_mm(CONFIG, None)
    weighted = depth_error_mm(CONFIG, motion)
    assert plain > 1.0  # the shrunk quads push the pose away
    assert weighted < 0.6 * plain
    # Off (blur_ref_px = 0), or without motion, the fit is the plain one.
    assert depth_error_mm(replace(CONFIG, blur_ref_px=0.0), motion) == pytest.approx(plain)
    assert depth_error_mm(CONFIG, {i: np.zeros((4, 2)) for i in motion}) == pytest.approx(plain)
