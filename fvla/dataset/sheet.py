"""``fvla-dataset view``: samples of a built dataset as a contact sheet, to check them by eye.

One row per sample: the global view, with every local view's token rays projected into it (dots
in the slot's colour) and the action chunk's future tool points (a line from the TCP at t through
its H future positions); then each local view with its tokens' rays drawn as dots coloured by
direction (RGB = (ray + 1) / 2) and crossed out where a token is invalid.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.dataset.actions import ACTION_PER_SLOT, chunk_poses, state_pose
from fvla.dataset.manifest import check_shards, read_manifest
from fvla.dataset.shards import decode_sample, iter_tar_samples
from fvla.errors import FvlaError
from fvla.files import write_bytes_atomic
from fvla.render.renderer import Renderer
from fvla.render.views import token_centres_px
from fvla.render.config import RenderConfig
from fvla.render.sheet import colour

SCALE = 2


def future_points(sample: dict, slot: int, mode: str) -> np.ndarray:
    """(k, 3) the TCP at t and its future positions, over the chunk's real steps."""
    a = sample["actions"][:, slot * ACTION_PER_SLOT:(slot + 1) * ACTION_PER_SLOT]
    real = sample["action_mask"][:, slot * ACTION_PER_SLOT]
    T0 = state_pose(sample["state"], slot)
    steps = int(real.sum())
    poses = chunk_poses(T0, a[:steps], mode) if steps else np.zeros((0, 4, 4))
    return np.vstack([T0[:3, 3], poses[:, :3, 3]]) if steps else T0[None, :3, 3]


def sample_row(sample: dict, renderer: Renderer, mode: str, patch_px: int) -> np.ndarray:
    size = renderer.config.view_size_px
    panels = [cv2.resize(img, (size * SCALE, size * SCALE), interpolation=cv2.INTER_NEAREST)
              for img in sample["images"]]
    camera = renderer.camera
    g = panels[0]
    # The overlays map rays into the global view as a resized fisheye; the front rule's is not one.
    overlays = sample["meta"]["local_views"] if sample["meta"]["view_rule"] != "front" else []
    for s, present in enumerate(overlays):
        if not present:
            continue
        rays = sample["rays"][1 + s][sample["token_valid"][1 + s]]
        uv, ok = camera.project(rays)
        for p in renderer.source_to_global_px(uv[ok]) * SCALE:
            cv2.circle(g, tuple(int(round(v)) for v in p), 1, colour(s), -1)
        uv, ok = camera.project(future_points(sample, s, mode))
        pts = (renderer.source_to_global_px(uv[ok]) * SCALE).round().astype(np.int32)
        cv2.polylines(g, [pts], False, (255, 255, 255), 3, cv2.LINE_AA)
        cv2.polylines(g, [pts], False, colour(s), 1, cv2.LINE_AA)
        if len(pts):
            cv2.circle(g, tuple(pts[0]), 5, colour(s), 2, cv2.LINE_AA)
    centres = token_centres_px(size, size, patch_px) * SCALE
    for v, panel in enumerate(panels[1:], start=1):
        for c, ray, ok in zip(centres, sample["rays"][v], sample["token_valid"][v]):
            p = tuple(int(round(x)) for x in c)
            if ok:
                cv2.circle(panel, p, 2, tuple(int(x) for x in (ray + 1) * 127.5), -1)
            else:
                cv2.drawMarker(panel, p, (90, 90, 90), cv2.MARKER_TILTED_CROSS, 5, 1)
    meta = sample["meta"]
    cv2.putText(g, f"{meta['episode']} #{meta['frame']} ({meta['domain']})", (6, 18),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    gap = np.full((size * SCALE, 6, 3), 255, np.uint8)
    return np.hstack([panels[0], gap, panels[1], gap, panels[2]])


def write_sheet(dataset: str | Path, out: str | Path, split: str = "train", samples: int = 4) -> Path:
    dataset = Path(dataset)
    manifest = read_manifest(dataset)
    check_shards(dataset, manifest)
    total = manifest["splits"].get(split, {}).get("samples", 0)
    if not total:
        raise FvlaError(f"{dataset}: the {split} split holds no samples; try --split train")
    wanted = set(np.linspace(0, total - 1, min(samples, total)).round().astype(int).tolist())
    camera = FisheyeCamera.from_dict(manifest["camera"])
    render_config = RenderConfig(**manifest["render_config"])
    renderer = Renderer(camera, render_config)
    rows, k = [], 0
    for shard in manifest["splits"][split]["shards"]:
        for key, files in iter_tar_samples(dataset / shard):
            if k in wanted:
                rows.append(sample_row(decode_sample(key, files, shard), renderer,
                                       manifest["layout"]["action_mode"], render_config.patch_px))
            k += 1
    gap = np.full((6, rows[0].shape[1], 3), 255, np.uint8)
    sheet = np.vstack([r for row in rows for r in (row, gap)][:-1])
    out = Path(out)
    ok, png = cv2.imencode(out.suffix or ".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    if not ok:
        raise FvlaError(f"{out}: cannot write an image of that type; use .png or .jpg")
    write_bytes_atomic(out, png.tobytes())
    return out
