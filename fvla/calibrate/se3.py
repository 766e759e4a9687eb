"""Rotations and rigid transforms, as plain numpy functions (``R_a_b`` maps b into a)."""

from __future__ import annotations

import numpy as np


def normalize(v: np.ndarray) -> np.ndarray:
    """Unit vectors along the last axis; zero vectors are an error of the caller."""
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The shortest-arc rotation R (3x3) with R a = b for unit vectors a, b.

    For opposite vectors the arc is not unique; the rotation then turns by π about the
    axis most perpendicular to ``a``.
    """
    a, b = normalize(a), normalize(b)
    c = float(np.dot(a, b))
    axis = np.cross(a, b)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        helper = np.eye(3)[int(np.argmin(np.abs(a)))]
        axis = normalize(np.cross(a, helper))
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    k = axis / s
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + s * kx + (1.0 - c) * (kx @ kx)


def rotation_about_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in radians between unit vectors along the last axis, accurate near 0 and π."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return 2.0 * np.arctan2(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))


def angle_from_axis(rays: np.ndarray) -> np.ndarray:
    """θ, the angle (rad) of rays (..., 3) from the optical axis (0, 0, 1), right past 90°."""
    r = np.asarray(rays, dtype=np.float64)
    return np.arctan2(np.hypot(r[..., 0], r[..., 1]), r[..., 2])
