"""Ray-cast fisheye images of simple scenes with known geometry.

Every pixel's ray comes from the calibrated model (``FisheyeCamera.unproject``) and is shaded
by a function of the ray, so the image is exactly what the lens would see: no rasterise-then-
warp approximation. Two scenes:

- :func:`great_circle_shader`: a spherical checkerboard whose edges are great circles; every
  great circle is a straight line in any perspective view, which is what the renderer's tests
  check.
- :class:`TabletopScene`: a camera above a checkered table in a room, with coloured spheres at
  given points (tool points): the embedded default frame of ``fvla-render sheet``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from fvla.calibrate.camera import FisheyeCamera

Shader = Callable[[np.ndarray], np.ndarray]  # rays (N, 3) -> linear RGB (N, 3) in [0, 1]


def render_fisheye(camera: FisheyeCamera, shader: Shader, supersample: int = 1,
                   rows_per_chunk: int = 128) -> np.ndarray:
    """A (H, W, 3) uint8 image (RGB) of ``shader`` seen through ``camera``; black outside the
    valid image circle. ``supersample`` s averages s x s rays per pixel."""
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    image = np.zeros((camera.height, camera.width, 3), dtype=np.uint8)
    u = np.arange(camera.width, dtype=np.float64)
    for r0 in range(0, camera.height, rows_per_chunk):
        v = np.arange(r0, min(r0 + rows_per_chunk, camera.height), dtype=np.float64)
        acc = np.zeros((len(v), camera.width, 3))
        for dv in offsets:
            for du in offsets:
                uu, vv = np.meshgrid(u + du, v + dv)
                rays, valid = camera.unproject(np.stack((uu, vv), axis=-1))
                colour = np.zeros(rays.shape)
                colour[valid] = shader(rays[valid])
                acc += colour
        image[r0:r0 + len(v)] = np.clip(acc / supersample**2 * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return image


def great_circle_shader(normals: np.ndarray, edge_width_rad: float,
                        dark: float = 0.1, light: float = 0.9) -> Shader:
    """Grey checkerboard on the sphere: the sign of the product of r·n_k over the planes
    through the centre with normals ``normals`` (K, 3), each edge a linear ramp
    ``edge_width_rad`` wide in angle (so that sampling it needs no anti-aliasing)."""
    n = np.asarray(normals, dtype=np.float64)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)

    def shade(rays: np.ndarray) -> np.ndarray:
        s = np.ones(len(rays))
        for normal in n:
            s *= np.clip(np.arcsin(np.clip(rays @ normal, -1, 1)) / (edge_width_rad / 2), -1, 1)
        grey = dark + (light - dark) * (0.5 + 0.5 * s)
        return np.repeat(grey[:, None], 3, axis=1)

    return shade


@dataclass(frozen=True)
class Sphere:
    centre_cam: tuple[float, float, float]
    radius_m: float
    rgb: tuple[float, float, float]


@dataclass(frozen=True)
class TabletopScene:
    """A camera looking down (its +z) at a table, inside a room.

    The camera frame is the scene frame: the table top is the plane z = ``table_z_m``, the
    floor z = ``floor_z_m``, the ceiling z = ``ceiling_z_m`` (negative: behind the camera), the
    walls x = ±``wall_x_m`` and y = ±``wall_y_m``.
    """

    table_z_m: float = 0.75
    table_half_x_m: float = 0.9
    table_half_y_m: float = 0.55
    table_square_m: float = 0.05
    floor_z_m: float = 1.6
    ceiling_z_m: float = -1.0
    wall_x_m: float = 2.0
    wall_y_m: float = 2.0
    spheres: tuple[Sphere, ...] = field(default_factory=tuple)
    pixel_rad: float = 1.0 / 500.0  # a pixel's angular size, for the anti-aliasing of edges

    def shade(self, rays: np.ndarray) -> np.ndarray:
        n = len(rays)
        depth = np.full(n, np.inf)
        colour = np.zeros((n, 3))
        with np.errstate(divide="ignore", invalid="ignore"):
            self._planes(rays, depth, colour)
            self._table(rays, depth, colour)
            for sphere in self.spheres:
                self._sphere(rays, sphere, depth, colour)
        return colour

    def _checker(self, a: np.ndarray, b: np.ndarray, square: float, t: np.ndarray) -> np.ndarray:
        """Soft checker in [0, 1]: edges blur over one pixel's footprint at distance t."""
        s = np.sin(np.pi * a / square) * np.sin(np.pi * b / square)
        width = np.pi * t * self.pixel_rad / square
        return 0.5 + 0.5 * np.clip(s / np.maximum(width, 1e-6), -1.0, 1.0)

    def _hit(self, t: np.ndarray, depth: np.ndarray) -> np.ndarray:
        return np.isfinite(t) & (t > 0) & (t < depth)

    def _planes(self, rays: np.ndarray, depth: np.ndarray, colour: np.ndarray) -> None:
        faces = [  # axis, offset, base colour, checker square
            (2, self.floor_z_m, (0.35, 0.35, 0.38), 0.4),
            (2, self.ceiling_z_m, (0.85, 0.85, 0.8), 0.6),
            (0, self.wall_x_m, (0.55, 0.65, 0.8), 0.3),
            (0, -self.wall_x_m, (0.8, 0.7, 0.5), 0.3),
            (1, self.wall_y_m, (0.6, 0.8, 0.6), 0.3),
            (1, -self.wall_y_m, (0.8, 0.55, 0.6), 0.3),
        ]
        for axis, offset, base, square in faces:
            t = offset / rays[:, axis]
            hit = self._hit(t, depth)
            p = rays[hit] * t[hit, None]
            a, b = [p[:, k] for k in range(3) if k != axis]
            c = self._checker(a, b, square, t[hit])
            colour[hit] = np.asarray(base) * (0.7 + 0.3 * c[:, None])
            depth[hit] = t[hit]

    def _table(self, rays: np.ndarray, depth: np.ndarray, colour: np.ndarray) -> None:
        t = self.table_z_m / rays[:, 2]
        hit = self._hit(t, depth)
        p = rays * t[:, None]
        hit &= (np.abs(p[:, 0]) <= self.table_half_x_m) & (np.abs(p[:, 1]) <= self.table_half_y_m)
        c = self._checker(p[hit, 0], p[hit, 1], self.table_square_m, t[hit])
        wood = np.array([0.75, 0.55, 0.35])
        colour[hit] = wood * (0.45 + 0.55 * c[:, None])
        depth[hit] = t[hit]

    def _sphere(self, rays: np.ndarray, sphere: Sphere, depth: np.ndarray, colour: np.ndarray) -> None:
        c = np.asarray(sphere.centre_cam)
        b = rays @ c
        disc = b * b - (c @ c - sphere.radius_m**2)
        t = b - np.sqrt(np.where(disc >= 0, disc, np.nan))
        hit = self._hit(t, depth)
        p = rays[hit] * t[hit, None]
        normal = (p - c) / sphere.radius_m
        light = np.clip(normal @ np.array([0.3, -0.5, -0.8]), 0.0, 1.0)
        colour[hit] = np.asarray(sphere.rgb) * (0.35 + 0.65 * light[:, None])
        depth[hit] = t[hit]
