"""The inverse warp of a local view: for every output pixel u, the source pixel
m(u) = P(r(u)) in the fisheye image (the paper's Eq. 1).

Projecting every pixel's ray costs more than sampling the image, and the map is smooth, so it
is computed exactly on a coarse grid of knots (one extra "ghost" knot beyond each edge) and
filled in with separable Catmull-Rom cubics: a few small matrix products. The knots are spaced
by angle (4° by default), since the cubic's error grows with the angle a cell spans; against
the exact per-pixel map this errs by under 0.05 px for views up to about 86° wide (the tests
and ``fvla-render bench`` measure it); wider views use the exact map.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Sequence

import numpy as np

from fvla.calibrate.camera import FisheyeCamera, project_kannala_brandt
from fvla.render.config import RenderConfig
from fvla.render.views import VirtualView, centred_pixels, pixel_grid, ray_matrices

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
    knots + 2): :func:`~fvla.render.views.ray_matrices` takes them to their rays."""
    u, v = np.meshgrid(knot_coordinates(width_px, knots), knot_coordinates(height_px, knots))
    offsets = centred_pixels(np.stack((u, v), axis=-1), width_px, height_px).reshape(-1, 3)
    offsets.setflags(write=False)
    return offsets


@lru_cache(maxsize=32)
def catmull_rom_matrix(n_px: int, knots: int) -> np.ndarray:
    """(n_px, knots + 2) weights: row i interpolates the knot values at pixel i."""
    spacing = (n_px - 1) / (knots - 1)
    t = np.arange(n_px, dtype=np.float64) / spacing
    cell = np.clip(np.floor(t).astype(int), 0, knots - 2)
    f = t - cell
    f2, f3 = f * f, f * f * f
    weights = np.stack((
        (-f3 + 2 * f2 - f) / 2,
        (3 * f3 - 5 * f2 + 2) / 2,
        (-3 * f3 + 4 * f2 + f) / 2,
        (f3 - f2) / 2,
    ), axis=-1)
    W = np.zeros((n_px, knots + 2))
    rows = np.arange(n_px)[:, None]
    W[rows, cell[:, None] + np.arange(4)] = weights  # knot k sits in column k + 1
    W = W.astype(np.float32)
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
    knots are projected together and filled in by one pair of matrix products, so a second
    view costs its arithmetic, not a second round of numpy calls (which cost more than the
    arithmetic on a core that has just woken, as a control loop's does every period). The x
    maps are one contiguous block and the y maps another.

    The views share the knot grid the widest of them needs (a finer grid only lowers the
    error). Views wider than about 86° (f < ``config.exact_map_min_focal_px`` at 224 px) bend
    the map too hard at their corners for the cubics, and get the exact per-pixel map instead.
    """
    if not views:
        raise ValueError("source_maps needs at least one view")
    width_px, height_px = views[0].width_px, views[0].height_px
    if any((v.width_px, v.height_px) != (width_px, height_px) for v in views):
        raise ValueError("source_maps takes views of one size; group the views by size")
    step_deg = config.map_knot_step_deg
    exact = [v.focal_px < config.exact_map_min_focal_px for v in views]
    knots = max([knots_for_view(v, step_deg) for v, e in zip(views, exact) if not e], default=4)
    n, n_views = knots + 2, len(views)
    # Unnormalised rays suffice: the projection depends on direction only. The model is called
    # bare (no validity mask): the valid-field test below is per pixel.
    knot_rays = knot_offsets(width_px, height_px, knots) @ ray_matrices(views).transpose(0, 2, 1)
    knot_px, knot_theta = project_kannala_brandt(camera.K, camera.D, knot_rays)
    # float32 products are four times faster, and exact to about 5e-4 px on a 2000 px frame,
    # a hundredth of what the cubics may err.
    knot_xy = knot_px.astype(np.float32).reshape(n_views, n, n, 2)
    # Columns ordered (x or y, view, knot column): one product along the view's height...
    rows = catmull_rom_matrix(height_px, knots) @ knot_xy.transpose(1, 3, 0, 2).reshape(n, 2 * n_views * n)
    # ...and one along its width, each (x or y, view)'s rows stacked below the last.
    stacked = rows.reshape(height_px, 2 * n_views, n).transpose(1, 0, 2).reshape(-1, n)
    both = (stacked @ catmull_rom_matrix(width_px, knots).T).reshape(2 * n_views, height_px, width_px)
    map_x, map_y = both[:n_views], both[n_views:]

    for k, view in enumerate(views):
        if exact[k]:
            uv = exact_source_map(camera, view)
            map_x[k], map_y[k] = uv[..., 0], uv[..., 1]
        # Only views that reach near the rim need the per-pixel test: no pixel lies more than a
        # knot spacing's angle further out than its nearest knots.
        elif knot_theta[k].max() > camera.theta_max_rad - 2.0 * math.radians(step_deg):
            outside = view_cos_theta(view) < math.cos(camera.theta_max_rad)
            map_x[k][outside] = OUTSIDE_PX
            map_y[k][outside] = OUTSIDE_PX
    return map_x, map_y


def view_cos_theta(view: VirtualView) -> np.ndarray:
    """cos of each output pixel's angle from the fisheye's optical axis, (H, W)."""
    grid = pixel_grid(view.width_px, view.height_px)
    c = [(view.width_px - 1) / 2.0, (view.height_px - 1) / 2.0]
    xy = (grid - c) / view.focal_px
    row = view.R_cam_view[2]  # z of U ū, and |U ū| = |ū|
    z = xy[..., 0] * row[0] + xy[..., 1] * row[1] + row[2]
    return z / np.sqrt(xy[..., 0] ** 2 + xy[..., 1] ** 2 + 1.0)
