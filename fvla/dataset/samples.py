"""One episode's samples: every usable frame rendered by the shared renderer (the global view and
one local view per arm slot, placed by the view rule of :mod:`fvla.dataset.placement`, focal
tracking by default, with their token rays) beside its state and action chunk, written in frame
order to ``WORK/<episode>/samples.tar``. A sample's ``slots_present`` says which slots have an
arm (their actions are real), ``local_views`` which have a local view.

Focal tracking is fed every frame in order and sees only the past (as in deployment). Frames that
are not samples are counted by reason: ``lost`` (a slot's pose is missing), ``chunk_crosses_lost``
(its chunk reaches a frame without a pose that a later pose follows), ``no_future`` (no slot has a
step after t) and ``stride`` (skipped by ``frame_stride``).
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.collect.raw import SceneObject
from fvla.collect.reader import FrameReader
from fvla.dataset.actions import frame_numbers, sample_reason
from fvla.dataset.config import DatasetConfig
from fvla.dataset.placement import ViewPlacer
from fvla.dataset.shards import TarWriter, encode_image, npy_bytes
from fvla.dataset.trajectories import EpisodeTracks
from fvla.errors import FvlaError
from fvla.render.config import RenderConfig
from fvla.render.renderer import Renderer
from fvla.render.views import OPTICAL_AXIS, VirtualView, focal_from_fov

SAMPLES_FILE = "samples.tar"  # WORK/<episode>/: its samples, in frame order
REASONS = ("lost", "chunk_crosses_lost", "no_future", "stride")


def sample_key(episode: str, frame: int) -> str:
    """The WebDataset key: the episode id (dots made safe: WebDataset splits the suffix at the
    first dot of a name) and the frame."""
    return f"{episode.replace('.', '_')}/{frame:06d}"


def frame_reason(tracks: EpisodeTracks, t: int, config: DatasetConfig, stride: int = 1) -> str | None:
    """Why frame t is no sample (None: it is one), its chunk's steps ``stride`` frames apart."""
    if t % config.frame_stride:
        return "stride"
    present = [s for s in tracks.slots if s is not None]
    for slot in present:
        reason = sample_reason(slot, t, config.horizon, stride)
        if reason:
            return reason
    if not any(slot.last_pose >= t + stride for slot in present):
        return "no_future"
    return None


def view_geometry(view: VirtualView) -> np.ndarray:
    """(5,) direction (camera frame), focal (px), size (px)."""
    return np.array([*view.direction_cam, view.focal_px, view.width_px], dtype=np.float32)


class EpisodeRenderer:
    """Turns an episode's frames and tracks into sample members; one per episode."""

    def __init__(self, camera: FisheyeCamera, render_config: RenderConfig, config: DatasetConfig,
                 tracks: EpisodeTracks, meta: dict, objects: list[SceneObject] | None = None) -> None:
        self.renderer = Renderer(camera, render_config)
        self.config = config
        self.tracks = tracks
        self.meta = meta
        self.stride = tracks.frames_per_step(config.action_rate_hz)  # frames between the chunk's steps
        self.placer = ViewPlacer(config.view_rule, camera, render_config, tracks, meta["episode"],
                                 config.horizon * self.stride, objects, config.front_fov_deg)
        size = render_config.view_size_px
        # An absent view still has a view's worth of rays (straight ahead), all marked invalid.
        self._absent_view = VirtualView(OPTICAL_AXIS, focal_from_fov(size, render_config.nominal_fov_deg), size, size)
        self._absent_image = np.zeros((size, size, 3), dtype=np.uint8)

    def views_at(self, t: int) -> list[VirtualView | None]:
        return self.placer.views_at(t)

    def sample(self, t: int, image: np.ndarray, views: list[VirtualView | None]) -> dict[str, bytes]:
        present = [v is not None for v in views]
        obs = self.renderer.observe(image, [v for v in views if v is not None])
        local_iter = iter(zip(obs.local_images, obs.token_rays_cam[1:], obs.token_valid[1:]))
        images, rays, valid, geometry = [obs.global_image], [obs.token_rays_cam[0]], [obs.token_valid[0]], []
        if self.placer.front is not None:  # the front-camera baseline: its view takes the global's place
            images[0] = self.renderer.local_view(image, self.placer.front)
            rays[0], valid[0] = self.renderer.local_token_rays(self.placer.front)
        for view, here in zip(views, present):
            if here:
                img, r, ok = next(local_iter)
            else:
                view = self._absent_view
                img = self._absent_image
                r, ok = self.renderer.local_token_rays(view)
                ok = np.zeros_like(ok)
            images.append(img)
            rays.append(r)
            valid.append(ok)
            geometry.append(view_geometry(view))
        numbers = frame_numbers(self.tracks, t, self.config.horizon, self.config.action_mode, self.stride)
        fmt = self.config.image_format
        files = {f"{name}.{fmt}": encode_image(img, fmt, self.config.jpeg_quality)
                 for name, img in zip(("global", "local0", "local1"), images)}
        files["rays.npy"] = npy_bytes(np.stack(rays).astype(np.float32))
        files["token_valid.npy"] = npy_bytes(np.stack(valid))
        files["views.npy"] = npy_bytes(np.stack(geometry))
        for name in ("state", "state_mask", "actions", "action_mask"):
            files[f"{name}.npy"] = npy_bytes(numbers[name])
        meta = {**self.meta, "frame": t, "t_ns": int(self.tracks.t_ns[t]), "image_format": fmt,
                "slots_present": [s is not None for s in self.tracks.slots], "local_views": present,
                "view_rule": self.config.view_rule}
        files["json"] = json.dumps(meta, sort_keys=True).encode()
        return files


def render_episode(video: Path, tracks: EpisodeTracks, camera: FisheyeCamera, render_config: RenderConfig,
                   config: DatasetConfig, meta: dict, out_tar: Path, objects: list[SceneObject] | None = None) -> dict:
    """Write the episode's samples to ``out_tar``; returns its counts (samples and every reason)."""
    n = len(tracks.t_ns)
    reasons: Counter = Counter({r: 0 for r in REASONS})
    renderer = EpisodeRenderer(camera, render_config, config, tracks, meta, objects)
    why_not = [frame_reason(tracks, t, config, renderer.stride) for t in range(n)]
    frames = 0
    with FrameReader(video, "rgb", stamps_ns=tracks.t_ns, wanted=[r is None for r in why_not],
                     decode_threads=config.decoder_threads) as reader, TarWriter(out_tar) as tar:
        for frame in reader:
            views = renderer.views_at(frame.index)  # every frame: focal tracking follows the motion
            frames += 1
            reason = why_not[frame.index]
            if reason:
                reasons[reason] += 1
            else:
                tar.add_sample(sample_key(meta["episode"], frame.index), renderer.sample(frame.index, frame.image, views))
            if frames == n:  # the usable frames end here (ingest may have cut a damaged tail)
                break
        if frames < n:
            raise FvlaError(f"{video}: {frames} frames decode, frames.csv lists {n}; re-run fvla-collect ingest")
        samples = tar.samples
    return {"frames": n, "samples": samples, "reasons": dict(reasons)}
