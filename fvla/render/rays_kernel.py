"""The local views' token rays, compiled by numba: one call where numpy took a dozen, each of
which costs several times its arithmetic on a core that has waited a control period (0.35 to
0.21 ms for an observation's two views there, measured after 30 ms asleep)."""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def ray_matrix(rotation: np.ndarray, focal_px: float, M: np.ndarray) -> None:
    """Fills M (3, 3) with U diag(1/f, 1/f, 1), U the view's rotation: it takes a pixel's
    offset from the principal point, (u - cx, v - cy, 1), to the pixel's ray."""
    inverse_focal = 1.0 / focal_px
    for i in range(3):
        M[i, 0] = rotation[i, 0] * inverse_focal
        M[i, 1] = rotation[i, 1] * inverse_focal
        M[i, 2] = rotation[i, 2]


@numba.njit(cache=True, inline="always")
def ray(M: np.ndarray, offsets: np.ndarray, p: int) -> tuple[float, float, float]:
    """The (unnormalised) ray M @ offsets[p] of pixel offset p, (u - cx, v - cy, 1), in a view."""
    a, b, c = offsets[p, 0], offsets[p, 1], offsets[p, 2]
    return (M[0, 0] * a + M[0, 1] * b + M[0, 2] * c, M[1, 0] * a + M[1, 1] * b + M[1, 2] * c,
            M[2, 0] * a + M[2, 1] * b + M[2, 2] * c)


@numba.njit(cache=True, nogil=True)
def token_rays(offsets: np.ndarray, rotations: np.ndarray, focals_px: np.ndarray, cos_theta_max: float,
               rays: np.ndarray, valid: np.ndarray) -> None:
    """Fills rays (V, T, 3) with the unit rays of the tokens at ``offsets`` (T, 3: (u - cx,
    v - cy, 1)) in each view (rotations (V, 3, 3) and focals (V,), ``views.view_frames``), and
    valid (V, T) with whether each lies inside the valid field (z = cos θ >= cos θmax)."""
    M = np.empty((3, 3))
    for v in range(rotations.shape[0]):
        ray_matrix(rotations[v], focals_px[v], M)
        for t in range(offsets.shape[0]):
            x, y, z = ray(M, offsets, t)
            norm = math.sqrt(x * x + y * y + z * z)
            rays[v, t, 0], rays[v, t, 1], rays[v, t, 2] = x / norm, y / norm, z / norm
            valid[v, t] = z / norm >= cos_theta_max
