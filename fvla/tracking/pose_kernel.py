"""The pose refinement's Levenberg-Marquardt loop (pose.py's ``refine_pose``), compiled by numba:
a gripper's 4-24 corners make problems so small that in numpy each of the loop's array
operations cost more in calls than in arithmetic (about 0.5 ms a refinement; here a few µs).

The model is the Kannala-Brandt projection of calibrate/camera.py (θ = atan2(|(x, y)|, z), so
valid past 90°), its derivative as ``project_jacobian`` spells it out; the pose is perturbed on
the left, ``exp(δ) T`` with δ = (ω, v) in the camera frame."""

from __future__ import annotations

import math

import numba
import numpy as np

from fvla.calibrate.camera_kernel import pixel, radial


@numba.njit(cache=True, nogil=True)
def _residuals(points: np.ndarray, uv: np.ndarray, weights: np.ndarray, R: np.ndarray, t: np.ndarray,
               K: np.ndarray, D: np.ndarray, r: np.ndarray, p: np.ndarray, J: np.ndarray) -> None:
    """Fills r (2N,: weighted pixel residuals), p (N, 3: the points in the camera frame) and
    J (N, 2, 3: the weighted derivative of the pixels with respect to p)."""
    fx, k01, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    k1, k2, k3, k4 = D[0], D[1], D[2], D[3]
    for i in range(points.shape[0]):
        X = points[i]
        x = R[0, 0] * X[0] + R[0, 1] * X[1] + R[0, 2] * X[2] + t[0]
        y = R[1, 0] * X[0] + R[1, 1] * X[1] + R[1, 2] * X[2] + t[1]
        z = R[2, 0] * X[0] + R[2, 1] * X[1] + R[2, 2] * X[2] + t[2]
        p[i, 0], p[i, 1], p[i, 2] = x, y, z
        r2, _, theta, s = radial(x, y, z, D)
        rho2 = r2 + z * z
        t2 = theta * theta
        dtd = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        a = (dtd * z / rho2 - s) / r2
        b = -dtd / rho2
        ax, ay = a * x, a * y
        dmx0, dmx1, dmx2 = s + x * ax, x * ay, x * b
        dmy0, dmy1, dmy2 = y * ax, s + y * ay, y * b
        e0 = fx * (x * s) + k01 * (y * s) + cx - uv[i, 0]
        e1 = fy * (y * s) + cy - uv[i, 1]
        j00, j01, j02 = fx * dmx0 + k01 * dmy0, fx * dmx1 + k01 * dmy1, fx * dmx2 + k01 * dmy2
        j10, j11, j12 = fy * dmy0, fy * dmy1, fy * dmy2
        w = weights[i]
        r[2 * i] = w[0, 0] * e0 + w[0, 1] * e1
        r[2 * i + 1] = w[1, 0] * e0 + w[1, 1] * e1
        J[i, 0, 0] = w[0, 0] * j00 + w[0, 1] * j10
        J[i, 0, 1] = w[0, 0] * j01 + w[0, 1] * j11
        J[i, 0, 2] = w[0, 0] * j02 + w[0, 1] * j12
        J[i, 1, 0] = w[1, 0] * j00 + w[1, 1] * j10
        J[i, 1, 1] = w[1, 0] * j01 + w[1, 1] * j11
        J[i, 1, 2] = w[1, 0] * j02 + w[1, 1] * j12


@numba.njit(cache=True, nogil=True)
def _huber_cost(r: np.ndarray, huber_px: float) -> float:
    c = 0.0
    for v in r:
        a = abs(v)
        c += 0.5 * a * a if a <= huber_px else huber_px * (a - 0.5 * huber_px)
    return c


@numba.njit(cache=True, nogil=True)
def _rotation(w: np.ndarray) -> np.ndarray:
    """exp([w]x), through the unit quaternion (cos |w|/2, sin |w|/2 w/|w|): the same rotation
    as calibrate/se3.py's Rodrigues ``rotation_from_rotvec``."""
    angle = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    # sin(|w|/2) / |w|, by its series near 0
    k = 0.5 - angle * angle / 48.0 if angle < 1e-4 else math.sin(0.5 * angle) / angle
    qw, qx, qy, qz = math.cos(0.5 * angle), k * w[0], k * w[1], k * w[2]
    return np.array([[1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - qw * qz), 2.0 * (qx * qz + qw * qy)],
                     [2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz - qw * qx)],
                     [2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)]])


@numba.njit(cache=True, nogil=True)
def refine(points: np.ndarray, uv: np.ndarray, weights: np.ndarray, R0: np.ndarray, t0: np.ndarray,
           K: np.ndarray, D: np.ndarray, huber_px: float, iterations: int, step_tolerance: float
           ) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) refined from (R0, t0) on ``points`` (N, 3, the body's frame) seen at ``uv``
    (N, 2), each residual multiplied by its ``weights`` (N, 2, 2) first; Huber-weighted normal
    equations, λ from near Gauss-Newton, x10 per failed step (at most 10 a step). It stops once
    a step moves the pose by less than ``step_tolerance`` (radians, metres) or the cost stalls."""
    n = points.shape[0]
    R, t = R0.copy(), t0.copy()
    r, p, Jp = np.empty(2 * n), np.empty((n, 3)), np.empty((n, 2, 3))
    r_new, p_new, Jp_new = np.empty(2 * n), np.empty((n, 3)), np.empty((n, 2, 3))
    _residuals(points, uv, weights, R, t, K, D, r, p, Jp)
    c = _huber_cost(r, huber_px)
    lam = 1e-6
    J = np.empty((2 * n, 6))
    Jw = np.empty((2 * n, 6))
    A = np.empty((6, 6))
    for _ in range(iterations):
        for i in range(n):
            x, y, z = p[i, 0], p[i, 1], p[i, 2]
            for k in range(2):
                a0, a1, a2 = Jp[i, k, 0], Jp[i, k, 1], Jp[i, k, 2]
                row = 2 * i + k
                # d(uv)/dδ: the rotation part is a^T (-[p]x) = p x a for each row a of d(uv)/dp
                J[row, 0] = y * a2 - z * a1
                J[row, 1] = z * a0 - x * a2
                J[row, 2] = x * a1 - y * a0
                J[row, 3], J[row, 4], J[row, 5] = a0, a1, a2
                w = min(1.0, huber_px / max(abs(r[row]), 1e-12))
                for j in range(6):
                    Jw[row, j] = J[row, j] * w
        H = Jw.T @ J
        g = Jw.T @ r
        accepted = False
        converged = False
        for _ in range(10):
            A[:, :] = H
            for j in range(6):
                A[j, j] += lam * (H[j, j] + 1e-9)
            step = np.linalg.solve(A, -g)
            if np.max(np.abs(step)) < step_tolerance:
                return R, t  # converged: the step would move no corner
            dR = _rotation(step[:3])
            R_new = dR @ R
            t_new = dR @ t + step[3:]
            _residuals(points, uv, weights, R_new, t_new, K, D, r_new, p_new, Jp_new)
            c_new = _huber_cost(r_new, huber_px)
            if c_new < c:
                converged = c - c_new < 1e-5 * c
                R, t, c, lam = R_new, t_new, c_new, max(lam / 10, 1e-7)
                r, r_new = r_new, r
                p, p_new = p_new, p
                Jp, Jp_new = Jp_new, Jp
                accepted = True
                break
            lam *= 10
        if not accepted or converged:
            break
    return R, t


@numba.njit(cache=True, nogil=True)
def tag_rms(poses: np.ndarray, points: np.ndarray, uv: np.ndarray, centres: np.ndarray, normals: np.ndarray,
            K: np.ndarray, D: np.ndarray, theta_max: float) -> np.ndarray:
    """(C, n) RMS corner error of each of n tags (``points``, ``uv``: 4 corners each, stacked)
    under each of C ``poses`` (C, 4, 4); inf for a tag with a corner at the origin, outside the
    field (θ > ``theta_max``) or off to infinity, or whose front faces away from the lens."""
    n = centres.shape[0]
    out = np.empty((poses.shape[0], n))
    for c in range(poses.shape[0]):
        R = poses[c, :3, :3]
        t = poses[c, :3, 3]
        for m in range(n):
            facing = 0.0
            for j in range(3):
                centre = R[j, 0] * centres[m, 0] + R[j, 1] * centres[m, 1] + R[j, 2] * centres[m, 2] + t[j]
                normal = R[j, 0] * normals[m, 0] + R[j, 1] * normals[m, 1] + R[j, 2] * normals[m, 2]
                facing += centre * normal
            bad = facing >= 0.0
            err = 0.0
            for q in range(4 * m, 4 * m + 4):
                X = points[q]
                x = R[0, 0] * X[0] + R[0, 1] * X[1] + R[0, 2] * X[2] + t[0]
                y = R[1, 0] * X[0] + R[1, 1] * X[1] + R[1, 2] * X[2] + t[1]
                z = R[2, 0] * X[0] + R[2, 1] * X[1] + R[2, 2] * X[2] + t[2]
                u, v, theta = pixel(x, y, z, K, D)
                if not (theta <= theta_max + 1e-12 and (x * x + y * y > 0.0 or z > 0.0)
                        and math.isfinite(u) and math.isfinite(v)):
                    bad = True
                err += (u - uv[q, 0]) ** 2 + (v - uv[q, 1]) ** 2
            out[c, m] = math.inf if bad else math.sqrt(err / 4.0)
    return out
