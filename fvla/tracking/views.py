"""Where the detector looks: a magnified view around each tracked gripper, and a set of views
tiling the whole valid field for grippers that are lost (or not yet found)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.camera import FisheyeCamera
from fvla.calibrate.gripper import Gripper
from fvla.render.views import VirtualView, view_around
from fvla.tracking.config import DetectConfig


@dataclass(frozen=True)
class SearchTile:
    """A crop of the raw fisheye image, ``image[y0:y1, x0:x1]``."""

    name: str  # "tile:<k>"; recorded with what it finds
    x0: int
    y0: int
    x1: int
    y1: int


def search_tiles(camera: FisheyeCamera, tile_px: int, overlap_px: int) -> list[SearchTile]:
    """Crops of the fisheye image, overlapping by ``overlap_px`` (so that any tag smaller than
    that lies whole inside one), that together cover the valid image circle.

    The search runs on the raw fisheye rather than on rectified views: perspective tiles of the
    220° field hold three to four times the fisheye's own pixels (the stretch toward their
    corners, the squares' overlap), and a small tag barely bends. Its corners are only a seed:
    they are detected again in the gripper's rectified view before they make a pose."""
    w, h = camera.size
    rim_px = _rim_radius_px(camera)
    centre = np.array([camera.K[0, 2], camera.K[1, 2]])
    step = max(1, tile_px - overlap_px)
    xs = list(range(0, max(1, w - overlap_px), step))
    ys = list(range(0, max(1, h - overlap_px), step))
    tiles = []
    for y0 in ys:
        for x0 in xs:
            x1, y1 = min(w, x0 + tile_px), min(h, y0 + tile_px)
            nearest = np.clip(centre, [x0, y0], [x1 - 1, y1 - 1])  # the crop's point nearest the centre
            if np.linalg.norm(nearest - centre) <= rim_px:
                tiles.append(SearchTile(f"tile:{len(tiles)}", x0, y0, x1, y1))
    return tiles


def _rim_radius_px(camera: FisheyeCamera) -> float:
    uv, _ = camera.project(np.array([[math.sin(camera.theta_max_rad), 0.0, math.cos(camera.theta_max_rad)]]))
    return float(np.linalg.norm(uv[0] - camera.K[:2, 2])) + 2.0


def facing_tags(gripper: Gripper, T_cam_gripper: np.ndarray, camera: FisheyeCamera) -> list[int]:
    """Tags whose front faces the camera and whose centre lies inside the valid field."""
    return [tag_id for tag_id, T_gripper_tag in zip(gripper.tag_ids, gripper.T_gripper_tag)
            if _faces_camera(T_cam_gripper @ T_gripper_tag, camera)]


def _faces_camera(T_cam_tag: np.ndarray, camera: FisheyeCamera) -> bool:
    # z points into the tag: it faces us when z points away from the camera
    return bool(T_cam_tag[:3, 3] @ T_cam_tag[:3, 2] > 0
                and float(se3.angle_from_axis(T_cam_tag[:3, 3])) <= camera.theta_max_rad)


def facing_finger_corners(gripper: Gripper, T_cam_gripper: np.ndarray, camera: FisheyeCamera) -> list[np.ndarray]:
    """The corners (4, 3) in the gripper frame of the finger tags that would face the camera,
    at both ends of the jaw's travel (the view must hold them however far it is open)."""
    out = []
    jaw = gripper.jaw
    for f in gripper.finger_tags:
        if _faces_camera(T_cam_gripper @ f.T_gripper_tag((jaw.open_width_m + jaw.closed_width_m) / 2), camera):
            out += [f.corners_gripper(jaw.closed_width_m), f.corners_gripper(jaw.open_width_m)]
    return out


def gripper_view(camera: FisheyeCamera, gripper: Gripper, T_cam_gripper: np.ndarray,
                 config: DetectConfig, pad_rad: float = 0.0) -> VirtualView | None:
    """The magnified view around a gripper at a (predicted) pose: it holds the tags that face
    the camera (the fingers' too), zoomed so that the smallest spans ``target_tag_px``. None when
    no body tag would face the camera inside the valid field."""
    facing = facing_tags(gripper, T_cam_gripper, camera)
    if not facing:
        return None
    corners = gripper.tag_corners_gripper()
    quads_g = [corners[i] for i in facing] + facing_finger_corners(gripper, T_cam_gripper, camera)
    points = np.concatenate(quads_g) @ T_cam_gripper[:3, :3].T + T_cam_gripper[:3, 3]
    uv, valid = camera.project(points)
    quads = uv.reshape(-1, 4, 2)[valid.reshape(-1, 4).all(axis=1)]
    sizes = np.linalg.norm(quads - np.roll(quads, 1, axis=1), axis=2).mean(axis=1)
    tag_px = float(sizes.min()) if len(sizes) else config.target_tag_px
    zoom = float(np.clip(config.target_tag_px / max(tag_px, 1e-6), 1.0, config.max_zoom))
    return view_around(camera, points, max_px=config.track_max_px, margin=config.track_margin,
                       min_px=config.track_min_px, zoom=zoom,
                       pad_rad=math.radians(config.track_pad_deg) + pad_rad)


def predict_pose(history: list[tuple[int, np.ndarray]], t_ns: int, max_extrapolation_s: float) -> np.ndarray:
    """The pose at ``t_ns`` by constant velocity (translation and rotation) through the last two
    measured poses ``(t_ns, T_cam_gripper)``; at most ``max_extrapolation_s`` past the last
    one, and the last pose itself when only one is known or the two lie far apart."""
    t1, T1 = history[-1]
    if len(history) < 2:
        return T1
    t0, T0 = history[-2]
    dt01 = (t1 - t0) * 1e-9
    if not 0 < dt01 <= max_extrapolation_s:
        return T1
    s = min((t_ns - t1) * 1e-9, max_extrapolation_s) / dt01
    R = T1[:3, :3] @ se3.rotation_from_rotvec(s * se3.rotvec_from_rotation(T0[:3, :3].T @ T1[:3, :3]))
    return se3.transform(R, T1[:3, 3] + s * (T1[:3, 3] - T0[:3, 3]))
