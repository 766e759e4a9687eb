"""Re-rendering a sample's local views from the raw frame with jittered geometry: the view's
centre turned by a random angle (σ = ``jitter_direction_deg``) and its focal scaled by a
log-normal factor (σ = ``jitter_focal``), the token rays recomputed for the new view. Unlike a
crop of the stored image, images and rays stay consistent.

Frames are read in shard order (consecutive samples are consecutive frames), before the shuffle
buffer, so decoding is sequential; it costs a full-resolution decode per sample.
"""

from __future__ import annotations

import math
import random
from pathlib import Path

import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.camera import FisheyeCamera
from fvla.collect.ingest import open_episode
from fvla.collect.reader import FrameReader
from fvla.dataset.config import LoaderConfig
from fvla.dataset.samples import view_geometry
from fvla.render.config import RenderConfig
from fvla.render.renderer import Renderer
from fvla.render.views import VirtualView


def jittered_view(view: VirtualView, rng: random.Random, direction_deg: float, focal_sigma: float) -> VirtualView:
    d = view.direction_cam
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = se3.normalize(np.cross(d, helper))
    w = np.cross(d, u)
    phi = rng.uniform(0.0, 2.0 * math.pi)
    axis = math.cos(phi) * u + math.sin(phi) * w
    turn = se3.rotation_from_rotvec(axis * math.radians(rng.gauss(0.0, direction_deg)))
    focal = view.focal_px * math.exp(rng.gauss(0.0, focal_sigma))
    return VirtualView(turn @ d, focal, view.width_px, view.height_px, view.roll_rad)


class Rerenderer:
    def __init__(self, camera: FisheyeCamera, manifest: dict, work: Path, config: LoaderConfig) -> None:
        self.renderer = Renderer(camera, RenderConfig(**manifest["render_config"]))
        self.work = work
        self.config = config
        self._readers: dict[str, FrameReader] = {}

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_readers": {}}  # open readers (and their threads) stay behind

    def close(self) -> None:
        for reader in self._readers.values():
            reader.close()
        self._readers = {}

    def frame(self, episode: str, index: int) -> np.ndarray:
        reader = self._readers.get(episode)
        if reader is None:
            self.close()
            self._readers = {episode: open_episode(self.work, episode, "rgb")}
            reader = self._readers[episode]
        return reader.read(index).image

    def __call__(self, sample: dict, rng: random.Random) -> dict:
        meta = sample["meta"]
        image = self.frame(meta["episode"], meta["frame"])
        images, rays, valid, views = list(sample["images"]), sample["rays"].copy(), sample["token_valid"].copy(), sample["views"].copy()
        for s, present in enumerate(meta["local_views"]):
            if not present:
                continue
            g = sample["views"][s]
            stored = VirtualView(g[:3].astype(np.float64), float(g[3]), int(g[4]), int(g[4]))
            view = jittered_view(stored, rng, self.config.jitter_direction_deg, self.config.jitter_focal)
            images[1 + s] = self.renderer.local_view(image, view)
            rays[1 + s], valid[1 + s] = self.renderer.local_token_rays(view)
            views[s] = view_geometry(view)
        return {**sample, "images": images, "rays": rays.astype(np.float32), "token_valid": valid, "views": views}
