"""Focal tracking: the lead point, the adaptive extent and the causal velocity (the paper's
Sec. "Focal Tracking and Adaptive Extent"), from time stamps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fvla.calibrate.se3 import angle_between, normalize
from fvla.errors import FvlaError
from fvla.render import FocalTracker, RenderConfig, lead_view, track_views
from fvla.render.views import focal_from_fov

CONFIG = RenderConfig()
F0 = focal_from_fov(224, CONFIG.nominal_fov_deg)


def test_a_still_tool_gets_the_nominal_view_on_it(cam_paper):
    x = np.array([0.2, -0.1, 0.6])
    view = lead_view(cam_paper, x, np.zeros(3))
    assert angle_between(view.direction_cam, normalize(x)) < 1e-12
    assert view.focal_px == pytest.approx(F0) and view.hfov_deg == pytest.approx(50.0)


@pytest.mark.parametrize("speed, alpha", [(0.102, 1.25), (0.204, 1.5), (0.5, 1.5)])
def test_the_view_leads_and_widens_with_speed(cam_paper, speed, alpha):
    x = np.array([0.0, 0.0, 0.7])
    v = np.array([speed, 0.0, 0.0])
    view = lead_view(cam_paper, x, v)
    assert angle_between(view.direction_cam, normalize(x + 0.5 * v)) < 1e-12  # τ = 0.5 s
    assert view.focal_px == pytest.approx(F0 / math.sqrt(alpha))  # area grows by α ≤ 1 + β


def test_velocity_comes_from_time_stamps_not_frame_counts(cam_paper):
    # Irregular stamps (a dropped frame at 3): a constant 0.1 m/s along x throughout.
    t_ns = np.array([0, 33, 67, 133, 167]) * 1_000_000
    x = np.stack([0.1 * t_ns * 1e-9, np.zeros(5), np.full(5, 0.7)], axis=1)
    views = track_views(cam_paper, t_ns, x)
    for view, xi in zip(views[1:], x[1:]):
        assert angle_between(view.direction_cam, normalize(xi + [0.05, 0, 0])) < 1e-9
        assert view.focal_px == pytest.approx(F0 / math.sqrt(1 + 0.5 * 0.1 / 0.204))


def test_velocity_window_differences_over_a_span(cam_paper):
    config = RenderConfig(velocity_window_s=0.1)
    tracker = FocalTracker(cam_paper, config)
    t = np.arange(10) * 33_333_333
    x = np.stack([0.2 * t * 1e-9, np.zeros(10), np.full(10, 0.7)], axis=1)
    x[5, 0] += 0.003  # jitter on one sample
    for ti, xi in zip(t, x):
        tracker.update(int(ti), xi)
    # At t_9 the reference is t_6 (>= 0.1 s back), past the jittered sample.
    assert tracker.velocity(int(t[9]) + 33_333_333, x[9] + [0.2 * 0.0333333, 0, 0])[0] == pytest.approx(0.2, rel=1e-3)


def test_directions_outside_the_field_are_clamped_to_its_edge(cam_paper):
    x = np.array([0.0, 0.05, -0.3])  # behind the camera, 170° off-axis
    view = lead_view(cam_paper, x, np.zeros(3))
    theta = math.atan2(math.hypot(*view.direction_cam[:2]), view.direction_cam[2])
    assert theta == pytest.approx(cam_paper.theta_max_rad)
    assert view.direction_cam[1] > 0 and abs(view.direction_cam[0]) < 1e-12  # same azimuth
    margin = lead_view(cam_paper, x, np.zeros(3), RenderConfig(edge_margin_deg=20.0))
    theta = math.atan2(math.hypot(*margin.direction_cam[:2]), margin.direction_cam[2])
    assert theta == pytest.approx(cam_paper.theta_max_rad - math.radians(20.0))


def test_lost_frames_and_bad_time_stamps(cam_paper):
    tracker = FocalTracker(cam_paper)
    assert tracker.update(0, [0.1, 0, 0.7]) is not None
    assert tracker.update(33_000_000, None) is None
    assert tracker.update(66_000_000, [np.nan, 0, 0.7]) is None
    view = tracker.update(100_000_000, [0.11, 0, 0.7])  # velocity bridges the gap: 0.1 m/s
    assert view.focal_px == pytest.approx(F0 / math.sqrt(1 + 0.5 * 0.1 / 0.204))
    with pytest.raises(FvlaError, match="time stamps must increase"):
        tracker.update(100_000_000, [0.11, 0, 0.7])
