"""The shared global/local renderer on the CPU (numpy + OpenCV).

One fisheye frame becomes the policy's observation: the global view (the whole frame resized),
one perspective local view per requested direction (the paper's Eq. 1, one inverse warp that
crops and removes the distortion together), and a unit ray in the camera frame for every visual
token of every view, so that the ray encoding can tell where each token looks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import cv2
import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.errors import FvlaError
from fvla.render.config import RenderConfig
from fvla.render.rays_kernel import token_rays
from fvla.render.views import GlobalLayout, VirtualView, centred_pixels, token_centres_px, view_frames
from fvla.render.warp import fixed_point_maps, source_maps


@dataclass(frozen=True, eq=False)
class Observation:
    """What the policy sees of one frame; views and rays in the same order, global first."""

    global_image: np.ndarray  # (S, S, C) uint8
    local_images: tuple[np.ndarray, ...]  # n x (S, S, C) uint8
    views: tuple[VirtualView, ...]  # the n local views' geometry
    token_rays_cam: np.ndarray  # (1 + n, T, 3) unit rays, camera frame; T = (S / patch)²
    token_valid: np.ndarray  # (1 + n, T) bool: the token's ray lies inside the valid field


class Renderer:
    """Renders views of frames from one calibrated fisheye; caches what does not move."""

    def __init__(self, camera: FisheyeCamera, config: RenderConfig = RenderConfig()) -> None:
        self.camera = camera
        self.config = config
        size = config.view_size_px
        self.global_layout = GlobalLayout.fit(camera.width, camera.height, size, config.global_fit)
        centres = token_centres_px(size, size, config.patch_px)
        sources = self.global_to_source_px(centres)
        rays, valid = camera.unproject(sources)
        self.global_token_rays_cam = rays
        self.global_token_valid = valid & self.global_layout.shows(centres) & camera.in_image(sources)
        self._field_inside_image = camera.field_inside_image()
        self._cos_theta_max = math.cos(camera.theta_max_rad)

    # -- the global view -------------------------------------------------------------------

    def global_to_source_px(self, g_px: np.ndarray) -> np.ndarray:
        """Global-view pixel coordinates (..., 2) to the fisheye pixels they sample."""
        return self.global_layout.to_source_px(g_px)

    def source_to_global_px(self, src_px: np.ndarray) -> np.ndarray:
        return self.global_layout.from_source_px(src_px)

    def global_view(self, image: np.ndarray) -> np.ndarray:
        """The whole frame resized to S x S (a non-square one kept to its aspect between black
        bars unless ``global_fit="stretch"``): bilinear as in the paper, or area-averaged."""
        self.check_image(image)
        layout = self.global_layout
        interpolation = cv2.INTER_AREA if self.config.global_filter == "area" else cv2.INTER_LINEAR
        resized = cv2.resize(image, (layout.width_px, layout.height_px), interpolation=interpolation)
        if layout.fills_view:
            return resized
        view = np.zeros((layout.size_px, layout.size_px, *image.shape[2:]), dtype=image.dtype)
        view[layout.y0_px:layout.y0_px + layout.height_px, layout.x0_px:layout.x0_px + layout.width_px] = resized
        return view

    # -- local views -----------------------------------------------------------------------

    def local_view(self, image: np.ndarray, view: VirtualView) -> np.ndarray:
        """Sample the view bilinearly from the frame; pixels whose rays leave the valid field
        or the image are black."""
        return self.local_views(image, [view])[0]

    def local_views(self, image: np.ndarray, views: Sequence[VirtualView]) -> tuple[np.ndarray, ...]:
        """:meth:`local_view` of views of one size, their maps made together. A grey frame is
        sampled from float maps, a colour one from fixed-point maps (samples on a 1/32 px
        grid, :func:`~fvla.render.warp.fixed_point_maps`): OpenCV 5's ``cv2.remap`` samples
        float maps exactly and, on one channel, in two thirds of the time, but on three it
        takes longer than from fixed-point maps (see :func:`remap_grid_steps`)."""
        self.check_image(image)
        if not views:
            return ()
        if _channels(image) == 1:
            maps = zip(*source_maps(self.camera, views, self.config))
        else:
            maps = zip(*fixed_point_maps(self.camera, views, self.config))
        return tuple(_sample(image, a, b) for a, b in maps)

    def local_view_of_images(self, images: Sequence[np.ndarray], view: VirtualView) -> tuple[np.ndarray, ...]:
        """:meth:`local_view` of several grey images of this camera (a frame and the scene behind
        it: :mod:`fvla.tracking.background`), the view's map made once."""
        for image in images:
            self.check_image(image)
            if _channels(image) != 1:
                raise FvlaError("local_view_of_images samples grey images only")
        a, b = next(zip(*source_maps(self.camera, [view], self.config)))
        return tuple(_sample(image, a, b) for image in images)

    def local_token_rays(self, view: VirtualView) -> tuple[np.ndarray, np.ndarray]:
        """(T, 3) rays of the view's token centres and whether each is inside the valid field."""
        rays, valid = self.views_token_rays([view])
        return rays[0], valid[0]

    def views_token_rays(self, views: Sequence[VirtualView]) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`local_token_rays` of views of one size, (V, T, 3) and (V, T), in one pass."""
        offsets = token_offsets(views[0].width_px, views[0].height_px, self.config.patch_px)
        rays, valid = np.empty((len(views), len(offsets), 3)), np.empty((len(views), len(offsets)), bool)
        token_rays(offsets, *view_frames(views), self._cos_theta_max, rays, valid)
        if not self._field_inside_image:  # the sensor crops the image circle: rays off it see nothing
            valid &= self.camera.in_image(self.camera.project(rays)[0])
        return rays, valid

    # -- the observation -------------------------------------------------------------------

    def observe(self, image: np.ndarray, views: Sequence[VirtualView]) -> Observation:
        """Global view, one local view per entry of ``views``, and every token's ray."""
        for view in views:
            if (view.width_px, view.height_px) != (self.config.view_size_px,) * 2:
                raise FvlaError(
                    f"local views must be {self.config.view_size_px}x{self.config.view_size_px} "
                    f"like the global view, got {view.width_px}x{view.height_px}"
                )
        global_image = self.global_view(image)
        local_images = self.local_views(image, views)
        rays = np.empty((1 + len(views), *self.global_token_rays_cam.shape))
        valid = np.empty((1 + len(views), len(self.global_token_valid)), bool)
        rays[0], valid[0] = self.global_token_rays_cam, self.global_token_valid
        if views:
            rays[1:], valid[1:] = self.views_token_rays(views)
        return Observation(global_image, local_images, tuple(views), rays, valid)

    def warm_up(self) -> None:
        """Render a blank frame's observation in grey and colour: compiles the map kernels (numba;
        after the first run on a machine, loaded from its cache in a fraction of a second) and
        fills the caches, so that a real-time loop's first tick does not pay for them."""
        size = self.config.view_size_px
        view = VirtualView.from_fov(np.array([0.0, 0.0, 1.0]), self.config.nominal_fov_deg, size, size)
        shape = (self.camera.height, self.camera.width)
        for frame in (np.zeros(shape, np.uint8), np.zeros((*shape, 3), np.uint8)):
            self.observe(frame, [view])

    def check_image(self, image: np.ndarray) -> None:
        if not isinstance(image, np.ndarray) or image.ndim not in (2, 3):
            raise FvlaError(f"expected an image array (H, W) or (H, W, C), got {type(image).__name__}")
        self.camera.check_image_size(image.shape[1], image.shape[0])


@lru_cache(maxsize=16)
def token_offsets(width_px: int, height_px: int, patch_px: int) -> np.ndarray:
    """(T, 3) a view's token centres as (u - cx, v - cy, 1), for
    :func:`~fvla.render.rays_kernel.ray`; read-only."""
    offsets = centred_pixels(token_centres_px(width_px, height_px, patch_px), width_px, height_px)
    offsets.setflags(write=False)
    return offsets


def _channels(image: np.ndarray) -> int:
    return 1 if image.ndim == 2 else image.shape[2]


def _sample(image: np.ndarray, map_a: np.ndarray, map_b: np.ndarray) -> np.ndarray:
    """A view sampled bilinearly through its source maps, black where they leave the image."""
    return cv2.remap(image, map_a, map_b, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def remap_grid_steps(channels: int) -> int:
    """The grid :meth:`Renderer.local_views` puts its samples on, in steps a pixel, for a frame
    of ``channels`` channels: 0 where they fall exactly where the map says. Colour frames go
    through fixed-point maps (OpenCV's 32-step table, INTER_TAB_SIZE); grey ones through float
    maps, which OpenCV 5 samples exactly and OpenCV 4 snaps to that table."""
    return _float_map_steps() if channels == 1 else 32


@lru_cache(maxsize=1)
def _float_map_steps() -> int:
    """An edge sampled 1/64 px past its dark side: exact bilinear weights give 255/64, about
    4 grey levels; a 1/32 px grid, 0 or 8."""
    edge = np.zeros((2, 8), np.uint8)
    edge[:, 4:] = 255
    x, y = np.full((1, 1), 3 + 1 / 64, np.float32), np.zeros((1, 1), np.float32)
    return 0 if int(cv2.remap(edge, x, y, cv2.INTER_LINEAR)[0, 0]) == 4 else 32
