"""What the camera can see of a gripper's fingers: the body's box in gripper.json (declared, or
the box its tags span), the slab test against ray casting, the share of the fingers in sight
from in front and from behind, and the jaw view's mask against the synthetic world's shapes."""

from __future__ import annotations

from dataclasses import replace

import json

import numpy as np
import pytest

from conftest import looking_at
from fvla.calibrate import se3
from fvla.calibrate.camera import paper_camera
from fvla.calibrate.gripper import BodyBounds, BoxBody, Gripper, Jaw, box_tag_layout, load_gripper
from fvla.collect.actors import HandheldGripper
from fvla.collect.synth import scaled_camera
from fvla.errors import FvlaError
from fvla.render.views import pixel_grid
from fvla.tracking.jaw import JawViewConfig, jaw_view
from fvla.tracking.sight import (JawRays, box_entry, finger_boxes_gripper, finger_points_gripper, finger_sight,
                                 jaw_can_show)

CAM = scaled_camera(paper_camera(), 0.4)
LEFT = box_tag_layout("left", 0)
WIDE = box_tag_layout("wide", 0, jaw=Jaw(open_width_m=0.13, closed_width_m=0.02, finger_length_m=0.10))


def test_the_body_box_round_trips_and_old_files_fall_back_to_the_tags_box(tmp_path):
    assert LEFT.body is not None  # the layout knows its box
    np.testing.assert_allclose(LEFT.body.hi_gripper, [0.05, 0.03, -0.085])
    LEFT.save(tmp_path / "g.json")
    back = load_gripper(tmp_path / "g.json")
    np.testing.assert_allclose(back.body.lo_gripper, LEFT.body.lo_gripper)
    data = json.loads((tmp_path / "g.json").read_text())
    del data["body"]
    (tmp_path / "old.json").write_text(json.dumps(data))
    old = load_gripper(tmp_path / "old.json")
    assert old.body is None
    box = old.body_bounds()
    corners = np.concatenate(list(old.tag_corners_gripper().values()))
    assert np.all(corners >= box.lo_gripper - 1e-12) and np.all(corners <= box.hi_gripper + 1e-12)
    assert np.all(box.lo_gripper >= LEFT.body.lo_gripper - 1e-3)  # inside the real body, give or take the tags' gloss
    data["body"] = {"min_m": [0, 0, 0], "max_m": [0.1, -0.1, 0.1]}
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(FvlaError, match="every max above its min"):
        load_gripper(tmp_path / "bad.json")


def test_box_entry_agrees_with_ray_casting_a_box():
    rng = np.random.default_rng(3)
    box = BodyBounds(np.array([-0.05, -0.03, -0.15]), np.array([0.05, 0.03, -0.08]))
    origin = np.array([0.02, 0.2, 0.1])
    directions = rng.normal(size=(2000, 3))
    directions[:1000] = (rng.uniform(box.lo_gripper, box.hi_gripper, (1000, 3)) - origin)  # aimed inside
    t = box_entry(origin, directions, box)
    hit = np.isfinite(t)
    assert hit[:1000].all() and 0 < hit[1000:].mean() < 0.5
    entry = origin + t[hit, None] * directions[hit]
    on_face = np.isclose(entry, box.lo_gripper, atol=1e-9) | np.isclose(entry, box.hi_gripper, atol=1e-9)
    assert on_face.any(axis=1).all()  # it enters on a face ...
    inside = np.all((entry >= box.lo_gripper - 1e-9) & (entry <= box.hi_gripper + 1e-9), axis=1)
    assert inside.all()
    before = origin + 0.999 * t[hit, None] * directions[hit]  # ... and not before
    assert not np.all((before > box.lo_gripper) & (before < box.hi_gripper), axis=1).any()
    assert box_entry(np.array([0.0, 0.0, -0.1]), np.array([[0.0, 0.0, 1.0]]), box)[0] == 0.0  # from inside


@pytest.mark.parametrize("gripper", [LEFT, WIDE], ids=["default", "wide"])
def test_fingers_in_sight_from_in_front_but_behind_the_body_from_behind(gripper):
    jaw = gripper.jaw
    front = looking_at(np.array([0.0, 0.15, 0.45]), [0.0, 0.0, -0.04])  # ahead of the fingertips, above
    behind = looking_at(np.array([0.0, 0.02, -1.2]), [0.0, 0.0, -0.04])  # far behind the body
    for w in (jaw.closed_width_m, jaw.open_width_m):
        assert finger_sight(CAM, gripper, front, w) == 1.0
    assert finger_sight(CAM, gripper, behind, jaw.closed_width_m) == 0.0
    wide_open = jaw.open_width_m / 2 > gripper.body_bounds().hi_gripper[0]
    assert finger_sight(CAM, gripper, behind, jaw.open_width_m) == (1.0 if wide_open else 0.0)
    # From behind a jaw view can tell the state only where the open fingers reach past the body.
    assert jaw_can_show(CAM, gripper, behind, 0.5) == wide_open
    assert jaw_can_show(CAM, gripper, behind, 0.0)  # 0: always
    away = looking_at(np.array([0.0, 0.15, 0.45]), [0.0, 0.15, 2.0])  # the lens faces away: behind it
    assert finger_sight(CAM, gripper, away, jaw.open_width_m) == 0.0 and not jaw_can_show(CAM, gripper, away, 0.5)


def test_the_jaw_views_mask_keeps_every_finger_pixel_and_drops_the_body_in_front():
    """Cast the view's rays at the synthetic gripper's own shapes: a pixel that sees a finger is
    always kept, most that see the body are dropped."""
    actor = HandheldGripper(WIDE, None, held_by_hand=False)
    config = JawViewConfig()
    uv = (pixel_grid(config.size_px, config.size_px) + 0.5) * config.supersample - 0.5
    kept_behind = kept_front = None
    for name, eye in (("front", [0.05, 0.2, 0.4]), ("oblique", [0.25, 0.25, -0.2]), ("behind", [0.03, 0.12, -0.6])):
        T = looking_at(np.array(eye), [0.0, 0.0, -0.05])
        for w in (WIDE.jaw.closed_width_m, WIDE.jaw.open_width_m):
            rays = jaw_view(T, WIDE.jaw, config).view.rays_cam(uv).reshape(-1, 3)
            shapes = actor.shapes(T, w)[0]
            t = np.stack([s.hit(rays) for s in shapes])  # body, rail, two fingers, tag plates
            nearest = np.argmin(t, axis=0)
            sees = np.isfinite(t.min(axis=0))
            kept = JawRays.cast(rays, WIDE, T).in_sight(config.mask_region_m)
            fingers = sees & np.isin(nearest, [2, 3])
            assert kept[fingers].all() and (fingers.any() or (name == "behind" and w < 0.05))
            body = sees & (nearest == 0)
            assert name == "front" or kept[body].mean() < 0.3  # from in front the body shows through the sweep
            if name == "behind" and w == WIDE.jaw.open_width_m:
                kept_behind = kept.mean()
            if name == "front" and w == WIDE.jaw.open_width_m:
                kept_front = kept.mean()
    assert kept_behind < 0.5 * kept_front  # from behind the body hides most of the jaw's space


def test_where_the_fingers_would_show_matches_ray_casting_the_synthetic_fingers():
    """The prior channels' finger boxes (1.5 cm, the synthetic fingers are 1.2 x 2 cm) cover the
    pixels that see the fingers, closed and open, and not much more; from behind, the closed
    fingers show nowhere."""
    actor = HandheldGripper(WIDE, None, held_by_hand=False)
    config = JawViewConfig()
    uv = (pixel_grid(config.size_px, config.size_px) + 0.5) * config.supersample - 0.5
    for name, eye in (("front", [0.05, 0.2, 0.4]), ("oblique", [0.25, 0.25, -0.2]), ("behind", [0.03, 0.12, -0.6])):
        T = looking_at(np.array(eye), [0.0, 0.0, -0.05])
        rays = jaw_view(T, WIDE.jaw, config).view.rays_cam(uv).reshape(-1, 3)
        for w in (WIDE.jaw.closed_width_m, WIDE.jaw.open_width_m):
            t = np.stack([s.hit(rays) for s in actor.shapes(T, w)[0]])
            sees = np.isfinite(t.min(axis=0)) & np.isin(np.argmin(t, axis=0), [2, 3])
            predicted = JawRays.cast(rays, WIDE, T).fingers(w, config.finger_thickness_m)
            if name == "behind" and w < 0.05:
                assert not sees.any() and not predicted.any()
                continue
            assert sees.sum() > 20 and predicted[sees].mean() > 0.8, (name, w)
            if name != "behind":  # from behind the synthetic gripper's rail hides the fingers' roots too
                assert sees[predicted].mean() > 0.6, (name, w)


HELD = HandheldGripper(LEFT, None)  # the synthetic hand around a pistol grip under the body


def sight_by_ray_casting(actor: HandheldGripper, T_cam_gripper: np.ndarray, width_m: float) -> float:
    """The share of :func:`finger_sight`'s sample points that nothing of the synthetic gripper,
    hand and forearm hides, by casting rays at all its shapes."""
    points_g = finger_points_gripper(actor.gripper.jaw, width_m)
    points_cam = points_g @ T_cam_gripper[:3, :3].T + T_cam_gripper[:3, 3]
    depth = np.linalg.norm(points_cam, axis=1)
    t = np.stack([s.hit(points_cam / depth[:, None]) for s in actor.shapes(T_cam_gripper, width_m)[0]])
    seen = (t.min(axis=0) >= depth - 1e-4) | np.isin(np.argmin(t, axis=0), [2, 3])  # 2, 3: the fingers
    return float(np.mean(seen & CAM.project(points_cam)[1]))


def test_declared_occluders_round_trip_and_refuse_a_bad_box(tmp_path):
    g = HELD.declared_gripper(rail=True)
    assert len(g.occluders) == 3
    for a, b in zip(HELD.declared_gripper().occluders, g.occluders[1:]):  # the grip and the hand
        np.testing.assert_allclose(a.lo_gripper, b.lo_gripper)
    robot = HandheldGripper(LEFT, None, held_by_hand=False)
    assert robot.declared_gripper().occluders == () and len(robot.declared_gripper(rail=True).occluders) == 1
    rail, grip, hand = g.occluders
    assert rail.lo_gripper[2] == pytest.approx(LEFT.body.hi_gripper[2])  # the rail stands in front of the body
    assert grip.hi_gripper[1] <= LEFT.body.lo_gripper[1] + 1e-12  # the grip hangs under the body
    g.save(tmp_path / "g.json")
    back = load_gripper(tmp_path / "g.json")
    np.testing.assert_allclose(back.occluders[2].lo_gripper, hand.lo_gripper)
    assert len(back.blocking_boxes()) == 4
    data = json.loads((tmp_path / "g.json").read_text())
    data["occluders"][1]["max_m"][2] = data["occluders"][1]["min_m"][2] - 0.01
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(FvlaError, match=r"occluders\[1\]: 'min_m' and 'max_m'"):
        load_gripper(tmp_path / "bad.json")


def test_the_hand_hides_the_closed_fingers_from_below_and_the_jaw_view_drops_it():
    declared = HELD.declared_gripper()
    closed = LEFT.jaw.closed_width_m
    below = looking_at(np.array([0.0, -0.27, -0.42]), [0.0, 0.0, -0.05])  # below and behind: the hand is in the way
    assert sight_by_ray_casting(HELD, below, closed) == 0.0
    assert finger_sight(CAM, LEFT, below, closed) > 0.5  # the body alone does not explain it
    assert finger_sight(CAM, declared, below, closed) == 0.0
    # In a jaw view, pixels that see the hand in front of the fingers' sweep are dropped, those
    # that see the fingers kept.
    config = JawViewConfig()
    uv = (pixel_grid(config.size_px, config.size_px) + 0.5) * config.supersample - 0.5
    T = looking_at(np.array([0.23, -0.39, -0.22]), [0.0, 0.0, -0.05])
    rays = jaw_view(T, LEFT.jaw, config).view.rays_cam(uv).reshape(-1, 3)
    t = np.stack([s.hit(rays) for s in HELD.shapes(T, closed)[0]])
    nearest, sees = np.argmin(t, axis=0), np.isfinite(t.min(axis=0))
    hand, fingers = sees & np.isin(nearest, [4, 5]), sees & np.isin(nearest, [2, 3])  # 4, 5: grip, hand
    assert hand.sum() > 100 and fingers.sum() > 100
    assert JawRays.cast(rays, LEFT, T).in_sight(config.mask_region_m)[hand].sum() > 100  # undeclared: kept
    kept = JawRays.cast(rays, declared, T).in_sight(config.mask_region_m)
    assert not kept[hand].any() and kept[fingers].mean() > 0.9


def test_over_random_viewpoints_each_declared_occluder_makes_the_sight_test_agree_with_ray_casting_more_often():
    rng = np.random.default_rng(1)
    variants = {"body only": LEFT, "body and hand": HELD.declared_gripper(),
                "body, rail and hand": HELD.declared_gripper(rail=True)}
    wrong = dict.fromkeys(variants, 0)
    for _ in range(300):
        eye = se3.normalize(rng.normal(size=3)) * rng.uniform(0.3, 0.8)
        T = looking_at(eye, np.array([0.0, 0.0, -0.05]) + rng.normal(size=3) * 0.02)
        for w in (LEFT.jaw.closed_width_m, LEFT.jaw.open_width_m):
            seen = sight_by_ray_casting(HELD, T, w) >= 0.5
            for name, g in variants.items():
                wrong[name] += (finger_sight(CAM, g, T, w) >= 0.5) != seen
    assert wrong["body and hand"] < 0.7 * wrong["body only"], wrong
    assert wrong["body, rail and hand"] < 0.5 * wrong["body and hand"], wrong


def test_the_open_fingers_place_starts_in_front_of_the_rail_they_slide_on():
    """The fingers come out of the rail in front of the body (as the synthetic gripper's do):
    their boxes begin at its front, so that from behind and to one side the open place does not
    take in the rail's end, which looks as dark as a finger (where a closed jaw holds an object,
    that read as open)."""
    actor = HandheldGripper(LEFT, None, held_by_hand=False)
    railed = actor.declared_gripper(hand=False, rail=True)
    rail = railed.occluders[0]
    w = LEFT.jaw.open_width_m
    config = JawViewConfig()
    right, left = finger_boxes_gripper(railed, w, config.finger_thickness_m)
    assert right.lo_gripper[2] == left.lo_gripper[2] == rail.hi_gripper[2]
    assert finger_boxes_gripper(LEFT, w, config.finger_thickness_m)[0].lo_gripper[2] == -LEFT.jaw.finger_length_m
    uv = (pixel_grid(config.size_px, config.size_px) + 0.5) * config.supersample - 0.5
    T = looking_at(np.array([0.29, 0.03, -0.54]), [0.0, 0.0, -0.05])  # behind, to the open finger's side
    rays = jaw_view(T, LEFT.jaw, config).view.rays_cam(uv).reshape(-1, 3)
    t = np.stack([s.hit(rays) for s in actor.shapes(T, w)[0]])
    nearest, hit = np.argmin(t, axis=0), np.isfinite(t.min(axis=0))
    sees_rail, sees_fingers = hit & (nearest == 1), hit & np.isin(nearest, [2, 3])
    predicted = JawRays.cast(rays, railed, T).fingers(w, config.finger_thickness_m)
    # (the boxes are 1.5 cm tall, the synthetic fingers 2 cm: from above, their top edge is missed)
    assert sees_fingers.sum() > 20 and predicted[sees_fingers].mean() > 0.7
    assert sees_rail[predicted].mean() < 0.05  # 0.25 with boxes reaching into the rail


def test_the_open_place_is_judged_only_where_a_jaw_not_open_shows_the_scene():
    """Of the pixels where open fingers would show, the open-place test counts those with nothing
    of the gripper behind: seen from behind and aside, a finger on what it holds lines up with
    the open one's place, and that place showed the finger, not the scene (on a fresh session the
    classifier called such held stretches open). Checked by ray casting the synthetic gripper
    (its fingers 2 cm deep, the boxes 1.5: a finger held wide shows a little past them)."""
    actor = HandheldGripper(LEFT, None, held_by_hand=False)
    railed = actor.declared_gripper(hand=False, rail=True)
    jaw, config = LEFT.jaw, JawViewConfig()
    uv = (pixel_grid(config.size_px, config.size_px) + 0.5) * config.supersample - 0.5
    rng = np.random.default_rng(5)
    eyes = [np.array([0.4, 0.1, -0.2])] + [se3.normalize(rng.normal(size=3)) * rng.uniform(0.3, 0.7) for _ in range(60)]
    held = {"place": [0, 0], "clear": [0, 0]}  # [pixels, of which see the gripper] with the jaw closed or holding
    for n, eye in enumerate(eyes):
        T = looking_at(eye, [0.0, 0.0, -0.05])
        rays = jaw_view(T, jaw, config).view.rays_cam(uv).reshape(-1, 3)
        cast = JawRays.cast(rays, railed, T)
        place = cast.fingers(jaw.open_width_m, config.finger_thickness_m)
        clear = place & cast.clear_of_gripper(config.finger_thickness_m)
        for w in (jaw.closed_width_m, 0.03, 0.05):
            sees_gripper = np.isfinite(np.stack([s.hit(rays) for s in actor.shapes(T, w)[0]]).min(axis=0))
            if n == 0 and w < 0.04:  # behind and aside: the held finger lines up with the open one's place
                assert sees_gripper[place].mean() > 0.4 and clear.sum() >= 20 and not sees_gripper[clear].any(), w
            for name, m in (("place", place), ("clear", clear)):
                held[name][0] += int(m.sum())
                held[name][1] += int((sees_gripper & m).sum())
        if clear.sum() >= 20:  # open, the place still shows the fingers
            opened = np.isfinite(np.stack([s.hit(rays) for s in actor.shapes(T, jaw.open_width_m)[0]]).min(axis=0))
            assert opened[clear].mean() > 0.6, eye
    assert held["clear"][1] < 0.05 * held["clear"][0] and held["place"][1] > 0.2 * held["place"][0], held
