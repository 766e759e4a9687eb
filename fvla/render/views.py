"""Virtual perspective views at the fisheye's optical centre, and the views the paper compares.

A view (DESIGN.md) is a pinhole camera whose orientation ``R_cam_view`` is the shortest-arc
rotation taking the optical axis (0, 0, 1) to the view's direction (then an optional roll about
that direction), with ``fx = fy = f`` and the principal point at ((W-1)/2, (H-1)/2). Its pixel
u has the ray ``r = normalize(U A^-1 ū)`` (the paper's Eq. 1, U = R_cam_view, A = K_view).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Sequence

import numpy as np

from fvla.calibrate.camera import FisheyeCamera, kb_dtheta_d, kb_theta_d
from fvla.calibrate.se3 import angle_between, angle_from_axis, normalize, rotation_about_z, rotation_between
from fvla.errors import FvlaError

OPTICAL_AXIS = np.array([0.0, 0.0, 1.0])


def focal_from_fov(width_px: int, hfov_deg: float) -> float:
    """Pinhole focal length (px) whose horizontal field of view is ``hfov_deg``."""
    return (width_px / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)


@dataclass(frozen=True, eq=False)
class VirtualView:
    """One rendered perspective view: where it looks, how wide, how big."""

    direction_cam: np.ndarray  # (3,) unit vector in the fisheye camera frame
    focal_px: float  # f, in output pixels
    width_px: int = 224
    height_px: int = 224
    roll_rad: float = 0.0  # rotation about the view's axis, after the shortest arc
    R_cam_view: np.ndarray = field(init=False, repr=False)  # U: view frame to camera frame

    def __post_init__(self) -> None:
        d = np.asarray(self.direction_cam, dtype=np.float64).reshape(-1)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-12:
            raise FvlaError(f"a view direction must be a finite non-zero 3-vector, got {self.direction_cam!r}")
        if not self.focal_px > 0 or self.width_px <= 0 or self.height_px <= 0:
            raise FvlaError(
                f"a view needs a positive focal and size, got f={self.focal_px}, "
                f"{self.width_px}x{self.height_px}"
            )
        object.__setattr__(self, "direction_cam", normalize(d))
        R = rotation_between(OPTICAL_AXIS, self.direction_cam)
        if self.roll_rad:
            R = R @ rotation_about_z(self.roll_rad)
        object.__setattr__(self, "R_cam_view", R)

    @classmethod
    def from_fov(cls, direction_cam: np.ndarray, hfov_deg: float, width_px: int = 224,
                 height_px: int = 224, roll_rad: float = 0.0) -> VirtualView:
        if not 0.0 < hfov_deg < 180.0:
            raise FvlaError(f"a perspective view's field of view must lie in (0, 180)°, got {hfov_deg}")
        return cls(direction_cam, focal_from_fov(width_px, hfov_deg), width_px, height_px, roll_rad)

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width_px / (2.0 * self.focal_px)))

    @property
    def K(self) -> np.ndarray:
        """The view's intrinsics A (3x3)."""
        return np.array([[self.focal_px, 0.0, (self.width_px - 1) / 2.0],
                         [0.0, self.focal_px, (self.height_px - 1) / 2.0],
                         [0.0, 0.0, 1.0]])

    def rays_cam(self, uv_px: np.ndarray) -> np.ndarray:
        """Unit rays (..., 3) in the fisheye camera frame for view pixels (..., 2)."""
        uv = np.asarray(uv_px, dtype=np.float64)
        xy = (uv - [(self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0]) / self.focal_px
        # U (x, y, 1) keeps the length of (x, y, 1), so the norm needs no second pass.
        inv_norm = 1.0 / np.sqrt(1.0 + np.einsum("...i,...i->...", xy, xy))
        U = self.R_cam_view
        return (xy @ U[:, :2].T + U[:, 2]) * inv_norm[..., None]

    def pixel_rays_cam(self) -> np.ndarray:
        """Rays (H, W, 3) of every output pixel."""
        return self.rays_cam(pixel_grid(self.width_px, self.height_px))

    def project_to_view(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pinhole projection of camera-frame points (..., 3) into this view: pixels (..., 2)
        and a mask of points in front of it."""
        p_view = np.asarray(points_cam, dtype=np.float64) @ self.R_cam_view
        z = p_view[..., 2]
        in_front = z > 1e-12
        zs = np.where(in_front, z, 1.0)
        uv = p_view[..., :2] / zs[..., None] * self.focal_px
        uv = uv + [(self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0]
        return uv, in_front


def view_frames(views: Sequence[VirtualView]) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3, 3) U and (V,) f of each view: the compiled kernels take a pixel's offset from the
    principal point, (u - cx, v - cy, 1), to its ray U diag(1/f, 1/f, 1) (u - cx, v - cy, 1)
    (``rays_kernel.ray``)."""
    return np.array([v.R_cam_view for v in views]), np.array([v.focal_px for v in views])


def centred_pixels(uv_px: np.ndarray, width_px: int, height_px: int) -> np.ndarray:
    """Pixels (..., 2) of a view of this size as (u - cx, v - cy, 1), (..., 3), for
    :func:`view_frames`."""
    uv = np.asarray(uv_px, dtype=np.float64) - [(width_px - 1) / 2.0, (height_px - 1) / 2.0]
    return np.concatenate((uv, np.ones((*uv.shape[:-1], 1))), axis=-1)


@lru_cache(maxsize=16)
def pixel_grid(width_px: int, height_px: int) -> np.ndarray:
    """(H, W, 2) pixel coordinates (u, v) of every pixel centre; cached, read-only."""
    u, v = np.meshgrid(np.arange(width_px, dtype=np.float64), np.arange(height_px, dtype=np.float64))
    grid = np.stack((u, v), axis=-1)
    grid.setflags(write=False)
    return grid


@lru_cache(maxsize=16)
def token_centres_px(width_px: int, height_px: int, patch_px: int) -> np.ndarray:
    """(T, 2) centres of the patch_px x patch_px token patches, row-major as the encoder
    flattens them: 16x16 = 256 tokens for 224x224 views and 14 px patches."""
    half = (patch_px - 1) / 2.0
    us = np.arange(0, width_px, patch_px) + half
    vs = np.arange(0, height_px, patch_px) + half
    u, v = np.meshgrid(us, vs)
    centres = np.stack((u.ravel(), v.ravel()), axis=-1)
    centres.setflags(write=False)
    return centres


@dataclass(frozen=True)
class GlobalLayout:
    """Where the whole frame lies in the S x S global view: resized to ``width_px`` x
    ``height_px`` with its top-left corner at (``x0_px``, ``y0_px``). ``fit="pad"`` keeps a
    non-square frame's aspect ratio, centred between black bars (openpi's ``resize_with_pad``);
    ``fit="stretch"`` resizes it to fill the view. A square frame fills it either way."""

    source_width_px: int
    source_height_px: int
    size_px: int
    width_px: int
    height_px: int
    x0_px: int
    y0_px: int

    @classmethod
    def fit(cls, source_width_px: int, source_height_px: int, size_px: int, fit: str = "pad") -> "GlobalLayout":
        if fit == "stretch" or source_width_px == source_height_px:
            return cls(source_width_px, source_height_px, size_px, size_px, size_px, 0, 0)
        longer = max(source_width_px, source_height_px)
        w = max(1, round(source_width_px * size_px / longer))
        h = max(1, round(source_height_px * size_px / longer))
        return cls(source_width_px, source_height_px, size_px, w, h, (size_px - w) // 2, (size_px - h) // 2)

    @property
    def fills_view(self) -> bool:
        return (self.width_px, self.height_px) == (self.size_px, self.size_px)

    def to_source_px(self, g_px: np.ndarray) -> np.ndarray:
        """Global-view pixels (..., 2) to the frame pixels they sample (``cv2.resize``'s
        pixel-centre convention: x_src = (x - x0 + 0.5) W / w - 0.5)."""
        g = np.asarray(g_px, dtype=np.float64)
        return (g - [self.x0_px, self.y0_px] + 0.5) * self._scale - 0.5

    def from_source_px(self, src_px: np.ndarray) -> np.ndarray:
        return (np.asarray(src_px, dtype=np.float64) + 0.5) / self._scale - 0.5 + [self.x0_px, self.y0_px]

    def shows(self, g_px: np.ndarray) -> np.ndarray:
        """Whether global-view pixels (..., 2) show the frame (not a bar)."""
        g = np.asarray(g_px, dtype=np.float64)
        return ((g[..., 0] >= self.x0_px - 0.5) & (g[..., 0] <= self.x0_px + self.width_px - 0.5)
                & (g[..., 1] >= self.y0_px - 0.5) & (g[..., 1] <= self.y0_px + self.height_px - 0.5))

    @property
    def _scale(self) -> np.ndarray:
        return np.array([self.source_width_px / self.width_px, self.source_height_px / self.height_px])


# -- the views the paper's baselines need ---------------------------------------------------------


def front_camera_view(hfov_deg: float = 90.0, direction_cam: np.ndarray = OPTICAL_AXIS,
                      size_px: int = 224) -> VirtualView:
    """The ordinary front-camera baseline: a 90° rectilinear view (along the optical axis
    unless told otherwise), rendered from the fisheye."""
    return VirtualView.from_fov(direction_cam, hfov_deg, size_px, size_px)


def point_view(point_cam: np.ndarray, hfov_deg: float, size_px: int = 224) -> VirtualView:
    """A view centred on a 3D point (the object-centred baseline)."""
    p = np.asarray(point_cam, dtype=np.float64)
    if np.linalg.norm(p) < 1e-9:
        raise FvlaError("cannot centre a view on the camera's optical centre itself")
    return VirtualView.from_fov(p, hfov_deg, size_px, size_px)


def random_view(camera: FisheyeCamera, rng: np.random.Generator, hfov_deg: float,
                size_px: int = 224, edge_margin_deg: float = 0.0) -> VirtualView:
    """A view in a direction drawn uniformly (by solid angle) over the valid field, at least
    ``edge_margin_deg`` inside its edge (the random-placement baseline)."""
    theta_max = camera.theta_max_rad - math.radians(edge_margin_deg)
    if theta_max <= 0.0:
        raise FvlaError(f"edge_margin_deg={edge_margin_deg} leaves no valid field to draw from")
    cos_theta = rng.uniform(math.cos(theta_max), 1.0)
    phi = rng.uniform(0.0, 2.0 * math.pi)
    sin_theta = math.sqrt(max(0.0, 1.0 - cos_theta**2))
    d = np.array([sin_theta * math.cos(phi), sin_theta * math.sin(phi), cos_theta])
    return VirtualView.from_fov(d, hfov_deg, size_px, size_px)


def clamp_to_field(direction_cam: np.ndarray, theta_limit_rad: float) -> np.ndarray:
    """Rotate a direction toward the optical axis, keeping its azimuth, until it lies at most
    ``theta_limit_rad`` off-axis (directions inside stay as they are)."""
    d = normalize(direction_cam)
    theta = float(angle_from_axis(d))
    if theta <= theta_limit_rad:
        return d
    rho = math.hypot(d[0], d[1])
    if rho < 1e-12:  # straight behind the camera: any azimuth is as good as another
        return np.array([math.sin(theta_limit_rad), 0.0, math.cos(theta_limit_rad)])
    s = math.sin(theta_limit_rad) / rho
    return np.array([d[0] * s, d[1] * s, math.cos(theta_limit_rad)])


def fisheye_resolution(camera: FisheyeCamera, theta_rad: float) -> tuple[float, float]:
    """The fisheye's pixels per radian at ``theta_rad`` off-axis: (radial, tangential).
    Past 90° the tangential one exceeds the radial: the image circle keeps growing while the
    circles of directions it maps shrink."""
    f = float(camera.K[0, 0])
    t = max(theta_rad, 1e-6)
    radial = f * float(kb_dtheta_d(np.array(t), camera.D))
    tangential = f * float(kb_theta_d(np.array(t), camera.D)) / math.sin(t) if theta_rad > 1e-3 else radial
    return radial, tangential


def view_around(camera: FisheyeCamera, points_cam: np.ndarray, max_px: int = 1600,
                margin: float = 1.15, min_px: int = 0, zoom: float = 1.0,
                pad_rad: float = 0.0) -> VirtualView:
    """A square perspective view that holds the points (or rays), centred on their mean
    direction, at ``zoom`` times the fisheye's own resolution there (1: no detail is lost)
    unless that exceeds ``max_px``: for detecting things without the fisheye's bending. Its
    half-angle is the points' spread times ``margin`` plus ``pad_rad``."""
    rays = normalize(points_cam)
    d = normalize(rays.mean(axis=0))
    half = float(angle_between(rays, d).max()) * margin + pad_rad
    half = min(half, math.radians(70.0))
    theta = float(angle_from_axis(d[None])[0])
    focal = zoom * max(fisheye_resolution(camera, theta))
    size = int(math.ceil(2 * focal * math.tan(half)))
    if size > max_px:
        focal *= max_px / size
        size = max_px
    if size < min_px:  # small things are upsampled: detectors need a few pixels per feature
        focal *= min_px / size
        size = min_px
    size += size % 2
    return VirtualView(d, focal, size, size)
