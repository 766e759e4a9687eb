"""Rotations and rigid transforms, as plain numpy functions (``R_a_b`` maps b into a)."""

from __future__ import annotations

import math

import numpy as np


def normalize(v: np.ndarray) -> np.ndarray:
    """Unit vectors along the last axis; zero vectors are an error of the caller."""
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The shortest-arc rotation R (3x3) with R a = b for unit vectors a, b.

    For opposite vectors the arc is not unique; the rotation then turns by π about the
    axis most perpendicular to ``a``. (Scalar arithmetic: every rendered view makes one, and
    numpy's ``cross`` alone costs 30 µs on one pair of vectors.)
    """
    ax, ay, az = normalize(a).tolist()
    bx, by, bz = normalize(b).tolist()
    c = ax * bx + ay * by + az * bz
    kx, ky, kz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx  # a x b, |a x b| = sin
    s = math.sqrt(kx * kx + ky * ky + kz * kz)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        a_ = np.array([ax, ay, az])
        helper = np.eye(3)[int(np.argmin(np.abs(a_)))]
        axis = normalize(np.cross(a_, helper))
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    kx, ky, kz = kx / s, ky / s, kz / s
    c1 = 1.0 - c  # R = I + s [k]x + (1 - c) [k]x², with [k]x² = k kᵀ - I
    return np.array([[1.0 - c1 * (ky * ky + kz * kz), c1 * kx * ky - s * kz, c1 * kx * kz + s * ky],
                     [c1 * kx * ky + s * kz, 1.0 - c1 * (kx * kx + kz * kz), c1 * ky * kz - s * kx],
                     [c1 * kx * kz - s * ky, c1 * ky * kz + s * kx, 1.0 - c1 * (kx * kx + ky * ky)]])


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


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rotation_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation by |w| radians about w / |w| (in scalar arithmetic: it runs in
    every step of every pose refinement, on one vector)."""
    wx, wy, wz = (float(v) for v in np.asarray(rotvec, dtype=np.float64).reshape(3))
    angle = math.sqrt(wx * wx + wy * wy + wz * wz)
    if angle < 1e-12:
        return np.array([[1.0, -wz, wy], [wz, 1.0, -wx], [-wy, wx, 1.0]])
    kx, ky, kz = wx / angle, wy / angle, wz / angle
    s, c1 = math.sin(angle), 1.0 - math.cos(angle)
    return np.array([[1.0 - c1 * (ky * ky + kz * kz), c1 * kx * ky - s * kz, c1 * kx * kz + s * ky],
                     [c1 * kx * ky + s * kz, 1.0 - c1 * (kx * kx + kz * kz), c1 * ky * kz - s * kx],
                     [c1 * kx * kz - s * ky, c1 * ky * kz + s * kx, 1.0 - c1 * (kx * kx + ky * ky)]])


def rotvec_from_rotation(R: np.ndarray) -> np.ndarray:
    """The axis-angle vector (3,) of R (3, 3), or (N, 3) of a stack (N, 3, 3); angle in [0, π].

    One matrix goes through its quaternion. A stack is done at once from R's antisymmetric part
    v = sin θ · axis and cos θ = (tr R − 1) / 2, which atan2 turns into θ accurately over the
    whole range, except near π, where v vanishes and its direction blurs: those go through
    the quaternion too (both agree to about 1e-13)."""
    R = np.asarray(R, dtype=np.float64)
    if R.ndim == 2:
        q = quat_from_rotation(R)
        if q[3] < 0:
            q = -q
        s = float(np.linalg.norm(q[:3]))
        if s < 1e-12:
            return 2.0 * q[:3]
        return q[:3] / s * 2.0 * np.arctan2(s, q[3])
    v = 0.5 * np.stack((R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]), axis=1)
    sin = np.linalg.norm(v, axis=1)
    cos = 0.5 * (R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0)
    theta = np.arctan2(sin, cos)
    # θ / sin θ -> 1 at the identity (the guard only avoids 0 / 0)
    out = v * np.where(sin > 0.0, theta / np.where(sin > 0.0, sin, 1.0), 1.0)[:, None]
    for i in np.flatnonzero((sin < 1e-3) & (cos < 0.0)):
        out[i] = rotvec_from_rotation(R[i])
    return out


def quat_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (qx, qy, qz, qw), scalar last, of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    trace = np.trace(R)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0, 0.0, 0.0, (R[k, j] - R[j, k]) / s]
        q[i] = s / 4
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def rotation_from_quat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = normalize(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The 4x4 matrix of rotation R and translation t."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return transform(R.T, -R.T @ t)


def matrix_from_pose7(pose: np.ndarray) -> np.ndarray:
    """4x4 matrix from the file format's seven numbers ``x, y, z, qx, qy, qz, qw``."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (7,) or not np.all(np.isfinite(p)) or np.linalg.norm(p[3:]) < 1e-9:
        raise ValueError(f"a pose is seven finite numbers x, y, z, qx, qy, qz, qw; got {pose!r}")
    return transform(rotation_from_quat(p[3:]), p[:3])


def pose7_from_matrix(T: np.ndarray) -> np.ndarray:
    """The seven numbers ``x, y, z, qx, qy, qz, qw`` of a 4x4 pose (qw >= 0)."""
    q = quat_from_rotation(T[:3, :3])
    if q[3] < 0:
        q = -q
    return np.concatenate((T[:3, 3], q))


def slerp(R0: np.ndarray, R1: np.ndarray, s: float) -> np.ndarray:
    """The rotation a fraction ``s`` of the way from R0 to R1 along the shortest arc."""
    return R0 @ rotation_from_rotvec(s * rotvec_from_rotation(R0.T @ R1))
