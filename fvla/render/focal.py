"""Focal tracking (the paper's Sec. "Focal Tracking and Adaptive Extent").

A local view follows a tool point x (camera frame) with a motion lead and widens with speed:

    x̂ = x + τ v                          the lead point, v a causal backward difference
    α = 1 + β clip(|v| / v_ref, 0, 1)     the extent, at most 1 + β
    f = f0 / sqrt(α)                      so the view's area grows by α

The view looks along the ray of x̂ (the ray P⁻¹(P(x̂)) of the paper, which for a point inside
the valid field is x̂'s own direction), clamped into the valid field. Only the past is used, so
the same code serves dataset building and the deployment loop.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Sequence

import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.errors import FvlaError
from fvla.render.config import RenderConfig
from fvla.render.views import VirtualView, clamp_to_field, focal_from_fov


def extent(speed_mps: float, beta: float, v_ref_mps: float) -> float:
    """α = 1 + β clip(|v| / v_ref, 0, 1)."""
    return 1.0 + beta * min(max(speed_mps / v_ref_mps, 0.0), 1.0)


def lead_view(camera: FisheyeCamera, x_cam: np.ndarray, v_cam: np.ndarray,
              config: RenderConfig = RenderConfig()) -> VirtualView:
    """The local view for a tool point at ``x_cam`` (m) moving at ``v_cam`` (m/s)."""
    x = np.asarray(x_cam, dtype=np.float64)
    v = np.asarray(v_cam, dtype=np.float64)
    lead = x + config.tau_s * v
    if np.linalg.norm(lead) < 1e-9:  # the lead ran through the optical centre
        lead = x
    if np.linalg.norm(lead) < 1e-9:
        raise FvlaError("a tool point at the camera's optical centre has no viewing direction")
    limit = camera.theta_max_rad - math.radians(config.edge_margin_deg)
    direction = clamp_to_field(lead, max(limit, 0.0))
    size = config.view_size_px
    alpha = extent(float(np.linalg.norm(v)), config.beta, config.v_ref_mps)
    f0 = focal_from_fov(size, config.nominal_fov_deg)
    return VirtualView(direction, f0 / math.sqrt(alpha), size, size)


class FocalTracker:
    """Causal focal tracking of one tool point: feed it time-stamped positions in order.

    The velocity is the backward difference to the latest earlier sample at least
    ``velocity_window_s`` old (the previous sample when the window is 0). Frames without a
    position (``None`` or NaN, a lost track) give no view and leave the history untouched.
    """

    def __init__(self, camera: FisheyeCamera, config: RenderConfig = RenderConfig()) -> None:
        self.camera = camera
        self.config = config
        self._history: deque[tuple[int, np.ndarray]] = deque()

    def velocity(self, t_ns: int, x_cam: np.ndarray) -> np.ndarray:
        """The causal velocity (m/s) at a new sample, given the history so far."""
        if not self._history:
            return np.zeros(3)
        window_ns = self.config.velocity_window_s * 1e9
        t_ref, x_ref = self._history[-1]
        for t_old, x_old in reversed(self._history):
            t_ref, x_ref = t_old, x_old
            if t_ns - t_old >= window_ns:
                break
        return (x_cam - x_ref) / ((t_ns - t_ref) * 1e-9)

    def update(self, t_ns: int, x_cam: np.ndarray | None) -> VirtualView | None:
        if self._history and t_ns <= self._history[-1][0]:
            raise FvlaError(
                f"time stamps must increase: got t_ns={t_ns} after {self._history[-1][0]}; "
                "check the episode's frames.csv"
            )
        if x_cam is None or not np.all(np.isfinite(x_cam)):
            return None
        x = np.asarray(x_cam, dtype=np.float64).reshape(3)
        v = self.velocity(t_ns, x)
        self._history.append((int(t_ns), x))
        window_ns = self.config.velocity_window_s * 1e9
        while len(self._history) > 2 and t_ns - self._history[1][0] >= window_ns:
            self._history.popleft()
        return lead_view(self.camera, x, v, self.config)


def track_views(camera: FisheyeCamera, t_ns: Sequence[int], x_cam: np.ndarray,
                config: RenderConfig = RenderConfig()) -> list[VirtualView | None]:
    """Focal tracking over a whole trajectory (N time stamps, (N, 3) positions), causally."""
    x_cam = np.asarray(x_cam, dtype=np.float64)
    if x_cam.shape != (len(t_ns), 3):
        raise FvlaError(f"expected ({len(t_ns)}, 3) positions for {len(t_ns)} time stamps, got {x_cam.shape}")
    tracker = FocalTracker(camera, config)
    return [tracker.update(int(t), x) for t, x in zip(t_ns, x_cam)]
