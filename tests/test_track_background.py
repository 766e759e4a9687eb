"""The scene behind the grippers (background.png): the masked median against a known scene, the
pixels a gripper may cover, which frames are sampled, the file's round trip, and the jaw view's
share of the open fingers' place that shows the scene; the thresholds a clip gives, and how they
hold a frame's P(open)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import looking_at
from fvla.calibrate.camera import paper_camera
from fvla.calibrate.gripper import box_tag_layout
from fvla.collect.synth import scaled_camera
from fvla.errors import FvlaError
from fvla.tracking.background import (UNKNOWN, SceneSampler, cover_mask, masked_median, read_scene, settled,
                                       write_scene)
from fvla.tracking.config import StateConfig
from fvla.tracking.jaw import JawRenderer, JawViewConfig
from fvla.tracking.state import ViewRequests, open_place_held
from fvla.tracking.state_model import StateModel
from fvla.tracking.state_train import scene_thresholds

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


def test_where_the_scene_changed_during_the_episode_it_is_unknown_but_not_where_the_exposure_did():
    rng = np.random.default_rng(1)
    scene = rng.integers(60, 200, (96, 128)).astype(np.uint8)  # big enough for scene_gain's grid
    images, covered = [], []
    for k in range(10):
        gain = 1.0 + 0.06 * (k % 3 - 1)  # auto-exposure, beyond the tolerance of a pixel
        image = np.clip(scene * gain, 1, 255).astype(np.uint8)
        if k < 4:
            image[10:20, 10:20] = 30  # an object that stood there for the first four samples
        if k < 2:
            image[25:35, 30:40] = 30  # ... and one that stood there for two
        images.append(image)
        covered.append(np.zeros(scene.shape, bool))
    images, covered = np.stack(images), np.stack(covered)
    median = masked_median(images, covered)
    out = settled(images, covered, median, 0.04, 0.75, rows=16)
    assert (out[10:20, 10:20] == UNKNOWN).all()  # 6 of 10 agree with the median
    assert (out[25:35, 30:40] != UNKNOWN).all()  # 8 of 10 do
    rest = np.ones(scene.shape, bool)
    rest[10:20, 10:20] = False
    assert (out[rest] != UNKNOWN).all() and (out[rest] == median[rest]).all()
    covered[:4, 10:20, 10:20] = True  # where the object stood, the samples covered: only the free ones count
    assert (settled(images, covered, masked_median(images, covered), 0.04, 0.75)[10:20, 10:20] != UNKNOWN).all()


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
    assert sampler.scene(20, 0.04, 0.75) is None  # too few
    scene = sampler.scene(5, 0.04, 0.75)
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
    unknown = renderer.render_with_scene(scene, np.zeros_like(scene), T, 0.04)
    assert np.isnan(unknown[1]) and unknown[2] == 0  # an unknown scene tells neither way
    half = scene.copy()
    half[:, :CAM.width // 2] = 0  # the scene known on one side of the image only
    _, share_half, px_half = renderer.render_with_scene(covered, half, T, 0.04)
    assert 0 < px_half < px and share_half < 0.1  # judged on the known pixels alone
    _, share_half, _ = renderer.render_with_scene(scene, half, T, 0.04)
    assert share_half == pytest.approx(1.0)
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
    threshold, _, summary = scene_thresholds(req, labels, replace(config, scene_min_share=0.0))
    assert threshold == pytest.approx(np.quantile(shares, 0.99) + 0.05)
    assert scene_thresholds(req, labels, config)[0] == 0.4  # never below the floor
    assert summary["scene_closed_frames_held"] == pytest.approx(15 / 20)  # 0.6 > 0.25, 0.1 not
    labels[10:] = np.where(labels[10:] == 1, -1, labels[10:])  # ten open frames: just enough
    assert scene_thresholds(req, labels, config)[0] is not None
    labels[9] = -1
    assert scene_thresholds(req, labels, config)[0] is None
    assert scene_thresholds(ViewRequests(renderer=None, poses={}), labels, config) == \
        (None, None, {"scene_threshold": None, "occupied_threshold": None})


def test_the_clips_closed_frames_set_the_occupied_threshold_under_the_empty_one():
    config = StateConfig(min_frames_per_state=10)
    req = ViewRequests(renderer=None, poses={}, scene=(np.zeros((2, 2), np.uint8), 0.04))
    opened, closed = np.linspace(0.0, 0.2, 50), np.linspace(0.6, 0.9, 20)
    for k, share in enumerate(np.concatenate([opened, closed])):
        req.open_place[k] = (float(share), 100)
    labels = np.array([1] * 50 + [0] * 20, np.int8)
    threshold, occupied, summary = scene_thresholds(req, labels, config)
    assert threshold == 0.4 and occupied == 0.4  # under the clip's closed shares, but never over the empty test's
    assert summary["occupied_threshold"] == 0.4 and summary["scene_open_frames_held"] == 1.0
    threshold, occupied, _ = scene_thresholds(req, labels, replace(config, scene_min_share=0.7))
    assert occupied == pytest.approx(np.quantile(closed, 0.01) - 0.05) and occupied < threshold
    assert scene_thresholds(req, labels, replace(config, scene_closed_quantile=0.0))[1] is None  # the test off
    for k in range(50, 70):  # closed on something wide: its fingers hide their open place
        req.open_place[k] = (0.03, 100)
    assert scene_thresholds(req, labels, config)[1] is None
    labels[59:] = -1  # nine closed frames: too few
    for k in range(50, 70):
        req.open_place[k] = (0.8, 100)
    assert scene_thresholds(req, labels, config)[1] is None


def test_the_open_place_holds_p_open_down_from_any_side_and_up_only_from_outside_the_clips_views():
    model = StateModel("left", (0,), {}, JawViewConfig(), None, scene_threshold=0.4, occupied_threshold=0.3)
    config = StateConfig(scene_occupied_min_s=0.0)
    t_ns = np.arange(8) * 33_000_000
    p = np.array([0.9, 0.9, 0.01, 0.01, 0.01, 0.01, np.nan, 0.5])
    place = [(0.8, 100), (0.8, 5), (0.1, 100), (0.1, 100), (0.35, 100), None, (0.1, 100), (0.1, 100)]
    outside = np.array([0, 0, 1, 0, 1, 1, 1, 1], bool)
    empty, occupied = open_place_held(p, t_ns, place, outside, model, config)
    assert empty.tolist() == [True] + [False] * 7  # frame 1: too few pixels to judge
    assert occupied.tolist() == [False, False, True, False, False, False, False, True]  # frame 3 seen from inside
    np.testing.assert_allclose(p, [0.05, 0.9, 0.95, 0.01, 0.01, 0.01, np.nan, 0.95])  # frame 6: no evidence to hold
    p = np.full(3, 0.01)
    assert not open_place_held(p, t_ns[:3], [(0.1, 100)] * 3, None, model, config)[1].any()  # no clip views known
    p = np.full(3, 0.01)
    no_threshold = replace(model, occupied_threshold=None)
    assert not open_place_held(p, t_ns[:3], [(0.1, 100)] * 3, np.ones(3, bool), no_threshold, config)[1].any()


def test_something_in_the_open_place_holds_p_open_up_only_where_it_stays_long_enough():
    model = StateModel("left", (0,), {}, JawViewConfig(), None, scene_threshold=0.4, occupied_threshold=0.3)
    config = StateConfig(scene_occupied_min_s=0.5)
    t_ns = np.arange(60) * 33_333_333  # 30 frames a second
    share = np.full(60, 0.9)
    share[5:13] = 0.1  # a hand passing in front of a closed jaw: 8 frames
    share[25:45] = 0.1  # the jaw open for 20 frames, one of them without a view
    place = [(float(s), 100) for s in share]
    p = np.full(60, 0.01)
    p[30] = np.nan
    _, occupied = open_place_held(p, t_ns, place, np.ones(60, bool), model, config)
    assert np.flatnonzero(occupied).tolist() == [k for k in range(25, 45) if k != 30]
    assert (p[occupied] == 0.95).all() and (p[5:13] == 0.01).all()
