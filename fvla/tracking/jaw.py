"""Views of a gripper's fingers for the open/closed classifier.

The pose-normalised jaw view is a small perspective view rendered with the project's renderer,
looking at the centre of the finger region (``gripper.json``'s jaw: the fingers reach
``finger_length_m`` back from the TCP and open to ``open_width_m``), rolled so that the
gripper's jaw axis x runs along the image's u axis and its approach axis z down the image, and
with a focal proportional to the region's distance, so that the region always spans the same
pixels. Seen from the gripper's other side the image is mirrored back, so that +x is always to
the right: the fingers look the same wherever the gripper is in the 220° field. Pixels that
cannot show the fingers (their rays meet the body first, or miss the space the fingers sweep:
:meth:`fvla.tracking.sight.JawRays.in_sight`) are blanked to the mean of the others, so the
classifier never learns the body's tags or the room, which change with the viewpoint, for the state.

The baseline the bench compares against is the plain crop: a fixed-size square of the fisheye
image centred on the projected TCP, resized to the classifier's input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.calibrate.gripper import Gripper, Jaw
from fvla.calibrate.se3 import rotation_between
from fvla.render.renderer import Renderer
from fvla.render.views import OPTICAL_AXIS, VirtualView, pixel_grid
from fvla.tracking.sight import JawRays

VIEW_KINDS = ("jaw", "crop")  # pose-normalised jaw views, or the baseline's plain crops


@dataclass(frozen=True)
class JawViewConfig:
    """How a jaw view is framed and sampled; a state model stores the one it was trained with."""

    kind: str = "jaw"  # "jaw": pose-normalised; "crop": the plain TCP crop (the bench's baseline)
    size_px: int = 48  # the classifier's input, square
    supersample: int = 2  # rendered this many times larger, then area-averaged (no aliasing)
    margin: float = 1.4  # the view spans the jaw region's larger side times this
    crop_px: float = 0.0  # "crop": the square's side in fisheye pixels (0: not set yet)
    mask: bool = True  # "jaw": blank the pixels that cannot show the fingers
    mask_region_m: float = 0.02  # the fingers' sweep reaches this far beyond their inner faces
    priors: bool = True  # "jaw": two more channels, where the fingers would show closed and open ...
    finger_thickness_m: float = 0.015  # ... were they this thick and deep

    @property
    def channels(self) -> int:
        return 3 if self.kind == "jaw" and self.priors else 1

    def __post_init__(self) -> None:
        if self.kind not in VIEW_KINDS:
            raise ValueError(f"view kind must be one of {', '.join(VIEW_KINDS)}, got {self.kind!r}")
        if self.size_px < 8 or self.supersample < 1 or self.margin <= 0 or self.crop_px < 0:
            raise ValueError("need size_px >= 8, supersample >= 1, margin > 0 and crop_px >= 0")
        if not self.mask_region_m > 0 or not self.finger_thickness_m > 0:
            raise ValueError("mask_region_m and finger_thickness_m must be positive")


def jaw_centre_gripper(jaw: Jaw) -> np.ndarray:
    """The finger region's centre in the gripper frame: halfway along the fingers."""
    return np.array([0.0, 0.0, -jaw.finger_length_m / 2.0])


def jaw_span_m(jaw: Jaw) -> float:
    """The finger region's larger side: the open jaw's width or the fingers' length."""
    return max(jaw.open_width_m, jaw.finger_length_m)


@dataclass(frozen=True, eq=False)
class JawView:
    """A rendered view's geometry, and whether its image is mirrored back left-right."""

    view: VirtualView
    mirrored: bool


def jaw_view(T_cam_gripper: np.ndarray, jaw: Jaw, config: JawViewConfig = JawViewConfig()) -> JawView:
    """The pose-normalised view of the fingers at ``T_cam_gripper`` (rendered at
    ``size_px * supersample``)."""
    T = np.asarray(T_cam_gripper, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    centre_cam = R @ jaw_centre_gripper(jaw) + t
    distance = float(np.linalg.norm(centre_cam))
    size = config.size_px * config.supersample
    focal = size * distance / (jaw_span_m(jaw) * config.margin)
    # Where the gripper's x and z axes point in the unrolled view (central differences; the
    # pinhole of a VirtualView without roll, written out: this runs once a frame per gripper).
    step = 0.25 * jaw.finger_length_m
    ends = centre_cam + np.stack([R[:, 0], -R[:, 0], R[:, 2], -R[:, 2]]) * step
    ends_view = ends @ rotation_between(OPTICAL_AXIS, centre_cam / distance)
    uv = ends_view[:, :2] / ends_view[:, 2:3] * focal
    a_x, a_z = uv[0] - uv[1], uv[2] - uv[3]
    mirrored = bool(a_x[0] * a_z[1] - a_x[1] * a_z[0] < 0.0)  # seen from the gripper's -y side
    b_x = np.array([-1.0 if mirrored else 1.0, 0.0]) * np.linalg.norm(a_x)
    b_z = np.array([0.0, 1.0]) * np.linalg.norm(a_z)
    # The in-plane rotation taking (a_x, a_z) closest to (b_x, b_z) (2D Procrustes); an edge-on
    # jaw axis projects short and the approach axis decides.
    cross = a_x[0] * b_x[1] - a_x[1] * b_x[0] + a_z[0] * b_z[1] - a_z[1] * b_z[0]
    dot = float(a_x @ b_x + a_z @ b_z)
    psi = math.atan2(cross, dot)
    # Rolling the view by r turns its image by -r.
    return JawView(VirtualView(centre_cam, focal, size, size, roll_rad=-psi), mirrored)


def crop_side_px(camera: FisheyeCamera, T_cam_gripper: np.ndarray, jaw: Jaw, margin: float) -> float:
    """The fisheye pixels a square centred on the projected TCP needs to hold the jaw region
    at this pose (the bench sizes the baseline's fixed crop from a clip's median)."""
    T = np.asarray(T_cam_gripper, dtype=np.float64)
    half_w, length = jaw.open_width_m / 2.0, jaw.finger_length_m
    corners_g = np.array([[sx * half_w, 0.0, z] for sx in (-1.0, 1.0) for z in (0.0, -length)])
    uv, _ = camera.project(corners_g @ T[:3, :3].T + T[:3, 3])
    tcp, _ = camera.project(T[:3, 3][None])
    return float(2.0 * np.abs(uv - tcp).max() * margin)


class JawRenderer:
    """Renders the classifier's input (channels, size_px, size_px), float32 in [0, 1], for a
    frame and a pose: the grey view, then (with ``priors``) where closed and open fingers would show."""

    def __init__(self, camera: FisheyeCamera, gripper: Gripper, config: JawViewConfig) -> None:
        if config.kind == "crop" and not config.crop_px > 0:
            raise ValueError("a crop view needs crop_px > 0")
        self.camera = camera
        self.gripper = gripper
        self.jaw = gripper.jaw
        self.config = config
        self._renderer = Renderer(camera)
        # The output pixels' centres in the rendered (supersampled) view, from its centre.
        size = config.size_px * config.supersample
        self._out_xy = ((pixel_grid(config.size_px, config.size_px) + 0.5) * config.supersample - 0.5
                        - (size - 1) / 2.0).reshape(-1, 2)

    def render(self, grey: np.ndarray, T_cam_gripper: np.ndarray) -> np.ndarray:
        return self._render(grey, T_cam_gripper, None)[0]

    def render_with_scene(self, grey: np.ndarray, scene: np.ndarray, T_cam_gripper: np.ndarray,
                          tolerance: float, gain: float = 1.0) -> tuple[np.ndarray, float, int]:
        """The view (as :meth:`render`), and how much of the place where the open fingers would
        show, and nothing of the gripper would were they not open
        (:meth:`~fvla.tracking.sight.JawRays.clear_of_gripper`), shows the ``scene`` behind the
        grippers (:mod:`fvla.tracking.background`) at the frame's exposure (``gain`` times the
        scene's): the share of those pixels within ``tolerance`` (grey, in [0, 1]) of it, and how
        many pixels that place has where the scene is known (NaN and 0 where it has none). A
        "jaw" view with priors only."""
        if self.config.kind != "jaw" or not self.config.priors:
            raise ValueError("the open place is known only in jaw views with priors")
        return self._render(grey, T_cam_gripper, (scene, tolerance, gain))

    def _render(self, grey: np.ndarray, T_cam_gripper: np.ndarray,
                scene: tuple[np.ndarray, float, float] | None) -> tuple[np.ndarray, float, int]:
        c = self.config
        if c.kind == "crop":
            tcp, valid = self.camera.project(np.asarray(T_cam_gripper, dtype=np.float64)[:3, 3][None])
            side = max(int(round(c.crop_px)), 2)
            patch = cv2.getRectSubPix(grey, (side, side), tuple(float(v) for v in tcp[0])) if valid[0] \
                else np.zeros((side, side), np.uint8)
            out = cv2.resize(patch, (c.size_px, c.size_px), interpolation=cv2.INTER_AREA)
            return out[None].astype(np.float32) / 255.0, float("nan"), 0
        jv = jaw_view(T_cam_gripper, self.jaw, c)
        images = (grey,) if scene is None else (grey, scene[0])
        patches = self._renderer.local_view_of_images(images, jv.view)
        small = [cv2.resize(patch, (c.size_px, c.size_px), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
                 for patch in patches]
        out = small[0]
        planes = [out]
        empty, place_px = float("nan"), 0
        if c.mask or c.priors:
            v = jv.view
            rays_view = np.column_stack((self._out_xy / v.focal_px, np.ones(len(self._out_xy))))
            rays = JawRays.cast(rays_view @ v.R_cam_view.T, self.gripper, T_cam_gripper)
            shape = out.shape
            sight = rays.in_sight(c.mask_region_m).reshape(shape)
            if c.priors:
                planes += [rays.fingers(w, c.finger_thickness_m).reshape(shape).astype(np.float32)
                           for w in (self.jaw.closed_width_m, self.jaw.open_width_m)]
            if scene is not None:
                # The open place's pixels with nothing of the gripper behind them: there alone a
                # jaw that is not open shows the scene. Where the scene is not known (0) the place
                # tells neither way: judged there, it would read as something standing in it.
                # (eroded by a pixel: the sampling blends an unknown neighbour into the edge's values)
                known = cv2.erode((patches[1] > 0).astype(np.float32), np.ones((3, 3), np.uint8))
                known = cv2.resize(known, (c.size_px, c.size_px), interpolation=cv2.INTER_AREA) > 1.0 - 1e-6
                place = (planes[2] > 0.5) & rays.clear_of_gripper(c.finger_thickness_m).reshape(shape) & known
                shows_scene = np.abs(out - small[1] * scene[2]) <= scene[1]
                place_px = int(place.sum())
                empty = float((shows_scene & place).sum() / place_px) if place_px else float("nan")
            if c.mask:
                out[~sight] = out[sight].mean() if sight.any() else out.mean()
        stack = np.stack(planes)
        return (np.ascontiguousarray(stack[:, :, ::-1]) if jv.mirrored else stack), empty, place_px
