"""The scene behind the grippers (background.png): the masked median against a known scene, the
pixels a gripper may cover, which frames are sampled, the file's round trip, and the jaw view's
share of the open fingers' place that shows the scene; the threshold a clip gives."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import looking_at
from fvla.calibrate.camera import paper_camera
from fvla.calibrate.gripper import box_tag_layout
from fvla.collect.synth import scaled_camera
from fvla.errors import FvlaError
from fvla.tracking.background import UNKNOWN, SceneSampler, cover_mask, masked_median, read_scene, write_scene
from fvla.tracking.config import StateConfig
from fvla.tracking.jaw import JawRenderer, JawViewConfig
from fvla.tracking.state import ViewRequests
from fvla.tracking.state_train import scene_threshold

CAM = scaled_camera(paper_camera(), 0.4)
LEFT = box_tag_layout("left", 0)


def test_the_median_leaves_out_the_covered_pixels_even_where_they_are_covered_most_of_the_time():
    rng = np.random.default_rng(0)
    scene = rng.integers(1, 256, (40, 50)).astype(np.uint8)
    images, covered = [], []
    for k in range(9):
        image, mask = scene.copy(), np.zeros(scene.shape, bool)
        mask[:, :30] = k < 7  # the left part covered in seven of nine samples: a plain median shows the cover
        mask[5:10, 40:45] = True  # never free
        image[mask] = 255  # a bright gripper
        images.append(image)
        covered.append(mask)
    out = masked_median(np.stack(images), np.stack(covered), rows=16)
    never = np.zeros(scene.shape, bool)
    never[5:10, 40:45] = True
    np.testing.assert_array_equal(out[~never], scene[~never])
    assert (out[never] == UNKNOWN).all()
    plain = np.median(np.stack(images), axis=0)
    assert np.abs(plain[:, :30] - scene[:, :30]).mean() > 50  # what leaving them out is for


def test_a_gripper_covers_its_body_and_the_open_jaws_sweep_and_nothing_far_from_it():
    T = looking_at(np.array([0.0, 0.35, -0.05]), np.zeros(3))  # the camera 35 cm in front of the TCP
    mask = cover_mask(CAM, LEFT, T, 0.01, (CAM.height, CAM.width))
    for p_gripper in ([0.0, 0.0, 0.0], [0.04, 0.0, -0.04], [0.0, 0.0, -0.12]):  # TCP, an open finger, the body
        uv, ok = CAM.project((T[:3, :3] @ np.array(p_gripper) + T[:3, 3])[None])
        assert ok[0] and mask[int(round(uv[0, 1])), int(round(uv[0, 0]))]
    uv, _ = CAM.project((T[:3, :3] @ np.array([0.0, 0.0, 0.0]) + T[:3, 3] + np.array([0.3, 0.0, 0.0]))[None])
    assert not mask[int(round(uv[0, 1])), int(round(uv[0, 0]))]
    assert 0.001 < mask.mean() < 0.5


def test_frames_with_a_gripper_unmeasured_are_not_sampled_and_the_samples_spread_over_the_episode():
    T = looking_at(np.array([0.0, 0.35, -0.05]), np.zeros(3))
    grey = np.full((CAM.height, CAM.width), 100, np.uint8)
    sampler = SceneSampler(CAM, [LEFT], frames=100, samples=10, pad_m=0.01)
    for k in range(100):
        sampler.offer(k, grey, {"left": None if 20 <= k < 45 else T})
    kept = [k for k in range(100) if not 20 <= k < 45]
    assert 8 <= len(sampler.images) <= 11 and len(sampler.images) < len(kept)
    assert sampler.scene(min_samples=20) is None  # too few
    scene = sampler.scene(min_samples=5)
    assert scene.shape == grey.shape and (scene[~sampler.covered[0]] == 100).all()


def test_the_scene_file_round_trips_and_none_removes_it(tmp_path):
    scene = np.random.default_rng(1).integers(0, 256, (30, 40)).astype(np.uint8)
    write_scene(tmp_path, scene)
    np.testing.assert_array_equal(read_scene(tmp_path), scene)
    write_scene(tmp_path, None)
    assert read_scene(tmp_path) is None and not list(tmp_path.iterdir())
    (tmp_path / "background.png").write_bytes(b"not an image")
    with pytest.raises(FvlaError, match="not a grey background image; re-run fvla-track detect"):
        read_scene(tmp_path)


def test_the_open_place_shows_the_scene_where_the_frame_is_the_scene_and_not_where_something_covers_it():
    rng = np.random.default_rng(2)
    scene = rng.integers(40, 216, (CAM.height, CAM.width)).astype(np.uint8)
    scene = np.repeat(np.repeat(scene[::8, ::8], 8, axis=0), 8, axis=1)[:CAM.height, :CAM.width].copy()
    T = looking_at(np.array([0.05, 0.3, -0.1]), np.array([0.0, 0.0, -0.04]))
    renderer = JawRenderer(CAM, LEFT, JawViewConfig())
    view, share, px = renderer.render_with_scene(scene, scene, T, 0.04)
    np.testing.assert_allclose(view, renderer.render(scene, T))  # the same view either way
    assert px > 50 and share == pytest.approx(1.0)
    covered = scene.copy()
    covered[cover_mask(CAM, LEFT, T, 0.02, scene.shape)] = 250  # something bright where the fingers go
    assert renderer.render_with_scene(covered, scene, T, 0.04)[1] < 0.1
    assert renderer.render_with_scene(scene, np.zeros_like(scene), T, 0.04)[1] == 0.0  # an unknown scene is never empty
    with pytest.raises(ValueError, match="jaw views with priors"):
        JawRenderer(CAM, LEFT, JawViewConfig(priors=False)).render_with_scene(scene, scene, T, 0.04)


def test_the_clips_open_frames_set_the_threshold_and_too_few_of_them_set_none():
    config = StateConfig(min_frames_per_state=10)
    req = ViewRequests(renderer=None, poses={}, scene=(np.zeros((2, 2), np.uint8), 0.04))
    shares = np.linspace(0.0, 0.2, 50)
    for k, share in enumerate(shares):
        req.open_place[k] = (float(share), 100)
    for k in range(50, 70):
        req.open_place[k] = (0.6 if k < 65 else 0.1, 100)
    req.open_place[70] = (0.9, 5)  # too few pixels in sight to count
    labels = np.array([1] * 50 + [0] * 21, np.int8)
    threshold, summary = scene_threshold(req, labels, replace(config, scene_min_share=0.0))
    assert threshold == pytest.approx(np.quantile(shares, 0.99) + 0.05)
    assert scene_threshold(req, labels, config)[0] == 0.4  # never below the floor
    assert summary["scene_closed_frames_held"] == pytest.approx(15 / 20)  # 0.6 > 0.25, 0.1 not
    labels[10:] = np.where(labels[10:] == 1, -1, labels[10:])  # ten open frames: just enough
    assert scene_threshold(req, labels, config)[0] is not None
    labels[9] = -1
    assert scene_threshold(req, labels, config)[0] is None
    assert scene_threshold(ViewRequests(renderer=None, poses={}), labels, config) == (None, {"scene_threshold": None})
