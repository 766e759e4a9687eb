"""warp.py's coarse map, compiled by numba: the knots projected through the Kannala-Brandt
model, then the Catmull-Rom cubics filled in and written in the form ``cv2.remap`` samples.

In numpy the same work was a projection, two matrix products and ``cv2.convertMaps``: a dozen
calls whose overheads cost about what the arithmetic did. Here the map is filled pixel row by
pixel row, each row a sum of four knot rows already interpolated along the width, a loop the
compiler vectorises. Plain IEEE arithmetic (no fastmath): the fixed-point map is exactly the
float map rounded to OpenCV's 1/32 px table.
"""

from __future__ import annotations

import numba
import numpy as np

from fvla.calibrate.camera_kernel import pixel
from fvla.render.rays_kernel import ray

# OpenCV's fixed-point remap tables (INTER_BITS, INTER_TAB_SIZE): 1/32 px sub-pixel steps.
INTER_BITS = 5
INTER_TAB_SIZE = 1 << INTER_BITS


@numba.njit(cache=True, nogil=True)
def project_knots(K: np.ndarray, D: np.ndarray, offsets: np.ndarray, ray_matrices: np.ndarray,
                  scale: float, knots: np.ndarray, theta_max: np.ndarray) -> None:
    """Fills knots (V, 2, n, n) float32 with each view's knot pixels (x then y, knot row by
    knot row) times ``scale``, and theta_max (V,) with the widest knot angle from the axis.
    offsets (n * n, 3) are the knots as (u - cx, v - cy, 1), ray_matrices (V, 3, 3) take them
    to rays (unnormalised: the projection depends on direction only)."""
    n = knots.shape[3]
    for v in range(ray_matrices.shape[0]):
        M = ray_matrices[v]
        widest = 0.0
        for p in range(offsets.shape[0]):
            x, y, z = ray(M, offsets, p)
            u, w, theta = pixel(x, y, z, K, D)
            knots[v, 0, p // n, p % n] = u * scale
            knots[v, 1, p // n, p % n] = w * scale
            widest = max(widest, theta)
        theta_max[v] = widest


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
def _fill_maps(knots: np.ndarray, cells: np.ndarray, height_weights: np.ndarray, width_weights_T: np.ndarray,
               out_a: np.ndarray, out_b: np.ndarray, fixed: bool) -> None:
    """Pixel row i of each view is the sum of knot rows cells[i] .. cells[i] + 3 (already
    interpolated along the width) weighted by height_weights[i] (H, 4), written into out_a,
    out_b (V, H, W) as floats or, with ``fixed``, in OpenCV's fixed-point form."""
    n, width = knots.shape[2], width_weights_T.shape[1]
    xs = np.empty((n, width), np.float32)
    ys = np.empty((n, width), np.float32)
    for v in range(knots.shape[0]):
        _along_width(knots[v, 0], width_weights_T, xs)
        _along_width(knots[v, 1], width_weights_T, ys)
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


def fill_float_maps(knots: np.ndarray, cells: np.ndarray, height_weights: np.ndarray,
                    width_weights_T: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> None:
    """map_x, map_y (V, H, W) float32 from knots (V, 2, n, n); cells (H,) and height_weights
    (H, 4) are the cubics along the height, width_weights_T (n, W) the dense Catmull-Rom matrix
    along the width."""
    _fill_maps(knots, cells, height_weights, width_weights_T, map_x, map_y, False)


def fill_fixed_maps(knots: np.ndarray, cells: np.ndarray, height_weights: np.ndarray,
                    width_weights_T: np.ndarray, map_xy: np.ndarray, map_frac: np.ndarray) -> None:
    """As :func:`fill_float_maps`, from knots scaled by INTER_TAB_SIZE, into OpenCV's
    fixed-point maps (what ``cv2.convertMaps(..., CV_16SC2)`` makes): map_xy (V, H, W) int32,
    the (H, W, 2) int16 integer pixels viewed as one little-endian int32 each (x low, y high),
    and map_frac (V, H, W) uint16, the 1/32 px sub-pixel step y * 32 + x. Each sample is
    rounded to the nearest step, ties to even, as OpenCV rounds: the same maps bit for bit."""
    _fill_maps(knots, cells, height_weights, width_weights_T, map_xy, map_frac, True)
