"""Finding a calibration target in a fisheye image: which target points are seen, and where.

- Checkerboard: OpenCV's ``findChessboardCornersSB`` for the full board. When the full board is
  not found (cut off by the image edge, or too oblique, which is where a wide lens needs corners
  most), the largest sub-grid the detector finds is used instead. A sub-grid cannot say which
  squares of the board it covers, but it need not: each view has its own pose, and a grid of the
  same spacing shifted by whole squares is the same set of points in another pose.
- AprilGrid: every tag36h11 tag of the grid that pupil-apriltags decodes, four corners each, in
  the target frame of DESIGN.md; partial and oblique views are fine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.camera import FisheyeCamera
from fvla.calibrate.target import AprilGrid, Checkerboard, Target
from fvla.errors import FvlaError
from fvla.render.renderer import Renderer
from fvla.render.views import view_around

MIN_PARTIAL_CORNERS = (3, 4)  # the smallest sub-grid of a checkerboard worth a view


@dataclass(frozen=True)
class BoardView:
    """The target seen in one image."""

    frame: int  # the image's index in its input (video frame or sorted image file)
    name: str  # what the report calls it (file name or "frame 123")
    points_target: np.ndarray  # (N, 3) target-frame points, metres
    uv_px: np.ndarray  # (N, 2) where they were seen, OpenCV's pixel convention
    partial: bool  # fewer than all of the target's points


class BoardDetector:
    def __init__(self, target: Target, partial: bool = True, exhaustive: bool = True,
                 quad_decimate: float = 1.0, max_detect_px: int = 0, threads: int = 1):
        """``partial``: look for sub-grids of a checkerboard the full board is not found in;
        ``exhaustive``: OpenCV's slower search, which finds boards at the lens's edge that the
        quick one misses; ``max_detect_px``: find a checkerboard in a copy shrunk to this size
        (0: full size), then refine its corners at full resolution."""
        self.target = target
        self.options = dict(partial=partial, exhaustive=exhaustive, quad_decimate=quad_decimate,
                            max_detect_px=max_detect_px, threads=threads)
        self.partial = partial
        self.max_detect_px = max_detect_px
        self._cb_flags = (cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY) if exhaustive else 0
        if isinstance(target, AprilGrid):
            from fvla.tracking.apriltag import TagDetector  # only AprilGrids need pupil-apriltags

            self._tags = TagDetector(target.tag_family, quad_decimate=quad_decimate, threads=threads)
            self._corners = target.tag_corners_target()

    def with_options(self, **options) -> BoardDetector:
        return BoardDetector(self.target, **{**self.options, **options})

    def all_points_target(self) -> np.ndarray:
        if isinstance(self.target, AprilGrid):
            return np.concatenate(list(self._corners.values()))
        return self.target.corners_target()

    def detect(self, grey: np.ndarray, frame: int = 0, name: str = "") -> BoardView | None:
        if grey.ndim != 2 or grey.dtype != np.uint8:
            raise FvlaError(f"board detection needs a 2-D uint8 grey image, got {grey.dtype} {grey.shape}")
        name = name or f"frame {frame}"
        if isinstance(self.target, AprilGrid):
            return self._detect_grid(grey, frame, name)
        return self._detect_checkerboard(grey, frame, name)

    def _detect_grid(self, grey: np.ndarray, frame: int, name: str) -> BoardView | None:
        points, uv = [], []
        for d in self._tags.detect(grey):
            if d.tag_id in self._corners and d.hamming == 0:
                points.append(self._corners[d.tag_id])
                uv.append(d.corners_px)
        if not points:
            return None
        return BoardView(frame, name, np.concatenate(points), np.concatenate(uv),
                         partial=len(points) < len(self._corners))

    def _detect_checkerboard(self, grey: np.ndarray, frame: int, name: str) -> BoardView | None:
        board: Checkerboard = self.target
        flags = self._cb_flags
        sizes = [(board.rows, board.cols)]
        if self.partial:
            sizes += [(r, c) for r in range(board.rows, MIN_PARTIAL_CORNERS[0] - 1, -1)
                      for c in range(board.cols, MIN_PARTIAL_CORNERS[0] - 1, -1)
                      if (r, c) != (board.rows, board.cols) and r * c >= MIN_PARTIAL_CORNERS[0] * MIN_PARTIAL_CORNERS[1]]
            sizes.sort(key=lambda rc: -rc[0] * rc[1])
        shrink = 1
        if self.max_detect_px and max(grey.shape) > self.max_detect_px:
            shrink = int(math.ceil(max(grey.shape) / self.max_detect_px))
        small = cv2.resize(grey, (grey.shape[1] // shrink, grey.shape[0] // shrink),
                           interpolation=cv2.INTER_AREA) if shrink > 1 else grey
        for rows, cols in sizes:  # the detector finds a grid either way round
            ok, corners = cv2.findChessboardCornersSB(small, (cols, rows), flags=flags)
            if ok:
                uv = corners.reshape(-1, 2).astype(np.float64)
                if shrink > 1:
                    uv = _refine_corners(grey, (uv + 0.5) * shrink - 0.5, rows, cols)
                sub = Checkerboard(rows=rows, cols=cols, square_m=board.square_m)
                return BoardView(frame, name, sub.corners_target(), uv,
                                 partial=(rows, cols) != (board.rows, board.cols))
        return None


def _refine_corners(grey: np.ndarray, uv: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """Sub-pixel corners at full resolution, in a window a third of the smallest square."""
    grid = uv.reshape(rows, cols, 2)
    steps = [np.linalg.norm(np.diff(grid, axis=a), axis=-1).min() for a in (0, 1) if grid.shape[a] > 1]
    half = int(max(2, min(steps) / 3))
    pts = uv.astype(np.float32).reshape(-1, 1, 2)
    cv2.cornerSubPix(grey, pts, (half, half), (-1, -1),
                     (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 0.01))
    return pts.reshape(-1, 2).astype(np.float64)

def detect_rectified(detector: BoardDetector, grey: np.ndarray, camera: FisheyeCamera,
                     T_cam_target: np.ndarray, view: BoardView) -> BoardView | None:
    """Detect the target again in a rectified view around where it was seen, and map the
    corners back to fisheye pixels through the view's geometry. A fisheye bends the target's
    straight edges, and detectors that fit straight lines to them misplace corners, more the
    further out they lie; in the perspective view the edges are straight."""
    points = detector.all_points_target()
    p_cam = points @ T_cam_target[:3, :3].T + T_cam_target[:3, 3]
    if (se3.angle_from_axis(p_cam) > camera.theta_max_rad).any():
        p_cam = view.points_target @ T_cam_target[:3, :3].T + T_cam_target[:3, 3]
    rect = view_around(camera, p_cam)
    image = Renderer(camera).local_view(grey, rect)
    found = detector.detect(image, view.frame, view.name)
    if found is None:
        return None
    uv, valid = camera.project(rect.rays_cam(found.uv_px))
    if not valid.all():
        return None
    return BoardView(view.frame, view.name, found.points_target, uv, found.partial)
