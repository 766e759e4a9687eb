"""The renderer's batched torch path: many frames and views in one ``grid_sample`` call, on the
CPU or a GPU.

The maps are the CPU path's (the same coarse-grid warp of :mod:`fvla.render.warp`), snapped to
the sub-pixel grid the CPU path's ``cv2.remap`` samples on (1/32 px, or none for grey frames in
OpenCV 5), so that both paths give the same images within one grey level. Token rays do not
depend on the device: take them from :class:`Renderer`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from fvla.calibrate.camera import FisheyeCamera
from fvla.errors import FvlaError
from fvla.render.config import RenderConfig
from fvla.render.renderer import remap_grid_steps
from fvla.render.views import GlobalLayout, VirtualView
from fvla.render.warp import source_maps


def _area_matrix(n_src: int, n_dst: int) -> np.ndarray:
    """(n_dst, n_src) box-filter weights: output pixel i averages source [i s, (i+1) s),
    partial pixels weighted by their overlap (OpenCV's INTER_AREA for downscaling)."""
    scale = n_src / n_dst
    edges = np.arange(n_dst + 1) * scale
    lo, hi = edges[:-1, None], edges[1:, None]
    j = np.arange(n_src)[None, :]
    overlap = np.clip(np.minimum(hi, j + 1) - np.maximum(lo, j), 0.0, None)
    return overlap / scale


class BatchedRenderer:
    """Render global and local views for a batch of frames with torch."""

    def __init__(self, camera: FisheyeCamera, config: RenderConfig = RenderConfig(),
                 device: str | torch.device = "cpu") -> None:
        self.camera = camera
        self.config = config
        self.device = torch.device(device)
        self.layout = GlobalLayout.fit(camera.width, camera.height, config.view_size_px, config.global_fit)
        if config.global_filter == "area":
            self._area_rows = torch.tensor(_area_matrix(camera.height, self.layout.height_px), dtype=torch.float32,
                                           device=self.device)
            self._area_cols = torch.tensor(_area_matrix(camera.width, self.layout.width_px).T, dtype=torch.float32,
                                           device=self.device)

    def _to_batch(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        """(B, H, W[, C]) uint8 frames to a (B, C, H, W) float tensor on the device."""
        x = torch.as_tensor(images)
        if x.ndim == 3:
            x = x.unsqueeze(-1)
        if x.ndim != 4:
            raise FvlaError(f"expected a batch of frames (B, H, W[, C]), got shape {tuple(x.shape)}")
        self.camera.check_image_size(x.shape[2], x.shape[1], what="frame")
        return x.to(self.device, non_blocking=True).permute(0, 3, 1, 2).float()

    @staticmethod
    def _to_images(x: torch.Tensor) -> torch.Tensor:
        """(N, C, S, S) float back to (N, S, S, C) uint8, rounding as OpenCV does."""
        return x.round().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1)

    def grids(self, views: Sequence[VirtualView], channels: int = 3) -> torch.Tensor:
        """Views' sampling grids for ``grid_sample`` (align_corners=True), (V, S, S, 2), their maps
        made in one pass as the CPU path makes an observation's, for frames of ``channels``."""
        map_x, map_y = source_maps(self.camera, views, self.config)
        xy = np.stack((map_x, map_y), axis=-1).astype(np.float64)
        steps = remap_grid_steps(channels)
        if steps:
            xy = np.round(xy * steps) / steps
        xy = xy / [self.camera.width - 1, self.camera.height - 1] * 2.0 - 1.0
        return torch.from_numpy(xy.astype(np.float32))

    def global_views(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        """(B, S, S, C) uint8 global views of a batch of frames."""
        x = self._to_batch(images)
        layout = self.layout
        if self.config.global_filter == "area":
            out = self._area_rows @ x @ self._area_cols
        else:
            out = F.interpolate(x, size=(layout.height_px, layout.width_px), mode="bilinear", align_corners=False,
                                antialias=False)
        if not layout.fills_view:  # black bars around a non-square frame, as the CPU path
            out = F.pad(out, (layout.x0_px, layout.size_px - layout.width_px - layout.x0_px,
                              layout.y0_px, layout.size_px - layout.height_px - layout.y0_px))
        return self._to_images(out)

    def local_views(self, images: np.ndarray | torch.Tensor,
                    views: Sequence[Sequence[VirtualView]]) -> torch.Tensor:
        """(B, V, S, S, C) uint8 local views; ``views[b]`` are frame b's V views."""
        x = self._to_batch(images)
        if len(views) != x.shape[0] or len({len(v) for v in views}) > 1:
            raise FvlaError(f"give the same number of views for each of the {x.shape[0]} frames")
        n_views = len(views[0])
        if n_views == 0:
            raise FvlaError("no local views requested")
        grids = torch.cat([self.grids(frame_views, x.shape[1]) for frame_views in views])
        grids = grids.to(self.device).view(x.shape[0], n_views, *grids.shape[1:])
        # One grid_sample per batch: each frame samples all its views as one tall grid.
        tall = grids.reshape(x.shape[0], n_views * grids.shape[2], grids.shape[3], 2)
        out = F.grid_sample(x, tall, mode="bilinear", padding_mode="zeros", align_corners=True)
        out = out.view(x.shape[0], x.shape[1], n_views, grids.shape[2], grids.shape[3])
        out = out.permute(0, 2, 1, 3, 4).reshape(-1, x.shape[1], grids.shape[2], grids.shape[3])
        return self._to_images(out).view(x.shape[0], n_views, grids.shape[2], grids.shape[3], -1)
