"""The inverse warp of a local view: for every output pixel u, the source pixel
m(u) = P(r(u)) in the fisheye image (the paper's Eq. 1).

Projecting every pixel's ray costs more than sampling the image, and the map is smooth, so it
is computed exactly on a coarse grid of knots (one extra "ghost" knot beyond each edge) and
filled in with separable Catmull-Rom cubics (compiled: warp_kernel.py). The knots are spaced
by angle (4° by default), since the cubic's error grows with the angle a cell spans; against
the exact per-pixel map this errs by under 0.05 px for views up to about 86° wide (the tests
and ``fvla-render bench`` measure it); wider views use the exact map.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Sequence

import cv2
import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.render.config import RenderConfig
from fvla.render.views import VirtualView, centred_pixels, pixel_grid, view_frames
from fvla.render.warp_kernel import INTER_TAB_SIZE, fill_maps

# Where a ray falls outside the valid field the map points here: off the image, so the
# sampler's constant border (black) fills the pixel.
OUTSIDE_PX = -64.0


def knot_coordinates(n_px: int, knots: int) -> np.ndarray:
    """Pixel coordinates of the knots along one axis, ghost knots included (knots + 2)."""
    spacing = (n_px - 1) / (knots - 1)
    return np.arange(-1, knots + 1, dtype=np.float64) * spacing


@lru_cache(maxsize=64)
def knot_offsets(width_px: int, height_px: int, knots: int) -> np.ndarray:
    """(n * n, 3) knots as (u - cx, v - cy, 1), row by row, for a view of this size (n =
    knots + 2), as the compiled kernels take them to their rays (``rays_kernel.ray``)."""
    u, v = np.meshgrid(knot_coordinates(width_px, knots), knot_coordinates(height_px, knots))
    offsets = centred_pixels(np.stack((u, v), axis=-1), width_px, height_px).reshape(-1, 3)
    offsets.setflags(write=False)
    return offsets


@lru_cache(maxsize=32)
def catmull_rom_cells(n_px: int, knots: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel i's cubic: the first of its four knots (a column of the (knots + 2) ghost-padded
    grid), (n_px,) int32, and their weights, (n_px, 4) float32."""
    spacing = (n_px - 1) / (knots - 1)
    t = np.arange(n_px, dtype=np.float64) / spacing
    cell = np.clip(np.floor(t).astype(np.int32), 0, knots - 2)  # knot k sits in column k + 1
    f = t - cell
    f2, f3 = f * f, f * f * f
    weights = np.stack((
        (-f3 + 2 * f2 - f) / 2,
        (3 * f3 - 5 * f2 + 2) / 2,
        (-3 * f3 + 4 * f2 + f) / 2,
        (f3 - f2) / 2,
    ), axis=-1).astype(np.float32)
    cell.setflags(write=False)
    weights.setflags(write=False)
    return cell, weights


@lru_cache(maxsize=32)
def catmull_rom_matrix_T(n_px: int, knots: int) -> np.ndarray:
    """(knots + 2, n_px) float32 weights: column i interpolates the knot values at pixel i."""
    cell, weights = catmull_rom_cells(n_px, knots)
    W = np.zeros((knots + 2, n_px), np.float32)
    W[cell[:, None] + np.arange(4), np.arange(n_px)[:, None]] = weights
    W.setflags(write=False)
    return W


def exact_source_map(camera: FisheyeCamera, view: VirtualView) -> np.ndarray:
    """The per-pixel map (H, W, 2), float64, the reference the coarse map is measured
    against; pixels outside the valid field point off-image."""
    uv, valid = camera.project(view.pixel_rays_cam())
    uv[~valid] = OUTSIDE_PX
    return uv


def knots_for_view(view: VirtualView, knot_step_deg: float) -> int:
    """Knots per side so that neighbouring knots are at most ``knot_step_deg`` apart."""
    span_deg = max(view.hfov_deg, math.degrees(2.0 * math.atan(view.height_px / (2.0 * view.focal_px))))
    return max(4, math.ceil(span_deg / knot_step_deg) + 1)


def source_map(camera: FisheyeCamera, view: VirtualView,
               config: RenderConfig = RenderConfig()) -> tuple[np.ndarray, np.ndarray]:
    """The view's source-pixel map as two (H, W) float32 arrays (x, y), for ``cv2.remap``."""
    map_x, map_y = source_maps(camera, [view], config)
    return map_x[0], map_y[0]


def source_maps(camera: FisheyeCamera, views: Sequence[VirtualView],
                config: RenderConfig = RenderConfig()) -> tuple[np.ndarray, np.ndarray]:
    """The maps of several views of one size, (V, H, W) float32 x and y, in one pass: their
    knots are projected and filled in by one compiled call, so a second view costs its
    arithmetic, not a second round of calls (which cost more than the arithmetic on a core
    that has just woken, as a control loop's does every period).

    The views share the knot grid the widest of them needs (a finer grid only lowers the
    error). Views wider than about 86° (f < ``config.exact_map_min_focal_px`` at 224 px) bend
    the map too hard at their corners for the cubics, and get the exact per-pixel map instead.
    """
    shape = _maps_shape(views)
    map_x, map_y = np.empty(shape, np.float32), np.empty(shape, np.float32)
    exact, near_rim = _fill_coarse_maps(camera, views, config, map_x, map_y, fixed=False)
    for k, view in enumerate(views):
        if exact[k]:
            uv = exact_source_map(camera, view)
            map_x[k], map_y[k] = uv[..., 0], uv[..., 1]
        elif near_rim[k]:
            outside = view_cos_theta(view) < math.cos(camera.theta_max_rad)
            map_x[k][outside] = OUTSIDE_PX
            map_y[k][outside] = OUTSIDE_PX
    return map_x, map_y


def fixed_point_maps(camera: FisheyeCamera, views: Sequence[VirtualView],
                     config: RenderConfig = RenderConfig()) -> tuple[np.ndarray, np.ndarray]:
    """:func:`source_maps` in OpenCV's fixed-point form, as ``cv2.convertMaps(map_x, map_y,
    CV_16SC2)`` makes it but without the float maps in between: (V, H, W, 2) int16 integer
    pixels and (V, H, W) uint16 sub-pixel steps (1/32 px), which ``cv2.remap`` samples a colour
    frame faster from than from float maps."""
    shape = _maps_shape(views)
    map_xy, map_frac = np.empty((*shape, 2), np.int16), np.empty(shape, np.uint16)
    # each pixel's two int16 as one int32 (little-endian, as on every platform numba runs on)
    exact, near_rim = _fill_coarse_maps(camera, views, config, map_xy.view(np.int32).reshape(shape), map_frac,
                                        fixed=True)
    for k, view in enumerate(views):
        if exact[k]:
            uv = exact_source_map(camera, view).astype(np.float32)
            map_xy[k], map_frac[k] = cv2.convertMaps(uv[..., 0], uv[..., 1], cv2.CV_16SC2)
        elif near_rim[k]:
            outside = view_cos_theta(view) < math.cos(camera.theta_max_rad)
            map_xy[k][outside] = OUTSIDE_PX
            map_frac[k][outside] = 0
    return map_xy, map_frac


def _maps_shape(views: Sequence[VirtualView]) -> tuple[int, int, int]:
    if not views:
        raise ValueError("source maps need at least one view")
    width_px, height_px = views[0].width_px, views[0].height_px
    if any((v.width_px, v.height_px) != (width_px, height_px) for v in views):
        raise ValueError("source maps take views of one size; group the views by size")
    return len(views), height_px, width_px


def _fill_coarse_maps(camera: FisheyeCamera, views: Sequence[VirtualView], config: RenderConfig,
                      out_a: np.ndarray, out_b: np.ndarray, fixed: bool) -> tuple[list[bool], np.ndarray]:
    """Fills out_a, out_b (``warp_kernel.fill_maps``'s float or fixed-point form) with the views'
    coarse maps; returns which views are too wide for the cubics (their maps are to be replaced
    by the exact one) and which reach near the valid field's edge (their pixels are to be
    tested one by one)."""
    step_deg = config.map_knot_step_deg
    exact = [v.focal_px < config.exact_map_min_focal_px for v in views]
    n_knots = max([knots_for_view(v, step_deg) for v, e in zip(views, exact) if not e], default=4)
    width_px, height_px = views[0].width_px, views[0].height_px
    theta_max = np.empty(len(views))
    # knot pixels in float32 are exact to about 5e-4 px on a 2000 px frame, a hundredth of
    # what the cubics may err
    fill_maps(camera.K, camera.D, knot_offsets(width_px, height_px, n_knots), *view_frames(views),
              float(INTER_TAB_SIZE) if fixed else 1.0, *catmull_rom_cells(height_px, n_knots),
              catmull_rom_matrix_T(width_px, n_knots), out_a, out_b, fixed, theta_max)
    # No pixel lies more than a knot spacing's angle further out than its nearest knots.
    near_rim = theta_max > camera.theta_max_rad - 2.0 * math.radians(step_deg)
    return exact, near_rim


def view_cos_theta(view: VirtualView) -> np.ndarray:
    """cos of each output pixel's angle from the fisheye's optical axis, (H, W)."""
    grid = pixel_grid(view.width_px, view.height_px)
    c = [(view.width_px - 1) / 2.0, (view.height_px - 1) / 2.0]
    xy = (grid - c) / view.focal_px
    row = view.R_cam_view[2]  # z of U ū, and |U ū| = |ū|
    z = xy[..., 0] * row[0] + xy[..., 1] * row[1] + row[2]
    return z / np.sqrt(xy[..., 0] ** 2 + xy[..., 1] ** 2 + 1.0)
