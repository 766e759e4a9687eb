"""The synthetic world's pieces against geometry: tags, grippers, targets, rotations, motion."""

from __future__ import annotations

import json
import warnings

import cv2
import numpy as np
import pytest

from conftest import small_camera
from fvla.calibrate import se3
from fvla.calibrate.gripper import box_tag_layout, load_gripper
from fvla.calibrate.target import AprilGrid, Checkerboard, load_target
from fvla.collect.motion import MIN_JERK_PEAK, HandPlan, Waypoint, min_jerk
from fvla.collect.primitives import Capsule, Plane, Quad
from fvla.calibrate.tags import tag_cells
from fvla.collect.world import World
from fvla.errors import FvlaError
from fvla.tracking.apriltag import TagDetector


def test_quaternions_and_rotation_vectors_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(200):
        w = rng.normal(size=3)
        w *= rng.uniform(0, np.pi - 1e-6) / np.linalg.norm(w)
        R = se3.rotation_from_rotvec(w)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.allclose(se3.rotvec_from_rotation(R), w, atol=1e-9)
        T = se3.transform(R, rng.normal(size=3))
        assert np.allclose(se3.matrix_from_pose7(se3.pose7_from_matrix(T)), T, atol=1e-12)
        assert np.allclose(se3.invert(T) @ T, np.eye(4), atol=1e-12)


def test_a_stack_of_rotations_gives_the_rotation_vectors_of_its_matrices_one_by_one():
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(400, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    # the whole range, with the identity and the neighbourhood of π where the direct formula fails
    angles = np.concatenate((rng.uniform(0, np.pi, 300), [0, 1e-12, 1e-7, 1e-3, np.pi - 1e-2, np.pi - 1e-4],
                             np.pi - rng.uniform(0, 1e-6, 90), [np.pi] * 4))
    w = axes * angles[:, None]
    R = np.stack([se3.rotation_from_rotvec(v) for v in w])
    batched = se3.rotvec_from_rotation(R)
    one_by_one = np.stack([se3.rotvec_from_rotation(m) for m in R])
    assert batched.shape == (400, 3)
    assert np.abs(batched - one_by_one).max() < 1e-12
    # each vector is its matrix's (at π, w and −w are the same rotation)
    back = np.stack([se3.rotation_from_rotvec(v) for v in batched])
    assert np.abs(back - R).max() < 1e-12
    assert np.allclose(np.linalg.norm(batched, axis=1), angles, atol=1e-9)


def test_tag_drawn_upright_decodes_with_pupils_corner_order():
    """A tag painted from tag_cells decodes to its id, and pupil's first corner is the
    bottom-left one of the upright tag (the tag frame of DESIGN.md)."""
    px = 12
    cells = tag_cells("tag36h11", 17)
    assert cells.shape == (10, 10) and cells[0].all() and not cells[1, 1:-1].any()
    image = np.kron(cells * 255, np.ones((px, px))).astype(np.uint8)
    image = cv2.copyMakeBorder(image, 20, 20, 20, 20, cv2.BORDER_CONSTANT, value=255)
    found = TagDetector().detect(image)
    assert [d.tag_id for d in found] == [17]
    lo, hi = 20 + px - 0.5, 20 + 9 * px - 0.5  # outer edges of the black square
    expected = np.array([[lo, hi], [hi, hi], [hi, lo], [lo, lo]])
    assert np.abs(found[0].corners_px - expected).max() < 0.6


def test_unknown_tag_family_is_a_clear_error():
    with pytest.raises(FvlaError, match="tag family 'tag99h1'"):
        tag_cells("tag99h1", 0)


def test_nominal_layout_puts_six_outward_tags_on_the_body():
    g = box_tag_layout("left", 0)
    assert g.tag_ids == tuple(range(6))
    for T in g.T_gripper_tag:
        R = T[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1)
        centre = np.array([0, 0, -(g.jaw.finger_length_m + 0.035)])
        outward = T[:3, 3] - centre
        assert outward @ R[:, 2] < 0  # the tag's z points into the body
    corners = np.concatenate(list(g.tag_corners_gripper().values()))
    assert corners[:, 2].max() < -g.jaw.finger_length_m + 1e-9  # all behind the fingers


def test_gripper_json_round_trip_and_errors(tmp_path):
    g = box_tag_layout("right", 6, tag_size_m=0.025)
    g.save(tmp_path / "g.json")
    back = load_gripper(tmp_path / "g.json")
    assert back.tag_ids == g.tag_ids and back.tag_size_m == 0.025 and back.jaw == g.jaw
    for a, b in zip(g.T_gripper_tag, back.T_gripper_tag):
        assert np.allclose(a, b, atol=1e-8)
    data = json.loads((tmp_path / "g.json").read_text())
    data["tags"][1]["id"] = data["tags"][0]["id"]
    (tmp_path / "dup.json").write_text(json.dumps(data))
    with pytest.raises(FvlaError, match="lists a tag id twice"):
        load_gripper(tmp_path / "dup.json")
    (tmp_path / "bad.json").write_text('{"name": "x", "tags": [{"id": 1}]}')
    with pytest.raises(FvlaError, match="not a valid gripper.json"):
        load_gripper(tmp_path / "bad.json")


def test_target_geometry_follows_design(tmp_path):
    grid = AprilGrid(rows=3, cols=4, tag_size_m=0.04, tag_spacing=0.25, first_id=10)
    corners = grid.tag_corners_target()
    assert sorted(corners) == list(range(10, 22))
    # tag first_id's top-left corner (pupil's 4th) is the target frame's origin
    assert np.allclose(corners[10][3], [0, 0, 0])
    assert np.allclose(corners[10 + 1 * 4 + 2][3], [2 * 0.05, 1 * 0.05, 0])
    board = Checkerboard(rows=6, cols=8, square_m=0.0325)
    pts = board.corners_target()
    assert pts.shape == (48, 3) and np.allclose(pts[0], [0.0325, 0.0325, 0])
    (tmp_path / "t.json").write_text('{"type": "hexagons"}')
    with pytest.raises(FvlaError, match="unknown target type"):
        load_target(tmp_path / "t.json")


def test_minimum_jerk_plan_reaches_its_peak_speed():
    assert np.isclose(min_jerk(np.array(0.5)), 0.5) and min_jerk(np.array(1.0)) == 1.0
    R = np.eye(3)
    a = Waypoint(np.zeros(3), R, 1.0)
    b = Waypoint(np.array([0.3, 0.0, 0.0]), R, 0.0, dwell_s=0.2)
    plan = HandPlan([a, b], [0.4], up_cam=np.array([0.0, 0.0, -1.0]))
    (seg,) = plan.segments
    assert np.isclose(seg.t1_s - seg.t0_s, MIN_JERK_PEAK * 0.3 / 0.4)
    t = np.linspace(0, plan.end_s, 2001)
    p = np.array([plan.pose(x)[:3, 3] for x in t])
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(t)
    assert np.allclose(p[-1], b.p_cam) and 0.4 * 0.999 <= speed.max() <= 0.4 * 1.3  # the arc adds a little
    assert plan.is_open(0.0) and not plan.is_open(plan.end_s)


def test_world_casts_rays_through_the_fisheye_model():
    """A small bright quad lands where the camera model projects its centre, past 90° too,
    and a capsule in front of it hides it (depth order)."""
    cam = small_camera()
    world = World(cam, [Plane([0, 0, 1], 2.0, lambda p: np.full((len(p), 3), 0.2, np.float32))])
    for theta_deg in (0.0, 60.0, 100.0):
        th = np.radians(theta_deg)
        d = np.array([np.sin(th), 0.0, np.cos(th)])
        T = se3.transform(se3.rotation_between([0, 0, 1.0], d), 0.5 * d)
        quad = Quad(T, 0.01, 0.01, np.ones((2, 2), np.float32))
        img = world.render([[quad]]).astype(float)[..., 0]
        bright = img > 100  # the plane is 49, the lit quad 160-245
        ys, xs = np.nonzero(bright)
        u, v = cam.project(0.5 * d[None])[0][0]
        assert bright.sum() > 4 and abs(xs.mean() - u) < 1.0 and abs(ys.mean() - v) < 1.0
        blocker = Capsule(0.3 * d - [0, 0.1, 0], 0.3 * d + [0, 0.1, 0], 0.03, (0.0, 0.0, 1.0))
        hidden = world.render([[quad, blocker]]).astype(float)[..., 0]
        assert (hidden > 100).sum() == 0


@pytest.mark.parametrize("instants", [4, 9, 16])
def test_motion_blur_averages_every_instant_even_past_the_sub_pixel_samples(instants):
    """An edge pixel's sub-pixel rays are shared out among the instants; with more instants
    than rays each instant takes one in turn. A quad swept across its own width leaves a smear
    whose total brightness is the still quad's (no pixel left unrendered)."""
    cam = small_camera()
    world = World(cam, [Plane([0, 0, 1], 2.0, lambda p: np.full((len(p), 3), 0.2, np.float32))], supersample=3)
    background = world.render([[]]).astype(float)[..., 0]

    def quad_at(x: float) -> Quad:
        return Quad(se3.transform(np.eye(3), [x, 0.0, 0.5]), 0.01, 0.01, np.ones((2, 2), np.float32))

    still = world.render([[quad_at(0.0)]]).astype(float)[..., 0] - background
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a NaN from an instant without rays would warn
        smear = world.render([[quad_at(x)] for x in np.linspace(-0.01, 0.01, instants)]).astype(float)[..., 0]
    smear -= background
    assert smear.sum() == pytest.approx(still.sum(), rel=0.03)
    assert (smear > 1).sum() > (still > 1).sum()  # spread wider than the still quad
