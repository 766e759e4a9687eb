"""warp.py's coarse map, compiled by numba: the knots projected through the Kannala-Brandt
model, then the Catmull-Rom cubics filled in and written in the form ``cv2.remap`` samples.

In numpy the same work was a projection, two matrix products and ``cv2.convertMaps``: a dozen
calls whose overheads cost about what the arithmetic did. Here it is one call: the knots are
projected, then the map is filled pixel row by pixel row, each row a sum of four knot rows
already interpolated along the width, a loop the compiler vectorises. Plain IEEE arithmetic (no
fastmath): the fixed-point map is exactly the float map rounded to OpenCV's 1/32 px table.
"""

from __future__ import annotations

import numba
import numpy as np

from fvla.calibrate.camera_kernel import pixel
from fvla.render.rays_kernel import ray, ray_matrix

# OpenCV's fixed-point remap tables (INTER_BITS, INTER_TAB_SIZE): 1/32 px sub-pixel steps.
INTER_BITS = 5
INTER_TAB_SIZE = 1 << INTER_BITS


@numba.njit(cache=True, inline="always")
def _project_knots(K: np.ndarray, D: np.ndarray, offsets: np.ndarray, rotation: np.ndarray, focal_px: float,
                   scale: float, knots: np.ndarray) -> float:
    """Fills knots (2, n, n) float32 with a view's knot pixels (x then y, knot row by knot row)
    times ``scale``; returns the widest knot angle from the axis. offsets (n * n, 3) are the
    knots as (u - cx, v - cy, 1)."""
    n = knots.shape[2]
    M = np.empty((3, 3))
    ray_matrix(rotation, focal_px, M)
    widest = 0.0
    for p in range(offsets.shape[0]):
        x, y, z = ray(M, offsets, p)  # unnormalised: the projection depends on direction only
        u, w, theta = pixel(x, y, z, K, D)
        knots[0, p // n, p % n] = u * scale
        knots[1, p // n, p % n] = w * scale
        widest = max(widest, theta)
    return widest


@numba.njit(cache=True, inline="always")
def _along_width(knots: np.ndarray, width_weights_T: np.ndarray, out: np.ndarray) -> None:
    """out (n, W) = knots (n, n) @ width_weights_T (n, W): every knot row interpolated at every
    pixel column."""
    out[:] = 0.0
    for r in range(knots.shape[0]):
        row = out[r]
        for k in range(knots.shape[1]):
            value = knots[r, k]
            weights = width_weights_T[k]
            for j in range(row.shape[0]):
                row[j] += value * weights[j]


@numba.njit(cache=True, inline="always")
def _store_float(out_x: np.ndarray, out_y: np.ndarray, j: int, x: float, y: float) -> None:
    out_x[j] = x
    out_y[j] = y


@numba.njit(cache=True, inline="always")
def _store_fixed(out_xy: np.ndarray, out_frac: np.ndarray, j: int, x: float, y: float) -> None:
    """x, y in table steps: OpenCV's integer pixels and 1/32 px step, as convertMaps writes them."""
    ix, iy = np.int32(np.rint(x)), np.int32(np.rint(y))
    bits, mask = np.int32(INTER_BITS), np.int32(INTER_TAB_SIZE - 1)
    out_xy[j] = ((ix >> bits) & np.int32(0xFFFF)) | ((iy >> bits) << np.int32(16))
    out_frac[j] = ((iy & mask) << bits) | (ix & mask)


@numba.njit(cache=True, nogil=True)
def fill_maps(K: np.ndarray, D: np.ndarray, offsets: np.ndarray, rotations: np.ndarray, focals_px: np.ndarray,
              scale: float, cells: np.ndarray, height_weights: np.ndarray, width_weights_T: np.ndarray,
              out_a: np.ndarray, out_b: np.ndarray, fixed: bool, theta_max: np.ndarray) -> None:
    """The maps of V views of one size (rotations (V, 3, 3), focals (V,): ``views.view_frames``)
    from their knots at ``offsets`` (n * n, 3: (u - cx, v - cy, 1)) projected through the model
    (K, D): theta_max (V,) gets each view's widest knot angle from the axis.

    Pixel row i of a view is the sum of knot rows cells[i] .. cells[i] + 3 (already interpolated
    along the width: width_weights_T (n, W), the dense Catmull-Rom matrix, transposed) weighted
    by height_weights[i] (H, 4), written into out_a, out_b (V, H, W) as float32 x and y or, with
    ``fixed`` (knots scaled by INTER_TAB_SIZE), in OpenCV's fixed-point form, what
    ``cv2.convertMaps(..., CV_16SC2)`` makes: out_a int32, each pixel's (x, y) int16 integer
    pixels viewed as one little-endian int32 (x low, y high), and out_b uint16, the 1/32 px
    sub-pixel step y * 32 + x, rounded to the nearest step, ties to even, as OpenCV rounds: the
    same maps bit for bit."""
    n, width = width_weights_T.shape[0], width_weights_T.shape[1]
    knots = np.empty((2, n, n), np.float32)
    xs = np.empty((n, width), np.float32)
    ys = np.empty((n, width), np.float32)
    for v in range(rotations.shape[0]):
        theta_max[v] = _project_knots(K, D, offsets, rotations[v], focals_px[v], scale, knots)
        _along_width(knots[0], width_weights_T, xs)
        _along_width(knots[1], width_weights_T, ys)
        for i in range(cells.shape[0]):
            c = cells[i]
            w0, w1, w2, w3 = height_weights[i, 0], height_weights[i, 1], height_weights[i, 2], height_weights[i, 3]
            x0, x1, x2, x3 = xs[c], xs[c + 1], xs[c + 2], xs[c + 3]
            y0, y1, y2, y3 = ys[c], ys[c + 1], ys[c + 2], ys[c + 3]
            row_a, row_b = out_a[v, i], out_b[v, i]
            if fixed:
                for j in range(width):
                    _store_fixed(row_a, row_b, j, w0 * x0[j] + w1 * x1[j] + w2 * x2[j] + w3 * x3[j],
                                 w0 * y0[j] + w1 * y1[j] + w2 * y2[j] + w3 * y3[j])
            else:
                for j in range(width):
                    _store_float(row_a, row_b, j, w0 * x0[j] + w1 * x1[j] + w2 * x2[j] + w3 * x3[j],
                                 w0 * y0[j] + w1 * y1[j] + w2 * y2[j] + w3 * y3[j])
