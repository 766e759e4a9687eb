"""The Kannala-Brandt model of camera.py compiled by numba, for kernels that project inside
their own loops (the pose refinement, the warp's knots), where a numpy call per step would cost
more than the arithmetic. θ = atan2(|(x, y)|, z) as in camera.py, so valid past 90°.

numba's on-disk cache does not notice when a function a kernel calls changes: after editing
this file, clear the ``__pycache__`` folders of the modules that import it."""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def radial(x: float, y: float, z: float, D: np.ndarray) -> tuple[float, float, float, float]:
    """r² = x² + y² (floored at 1e-24, so that s takes its limit on the axis), r, θ = atan2(r, z)
    and s = θd / r: the model's pixel is (fx x + k01 y, fy y) s + (cx, cy)."""
    r2 = max(x * x + y * y, 1e-24)
    r = math.sqrt(r2)
    theta = math.atan2(r, z)
    t2 = theta * theta
    return r2, r, theta, theta * (1.0 + t2 * (D[0] + t2 * (D[1] + t2 * (D[2] + t2 * D[3])))) / r


@numba.njit(cache=True, inline="always")
def pixel(x: float, y: float, z: float, K: np.ndarray, D: np.ndarray) -> tuple[float, float, float]:
    """The model's pixel (u, v) of the camera-frame point (x, y, z), and its angle θ from the axis."""
    _, _, theta, s = radial(x, y, z, D)
    return (K[0, 0] * x + K[0, 1] * y) * s + K[0, 2], K[1, 1] * y * s + K[1, 2], theta
