"""pupil-apriltags, wrapped so that its known faults cannot reach the rest of the project.

- Corners come back in OpenCV's pixel convention (pupil-apriltags' (0.5, 0.5) is the centre of
  the top-left pixel; here it is (0, 0)), in pupil's order: bottom-left, bottom-right,
  top-right, top-left of the upright tag (DESIGN.md gives their tag-frame coordinates).
- ``decode_sharpening`` is set on the C struct (the constructor truncates it to an integer).
- The detector is freed before its tag families (pupil-apriltags frees the families first and
  the C library then reads them: heap corruption at exit, pupil-labs/apriltags#39, #65).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pupil_apriltags

from fvla.calibrate.camera import FisheyeCamera
from fvla.errors import FvlaError
from fvla.render.renderer import Renderer
from fvla.render.views import view_around


class _Detector(pupil_apriltags.Detector):
    def __del__(self) -> None:
        ptr = getattr(self, "tag_detector_ptr", None)
        if ptr is None:
            return
        self.tag_detector_ptr = None
        self.libc.apriltag_detector_destroy.restype = None
        self.libc.apriltag_detector_destroy(ptr)
        for family, tf in self.tag_families.items():
            destroy = getattr(self.libc, f"{family}_destroy")
            destroy.restype = None
            destroy(tf)


@dataclass(frozen=True)
class TagDetection:
    tag_id: int
    corners_px: np.ndarray  # (4, 2), OpenCV's pixel convention, pupil's corner order
    decision_margin: float
    hamming: int


class TagDetector:
    """One tag family's detector: ``detect(gray) -> list[TagDetection]``."""

    def __init__(self, family: str = "tag36h11", quad_decimate: float = 1.0,
                 decode_sharpening: float = 0.25, refine_edges: bool = True, threads: int = 1):
        try:
            self._detector = _Detector(families=family, nthreads=threads, quad_decimate=quad_decimate,
                                       refine_edges=int(refine_edges))
        except Exception as exc:  # pupil raises bare exceptions for unknown families
            raise FvlaError(f"cannot make an AprilTag detector for {family!r}: {exc}") from None
        self._detector.tag_detector_ptr.contents.decode_sharpening = float(decode_sharpening)
        self.family = family

    def detect(self, gray: np.ndarray) -> list[TagDetection]:
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise FvlaError(f"tag detection needs a 2-D uint8 grey image, got {gray.dtype} {gray.shape}")
        found = self._detector.detect(np.ascontiguousarray(gray))
        return [TagDetection(int(d.tag_id), np.asarray(d.corners, np.float64) - 0.5,
                             float(d.decision_margin), int(d.hamming)) for d in found]


def detect_in_rectified_view(detector: TagDetector, grey: np.ndarray, camera: FisheyeCamera,
                             rays_cam: np.ndarray, tag_id: int,
                             renderer: Renderer | None = None) -> TagDetection | None:
    """Find tag ``tag_id`` again in a perspective view rendered around ``rays_cam`` (where it
    was seen), and return its corners in fisheye pixels, mapped back through the view's
    geometry. The fisheye bends a tag's straight edges, and the detector's straight-line fit
    then misplaces its corners, more the further out it lies; in the view the edges are straight."""
    view = view_around(camera, rays_cam, margin=1.6, min_px=96)
    image = (renderer or Renderer(camera)).local_view(grey, view)
    for d in detector.detect(image):
        if d.tag_id == tag_id:
            uv, valid = camera.project(view.rays_cam(d.corners_px))
            if valid.all():
                return TagDetection(d.tag_id, uv, d.decision_margin, d.hamming)
    return None
