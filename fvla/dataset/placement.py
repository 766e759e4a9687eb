"""Where each arm slot's local view looks: the view rules behind the paper's placement and
sensing ablations (its Table "Workspace", crop block and front-camera rows).

- ``focal`` (the method): focal tracking of the slot's tool point, causal, with the motion lead
  and adaptive extent of :mod:`fvla.render.focal`.
- ``random``: a direction drawn uniformly by solid angle over the valid field (at least
  ``edge_margin_deg`` inside it), held for one chunk (``chunk_frames``) and then redrawn, at the
  nominal focal. Drawn from a generator seeded by the episode, the slot and the window, so a
  rebuild gives the same views.
- ``object``: centred on the slot's instruction-referenced object (``<stem>.objects.csv``: the
  first row naming the slot, else the first row naming none, else the first row), at the
  nominal focal.
- ``front``: no local views; the global view is replaced by a 90° (``front_fov_deg``)
  rectilinear view along the optical axis, the ordinary front camera rendered from the fisheye.

Slots without an arm get no view under every rule (their views are masked).
"""

from __future__ import annotations

import hashlib

import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.collect.raw import SceneObject
from fvla.dataset.config import VIEW_RULES
from fvla.dataset.trajectories import EpisodeTracks
from fvla.errors import FvlaError
from fvla.render.config import RenderConfig
from fvla.render.focal import FocalTracker
from fvla.render.views import VirtualView, front_camera_view, point_view, random_view


def slot_object(objects: list[SceneObject], slot: str) -> SceneObject:
    """The object a slot's view is centred on under the ``object`` rule."""
    for candidates in ([o for o in objects if o.slot == slot], [o for o in objects if not o.slot], objects):
        if candidates:
            return candidates[0]
    raise FvlaError("the episode lists no object")


class ViewPlacer:
    """Feed it every frame in order; it gives each slot's local view (None: no view)."""

    def __init__(self, rule: str, camera: FisheyeCamera, render_config: RenderConfig, tracks: EpisodeTracks,
                 episode: str, chunk_frames: int, objects: list[SceneObject] | None = None,
                 front_fov_deg: float = 90.0) -> None:
        if rule not in VIEW_RULES:
            raise FvlaError(f"view_rule must be one of {', '.join(VIEW_RULES)}, got {rule!r}")
        self.rule = rule
        self.camera = camera
        self.render_config = render_config
        self.tracks = tracks
        self.chunk_frames = chunk_frames  # the frames one action chunk spans
        self.size = render_config.view_size_px
        self.trackers = [FocalTracker(camera, render_config) for _ in tracks.slots]
        self._seed = int.from_bytes(hashlib.sha256(episode.encode()).digest()[:8], "little")
        self._random: dict[int, tuple[int, VirtualView]] = {}  # per slot: (window, its view)
        self.objects: list[VirtualView | None] = [None] * len(tracks.slots)
        if rule == "object":
            if not objects:
                raise FvlaError("view_rule=object needs the episode's objects: write <stem>.objects.csv "
                                "(name,slot,x,y,z) beside its video")
            self.objects = [point_view(slot_object(objects, slot.name).p_cam, render_config.nominal_fov_deg, self.size)
                            if slot is not None else None for slot in tracks.slots]
        self.front = front_camera_view(front_fov_deg, size_px=self.size) if rule == "front" else None

    def views_at(self, t: int) -> list[VirtualView | None]:
        views: list[VirtualView | None] = []
        for k, (slot, tracker) in enumerate(zip(self.tracks.slots, self.trackers)):
            if slot is None:
                views.append(None)
                continue
            # The focal tracker sees every frame under every rule, so its state never depends on the rule.
            x = slot.T_cam_tcp[t, :3, 3] if slot.has_pose[t] else None
            focal = tracker.update(int(self.tracks.t_ns[t]), x)
            if self.rule == "focal":
                views.append(focal)
            elif self.rule == "random":
                views.append(self._random_view(k, t // self.chunk_frames))
            elif self.rule == "object":
                views.append(self.objects[k])
            else:
                views.append(None)
        return views

    def _random_view(self, slot: int, window: int) -> VirtualView:
        held = self._random.get(slot)
        if held is None or held[0] != window:
            rng = np.random.default_rng([self._seed, slot, window])
            held = (window, random_view(self.camera, rng, self.render_config.nominal_fov_deg, self.size,
                                        self.render_config.edge_margin_deg))
            self._random[slot] = held
        return held[1]
