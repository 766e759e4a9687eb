"""The anchor bank: M directions spread evenly over the fisheye's valid field, onto which the
diagnostic's candidate directions are snapped so that conditions share views.

The bank is a Fibonacci spiral on the spherical cap θ ≤ θ_max − margin (equal solid angle per
anchor, no clustering at the pole as a latitude-longitude grid has), deterministic for a given
camera, M and margin.
"""

from __future__ import annotations

import math

import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.errors import FvlaError


def anchor_bank(camera: FisheyeCamera, m: int = 30, margin_deg: float = 25.0) -> np.ndarray:
    """(M, 3) unit directions, camera frame, at most θ_max − ``margin_deg`` off the optical axis
    (the margin keeps a view's centre far enough inside the field that the view is mostly image)."""
    if m < 1:
        raise FvlaError(f"the anchor bank needs at least one direction, got M={m}")
    theta_max = camera.theta_max_rad - math.radians(margin_deg)
    if theta_max <= 0.0:
        raise FvlaError(f"margin_deg={margin_deg} leaves none of the {camera.max_fov_deg}° field for anchors")
    k = np.arange(m) + 0.5
    cos_theta = 1.0 - (1.0 - math.cos(theta_max)) * k / m  # equal-area bands down the cap
    sin_theta = np.sqrt(np.clip(1.0 - cos_theta**2, 0.0, None))
    phi = k * math.pi * (3.0 - math.sqrt(5.0))  # the golden angle
    return np.column_stack((sin_theta * np.cos(phi), sin_theta * np.sin(phi), cos_theta))


def snap(directions_cam: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """(N,) index of the nearest anchor (by angle) for each of (N, 3) directions (any length)."""
    d = np.asarray(directions_cam, dtype=np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    return np.argmax(d @ anchors.T, axis=1)
