"""Ray-traced shapes of the synthetic world, for rays from the camera centre.

Every shape answers two questions about unit rays ``rays_cam`` (N, 3) that start at the optical
centre: ``hit`` (the distance to its surface, ``inf`` for a miss) and ``shade`` (the albedo and
outward normal where it was hit). ``bounds`` gives spheres that hold the shape, so that the world
casts rays only at the pixels where the shape can be.
"""

from __future__ import annotations

from typing import Callable, Optional, Protocol

import numpy as np

# albedo of surface points given in the shape's own frame (M, 3) -> (M, 3) RGB in [0, 1]
Texture = Callable[[np.ndarray], np.ndarray]

_INF = np.float32(np.inf)


class Shape(Protocol):
    def bounds(self) -> list[tuple[np.ndarray, float]]: ...
    def hit(self, rays_cam: np.ndarray) -> np.ndarray: ...
    def shade(self, rays_cam: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def _solid(rgb: tuple[float, float, float]) -> Texture:
    colour = np.asarray(rgb, dtype=np.float32)
    return lambda p: np.broadcast_to(colour, (len(p), 3))


class _Posed:
    """A shape with a pose ``T_cam_shape``: rays are taken into its frame, where it is simple."""

    def __init__(self, T_cam_shape: np.ndarray):
        T = np.asarray(T_cam_shape, dtype=np.float64)
        self.R = T[:3, :3].astype(np.float32)
        self.t = T[:3, 3].astype(np.float32)
        self.origin_local = (-self.R.T @ self.t).astype(np.float32)  # the camera centre, locally

    def local(self, rays_cam: np.ndarray) -> np.ndarray:
        return rays_cam @ self.R  # R^T r, row-wise


class Box(_Posed):
    """An oriented box with half extents ``half_m`` about the origin of its frame."""

    def __init__(self, T_cam_box: np.ndarray, half_m, rgb=(0.5, 0.5, 0.5),
                 texture: Optional[Texture] = None):
        super().__init__(T_cam_box)
        self.half = np.asarray(half_m, dtype=np.float32)
        self.texture = texture or _solid(rgb)

    def bounds(self):
        return [(self.t.astype(np.float64), float(np.linalg.norm(self.half)))]

    def hit(self, rays_cam):
        d = self.local(rays_cam)
        o = self.origin_local
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.float32(1.0) / d
            t1 = (-self.half - o) * inv
            t2 = (self.half - o) * inv
        lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
        near = np.fmax(np.fmax(lo[:, 0], lo[:, 1]), lo[:, 2])
        far = np.fmin(np.fmin(hi[:, 0], hi[:, 1]), hi[:, 2])
        return np.where((near <= far) & (near > 0), near, _INF)

    def shade(self, rays_cam, t):
        p = self.origin_local + self.local(rays_cam) * t[:, None]
        q = np.abs(p) / self.half
        axis = np.argmax(q, axis=1)
        normal = np.zeros_like(p)
        normal[np.arange(len(p)), axis] = np.sign(p[np.arange(len(p)), axis])
        return self.texture(p), normal @ self.R.T


class Quad(_Posed):
    """A one-sided rectangle in its frame's z = 0 plane, |x| <= half_w, |y| <= half_h, seen from
    the -z side (its z points into the surface, like a tag's). ``image`` (h, w) or (h, w, 3) in
    [0, 1] covers it, row 0 at y = -half_h, nearest-texel lookup (the world anti-aliases)."""

    def __init__(self, T_cam_quad: np.ndarray, half_w_m: float, half_h_m: float,
                 image: np.ndarray):
        super().__init__(T_cam_quad)
        self.half_w, self.half_h = np.float32(half_w_m), np.float32(half_h_m)
        img = np.asarray(image, dtype=np.float32)
        self.image = np.repeat(img[..., None], 3, axis=2) if img.ndim == 2 else img

    def bounds(self):
        return [(self.t.astype(np.float64), float(np.hypot(self.half_w, self.half_h)))]

    def hit(self, rays_cam):
        d = self.local(rays_cam)
        o = self.origin_local
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[2] / d[:, 2]
        x = o[0] + t * d[:, 0]
        y = o[1] + t * d[:, 1]
        ok = (d[:, 2] > 0) & (t > 0) & (np.abs(x) <= self.half_w) & (np.abs(y) <= self.half_h)
        return np.where(ok, t, _INF)

    def shade(self, rays_cam, t):
        p = self.origin_local + self.local(rays_cam) * t[:, None]
        h, w = self.image.shape[:2]
        col = np.clip(((p[:, 0] + self.half_w) / (2 * self.half_w) * w).astype(np.int64), 0, w - 1)
        row = np.clip(((p[:, 1] + self.half_h) / (2 * self.half_h) * h).astype(np.int64), 0, h - 1)
        normal = np.broadcast_to(-self.R[:, 2], p.shape)
        return self.image[row, col], normal


class Ellipsoid(_Posed):
    """An ellipsoid with semi-axes ``radii_m`` along its frame's axes (a sphere when equal)."""

    def __init__(self, T_cam_ellipsoid: np.ndarray, radii_m, rgb=(0.5, 0.5, 0.5),
                 texture: Optional[Texture] = None):
        super().__init__(T_cam_ellipsoid)
        self.radii = np.broadcast_to(np.asarray(radii_m, dtype=np.float32), (3,)).copy()
        self.texture = texture or _solid(rgb)

    def bounds(self):
        return [(self.t.astype(np.float64), float(self.radii.max()))]

    def hit(self, rays_cam):
        d = self.local(rays_cam) / self.radii
        o = self.origin_local / self.radii
        a = np.einsum("ij,ij->i", d, d)
        b = d @ o
        c = float(o @ o) - 1.0
        disc = b * b - a * c
        with np.errstate(invalid="ignore"):
            t = (-b - np.sqrt(disc)) / a
        return np.where((disc >= 0) & (t > 0), t, _INF)

    def shade(self, rays_cam, t):
        p = self.origin_local + self.local(rays_cam) * t[:, None]
        n = p / self.radii**2
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        return self.texture(p), n @ self.R.T


class Capsule:
    """All points within ``radius_m`` of the segment a-b (camera frame): a forearm, a finger."""

    def __init__(self, a_cam, b_cam, radius_m: float, rgb=(0.5, 0.5, 0.5)):
        self.a = np.asarray(a_cam, dtype=np.float32)
        self.b = np.asarray(b_cam, dtype=np.float32)
        self.r = np.float32(radius_m)
        self.rgb = np.asarray(rgb, dtype=np.float32)

    def bounds(self):
        """Spheres strung along the segment: far tighter than one sphere around a long arm."""
        length = float(np.linalg.norm(self.b - self.a))
        n = max(int(np.ceil(length / (2 * float(self.r)))), 1)
        s = (np.arange(n) + 0.5) / n
        centres = self.a[None].astype(np.float64) + s[:, None] * (self.b - self.a)
        return [(c, float(self.r) + length / (2 * n)) for c in centres]

    def hit(self, rays_cam):
        ba = self.b - self.a
        oa = -self.a
        baba = float(ba @ ba)
        bard = rays_cam @ ba
        baoa = float(ba @ oa)
        rdoa = rays_cam @ oa
        oaoa = float(oa @ oa)
        a = baba - bard * bard
        b = baba * rdoa - baoa * bard
        c = baba * oaoa - baoa * baoa - self.r**2 * baba
        h = b * b - a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            t_side = (-b - np.sqrt(h)) / a
        y = baoa + t_side * bard
        t = np.where((h >= 0) & (y > 0) & (y < baba), t_side, _INF)
        for end in (self.a, self.b):  # the hemispherical caps, as spheres
            bb = rays_cam @ end
            disc = bb * bb - (float(end @ end) - self.r**2)
            with np.errstate(invalid="ignore"):
                tc = bb - np.sqrt(disc)
            t = np.where((disc >= 0) & (tc > 0) & (tc < t), tc, t)
        return t

    def shade(self, rays_cam, t):
        p = rays_cam * t[:, None]
        ba = self.b - self.a
        s = np.clip(((p - self.a) @ ba) / float(ba @ ba), 0.0, 1.0)
        n = p - (self.a + s[:, None] * ba)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
        return np.broadcast_to(self.rgb, p.shape), n


class Plane:
    """The infinite plane n·p = offset (camera frame), seen from the side of the camera, with a
    texture of the in-plane coordinates (p·e1, p·e2, 0)."""

    def __init__(self, normal_cam, offset_m: float, texture: Texture):
        n = np.asarray(normal_cam, dtype=np.float64)
        self.n = (n / np.linalg.norm(n)).astype(np.float32)
        self.offset = np.float32(offset_m)
        helper = np.eye(3)[int(np.argmin(np.abs(self.n)))]
        e1 = np.cross(self.n, helper)
        e1 /= np.linalg.norm(e1)
        self.basis = np.stack((e1, np.cross(self.n, e1), np.zeros(3)), axis=1).astype(np.float32)
        self.texture = texture

    def bounds(self):
        return [(np.zeros(3), np.inf)]

    def hit(self, rays_cam):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = self.offset / (rays_cam @ self.n)
        return np.where(t > 0, t, _INF)

    def shade(self, rays_cam, t):
        p = rays_cam * t[:, None]
        normal = np.broadcast_to(-np.sign(self.offset) * self.n, p.shape)
        return self.texture(p @ self.basis), normal
