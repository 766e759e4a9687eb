"""The synthetic world's renderer: ray casting through the fisheye model, with a cached static
background, rays cast only where moving shapes can be, and supersampling only at edges.

Each pixel's ray comes from ``FisheyeCamera.unproject`` (no rasterise-then-warp). A pixel whose
colour differs from a neighbour's by more than ``edge_contrast`` is re-rendered from
``supersample``² sub-pixel rays on a sheared grid (every sub-sample has its own row and column,
so straight edges at any angle are resolved to 1/supersample² of a pixel). Motion blur averages
the moving shapes over several instants of the exposure, the sub-pixel samples shared out among
them (each instant takes every n-th), as a distributed ray tracer samples space and time
together: a blurred frame costs little more than a sharp one.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.collect.primitives import Shape

Box = tuple[int, int, int, int]  # x0, x1, y0, y1: pixel columns x0..x1-1, rows y0..y1-1


@dataclass(frozen=True)
class Lighting:
    direction_cam: tuple[float, float, float] = (0.25, 0.35, 1.0)  # where the light travels
    ambient: float = 0.45


def sheared_grid(n: int) -> np.ndarray:
    """(n², 2) sub-pixel offsets in [-0.5, 0.5): an n x n grid whose n² samples all have
    distinct columns and rows (a correlated multi-jittered pattern without the jitter)."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    du = (i + (j + 0.5) / n) / n - 0.5
    dv = (j + (i + 0.5) / n) / n - 0.5
    return np.stack((du.ravel(), dv.ravel()), axis=1)


class World:
    """A camera and the static shapes around it; renders frames with moving shapes added."""

    def __init__(self, camera: FisheyeCamera, static_shapes: Sequence[Shape],
                 lighting: Lighting = Lighting(), supersample: int = 3,
                 edge_contrast: float = 0.03):
        self.camera = camera
        self.lighting = lighting
        self.edge_contrast = edge_contrast
        self.offsets = sheared_grid(supersample).astype(np.float32)
        h, w = camera.height, camera.width
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays, valid = camera.unproject(np.stack((uu, vv), axis=-1))
        self.rays = rays.astype(np.float32)
        self.valid = valid
        light = np.asarray(lighting.direction_cam, dtype=np.float32)
        self._to_light = -light / np.linalg.norm(light)
        colour = np.zeros((h, w, 3), np.float32)
        depth = np.where(valid, np.float32(np.inf), np.float32(0.0)).astype(np.float32)
        self.background_rgb, self.background_depth = self._draw(static_shapes, colour, depth)
        self.background_u8 = to_u8(self.background_rgb)

    def with_static(self, shapes: Sequence[Shape]) -> World:
        """This world with more static shapes (an episode's furniture) drawn into a copy of its
        background; the ray table is shared."""
        other = copy.copy(self)
        other.background_rgb, other.background_depth = self._draw(
            shapes, self.background_rgb, self.background_depth)
        other.background_u8 = to_u8(other.background_rgb)
        return other

    def render(self, instants: Sequence[Sequence[Shape]]) -> np.ndarray:
        """A (H, W, 3) uint8 RGB frame: the background with the moving shapes of each instant
        of the exposure drawn over it, averaged (one instant: no motion blur)."""
        frame = self.background_u8.copy()
        per_instant = [self.shape_boxes(shapes) for shapes in instants]
        boxes = [self._union(group) for group in zip(*per_instant)]
        for rect in _merge([b for b in boxes if b is not None]):
            x0, x1, y0, y1 = rect
            acc = np.zeros((y1 - y0, x1 - x0, 3), np.float32)
            for i, shapes in enumerate(instants):
                picked = [(s, b) for s, b in zip(shapes, boxes) if b is not None and _overlap(b, rect)]
                acc += self._region(picked, rect, self.background_rgb[y0:y1, x0:x1],
                                    self.background_depth[y0:y1, x0:x1],
                                    offsets=self._instant_offsets(i, len(instants)))
            frame[y0:y1, x0:x1] = to_u8(acc / len(instants))
        return frame

    def _instant_offsets(self, i: int, instants: int) -> np.ndarray:
        """The sub-pixel offsets instant i of ``instants`` renders an edge pixel with: a share of
        them, or one of them in turn when there are more instants than offsets."""
        if instants <= len(self.offsets):
            return self.offsets[i::instants]
        return self.offsets[i % len(self.offsets)][None]

    def depth_along(self, rays_cam: np.ndarray, shapes: Sequence[Shape]) -> np.ndarray:
        """Distance to the first moving shape along each ray (inf where none): for visibility."""
        rays = np.asarray(rays_cam, dtype=np.float32)
        depth = np.full(len(rays), np.inf, np.float32)
        for s in shapes:
            depth = np.minimum(depth, s.hit(rays))
        return depth

    # -- internals --------------------------------------------------------------------------

    def shape_boxes(self, shapes: Sequence[Shape], pad_px: int = 2) -> list[Box | None]:
        """Per shape, the pixel rectangle that holds it (None: the lens cannot see it), from
        the cones of rays that graze its bounding spheres, sampled and clamped to the rim."""
        cam = self.camera
        full = (0, cam.width, 0, cam.height)
        owner, centres, radii = [], [], []
        boxes: list[Box | None] = [None] * len(shapes)
        for k, shape in enumerate(shapes):
            for c, r in shape.bounds():
                if not np.isfinite(r) or np.linalg.norm(c) <= r * 1.001:
                    boxes[k] = full  # unbounded, or around the camera
                else:
                    owner.append(k)
                    centres.append(c)
                    radii.append(r)
        if not owner:
            return boxes
        c = np.asarray(centres, dtype=np.float64)
        dist = np.linalg.norm(c, axis=1)
        axis = c / dist[:, None]
        alpha = np.arcsin(np.asarray(radii) / dist)
        helper = np.where(np.abs(axis[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        e1 = np.cross(axis, helper)
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(axis, e1)
        n_phi = 32
        phi = np.tile(np.arange(n_phi) * 2 * np.pi / n_phi, 3)
        ring = np.repeat([0.35, 0.7, 1.0], n_phi)
        angle = alpha[:, None] * np.concatenate(([0.0], ring))[None]  # (n, 97)
        phi = np.concatenate(([0.0], phi))[None]
        rays = (np.cos(angle)[..., None] * axis[:, None]
                + np.sin(angle)[..., None] * (np.cos(phi)[..., None] * e1[:, None]
                                              + np.sin(phi)[..., None] * e2[:, None]))
        theta = np.arctan2(np.hypot(rays[..., 0], rays[..., 1]), rays[..., 2])
        outside = theta > cam.theta_max_rad
        if outside.any():  # those samples stand for the rim in their azimuth
            az = np.arctan2(rays[outside][:, 1], rays[outside][:, 0])
            tm = cam.theta_max_rad
            rays[outside] = np.stack((np.sin(tm) * np.cos(az), np.sin(tm) * np.sin(az),
                                      np.full(len(az), np.cos(tm))), axis=1)
        uv, _ = cam.project(rays)
        lo, hi = uv.min(axis=1), uv.max(axis=1)
        # the sampled cone is a polygon inside the true one: pad by the chord's sagitta
        pad = pad_px + 2 + np.ceil((hi - lo).max(axis=1) * (1 - np.cos(np.pi / n_phi)))
        x0 = np.maximum(np.floor(lo[:, 0]) - pad, 0).astype(int)
        x1 = np.minimum(np.ceil(hi[:, 0]) + pad + 1, cam.width).astype(int)
        y0 = np.maximum(np.floor(lo[:, 1]) - pad, 0).astype(int)
        y1 = np.minimum(np.ceil(hi[:, 1]) + pad + 1, cam.height).astype(int)
        seen = ~outside.all(axis=1) & (x1 > x0) & (y1 > y0)
        for i, k in enumerate(owner):
            if seen[i] and boxes[k] != full:
                boxes[k] = self._union([boxes[k], (x0[i], x1[i], y0[i], y1[i])])
        return boxes

    @staticmethod
    def _union(boxes: Sequence[Box | None]) -> Box | None:
        real = [b for b in boxes if b is not None]
        if not real:
            return None
        return (min(b[0] for b in real), max(b[1] for b in real),
                min(b[2] for b in real), max(b[3] for b in real))

    def _draw(self, shapes: Sequence[Shape], colour: np.ndarray, depth: np.ndarray):
        """Shapes drawn over whole-image colour and depth buffers (returns new buffers)."""
        colour, depth = colour.copy(), depth.copy()
        boxes = self.shape_boxes(shapes)
        for rect in _merge([b for b in boxes if b is not None]):
            x0, x1, y0, y1 = rect
            picked = [(s, b) for s, b in zip(shapes, boxes) if b is not None and _overlap(b, rect)]
            region, region_depth = self._region(picked, rect, colour[y0:y1, x0:x1],
                                                depth[y0:y1, x0:x1], with_depth=True)
            colour[y0:y1, x0:x1] = region
            depth[y0:y1, x0:x1] = region_depth
        return colour, depth

    def _region(self, picked, rect: Box, base_rgb: np.ndarray, base_depth: np.ndarray,
                with_depth: bool = False, offsets: np.ndarray | None = None):
        """Render one rectangle: one ray per pixel (each shape tested only inside its own
        pixel box), then sub-pixel rays at the edges."""
        x0, x1, y0, y1 = rect
        rays = self.rays[y0:y1, x0:x1]
        depth = base_depth.copy()
        winner = np.full(depth.shape, -1, np.int16)
        slices = []
        for k, (shape, (bx0, bx1, by0, by1)) in enumerate(picked):
            sl = (slice(max(by0, y0) - y0, min(by1, y1) - y0), slice(max(bx0, x0) - x0, min(bx1, x1) - x0))
            slices.append(sl)
            d = depth[sl]
            t = shape.hit(rays[sl].reshape(-1, 3)).reshape(d.shape)
            closer = t < d
            d[closer] = t[closer]
            winner[sl][closer] = k
        img = base_rgb.copy()
        for k, ((shape, _), sl) in enumerate(zip(picked, slices)):
            mine = winner[sl] == k
            if mine.any():
                img[sl][mine] = self._lit(shape, rays[sl][mine], depth[sl][mine])
        # only edges that a shape drawn here takes part in: the base is anti-aliased already
        edge = _edges(img, self.edge_contrast) & self.valid[y0:y1, x0:x1] & _dilate(winner >= 0)
        py, px = np.nonzero(edge)
        if len(py):
            img[py, px] = self._supersample(picked, winner, px, py, x0, y0, base_rgb[py, px],
                                            base_depth[py, px],
                                            self.offsets if offsets is None else offsets)
        if with_depth:
            return img, depth
        return img

    def _lit(self, shape: Shape, rays: np.ndarray, t: np.ndarray) -> np.ndarray:
        albedo, normal = shape.shade(rays, t)
        lit = self.lighting.ambient + (1 - self.lighting.ambient) * np.clip(
            normal @ self._to_light, 0.0, 1.0)
        return albedo * lit[:, None]

    def _sub_rays(self, px: np.ndarray, py: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Rays through sub-pixel offsets, from the ray table's first-order Taylor expansion
        (its error is below 1e-3 px here: the ray field is smooth at the pixel scale)."""
        H, W = self.camera.height, self.camera.width
        r0 = self.rays[py, px]
        xl, xr = np.maximum(px - 1, 0), np.minimum(px + 1, W - 1)
        yu, yd = np.maximum(py - 1, 0), np.minimum(py + 1, H - 1)
        ru = (self.rays[py, xr] - self.rays[py, xl]) / (xr - xl)[:, None]
        rv = (self.rays[yd, px] - self.rays[yu, px]) / (yd - yu)[:, None]
        sub = (r0[None] + offsets[:, 0, None, None] * ru[None]
               + offsets[:, 1, None, None] * rv[None])
        return sub / np.linalg.norm(sub, axis=2, keepdims=True)

    def _supersample(self, picked, winner, px, py, x0, y0, base_rgb, base_depth,
                     offsets: np.ndarray) -> np.ndarray:
        """Mean colour over sub-pixel rays of the pixels (px, py) of a region. A sub-ray can
        only meet what the pixel's own ray or its four neighbours' met (shapes thinner than a
        pixel stay aliased), so each shape is tested at those pixels alone."""
        h, w = winner.shape
        nbrs = np.stack([winner[py, px], winner[np.maximum(py - 1, 0), px],
                         winner[np.minimum(py + 1, h - 1), px], winner[py, np.maximum(px - 1, 0)],
                         winner[py, np.minimum(px + 1, w - 1)]], axis=1).astype(np.int64)
        m = len(px)
        pixel = np.repeat(np.arange(m), nbrs.shape[1])
        shape_of = nbrs.ravel()
        keep = shape_of >= 0
        pairs = np.unique(shape_of[keep] * m + pixel[keep])
        pair_shape, pair_pixel = np.divmod(pairs, m)
        ends = np.searchsorted(pair_shape, np.arange(len(picked) + 1))
        sub = self._sub_rays(px + x0, py + y0, offsets)  # (S, m, 3)
        s = sub.shape[0]
        depth = np.tile(base_depth, (s, 1))
        hit_by = np.full((s, m), -1, np.int32)
        for k, (shape, _) in enumerate(picked):
            pix = pair_pixel[ends[k]:ends[k + 1]]
            if not len(pix):
                continue
            t = shape.hit(sub[:, pix].reshape(-1, 3)).reshape(s, len(pix))
            d = depth[:, pix]
            closer = t < d
            depth[:, pix] = np.where(closer, t, d)
            hit_by[:, pix] = np.where(closer, k, hit_by[:, pix])
        colour = np.tile(base_rgb, (s, 1))
        rays, depth, hit_by = sub.reshape(-1, 3), depth.ravel(), hit_by.ravel()
        order = np.argsort(hit_by, kind="stable")
        ends = np.searchsorted(hit_by[order], np.arange(len(picked) + 1))  # shape k: ends[k]..ends[k+1]
        for k, (shape, _) in enumerate(picked):
            sel = order[ends[k]:ends[k + 1]]
            if len(sel):
                colour[sel] = self._lit(shape, rays[sel], depth[sel])
        return colour.reshape(s, m, 3).mean(axis=0)


def to_u8(rgb: np.ndarray) -> np.ndarray:
    return np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _edges(img: np.ndarray, contrast: float) -> np.ndarray:
    edge = np.zeros(img.shape[:2], bool)
    grey = img[..., 0] + img[..., 1] + img[..., 2]  # edges of equal brightness stay aliased
    dx = np.abs(grey[:, 1:] - grey[:, :-1]) > 3 * contrast
    dy = np.abs(grey[1:] - grey[:-1]) > 3 * contrast
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    edge[1:] |= dy
    edge[:-1] |= dy
    return edge


def _dilate(mask: np.ndarray) -> np.ndarray:
    """A mask grown by one pixel in the four directions."""
    out = mask.copy()
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    return out


def _overlap(a: Box, b: Box) -> bool:
    return a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]


def _merge(boxes: list[Box]) -> list[Box]:
    """Overlapping rectangles merged into their bounding rectangles, until none overlap."""
    out = list(boxes)
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                if _overlap(out[i], out[j]):
                    a, b = out[i], out.pop(j)
                    out[i] = (min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3]))
                    merged = True
                    break
            if merged:
                break
    return out
