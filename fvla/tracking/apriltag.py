"""pupil-apriltags, wrapped so that its known faults cannot reach the rest of the project.

- Corners come back in OpenCV's pixel convention (pupil-apriltags' (0.5, 0.5) is the centre of
  the top-left pixel; here it is (0, 0)), in pupil's order: bottom-left, bottom-right,
  top-right, top-left of the upright tag (DESIGN.md gives their tag-frame coordinates).
- ``decode_sharpening`` is set on the C struct (the constructor truncates it to an integer), and
  so is the quad threshold's ``min_white_black_diff``, which pupil-apriltags does not expose.
- The detector is freed before its tag families (pupil-apriltags frees the families first and
  the C library then reads them: heap corruption at exit, pupil-labs/apriltags#39, #65).
"""

from __future__ import annotations

import ctypes
from collections import Counter
from dataclasses import dataclass
from typing import Collection

import numpy as np
import pupil_apriltags

from fvla.calibrate.camera import FisheyeCamera
from fvla.errors import FvlaError
from fvla.render.renderer import Renderer
from fvla.render.views import view_around


class _QuadThreshParams(ctypes.Structure):
    """apriltag.h's ``apriltag_quad_thresh_params``."""

    _fields_ = [("min_cluster_pixels", ctypes.c_int), ("max_nmaxima", ctypes.c_int),
                ("critical_rad", ctypes.c_float), ("cos_critical_rad", ctypes.c_float),
                ("max_line_fit_mse", ctypes.c_float), ("min_white_black_diff", ctypes.c_int),
                ("deglitch", ctypes.c_int)]


class _DetectorStruct(ctypes.Structure):
    """The head of apriltag.h's ``apriltag_detector``, as far as its quad threshold parameters
    (pupil-apriltags' own ctypes view stops before them)."""

    _fields_ = [("nthreads", ctypes.c_int), ("quad_decimate", ctypes.c_float), ("quad_sigma", ctypes.c_float),
                ("refine_edges", ctypes.c_int), ("decode_sharpening", ctypes.c_double), ("debug", ctypes.c_int),
                ("qtp", _QuadThreshParams)]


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
    """One tag family's detector: ``detect(gray) -> list[TagDetection]``.

    ``min_white_black_diff``: the grey levels by which the brightest and darkest pixels around a
    pixel (about 12 px) must differ for it to take part in finding quads; the AprilTag library's
    default, 5, lets sensor noise in flat regions form most of the outlines it then examines.
    """

    def __init__(self, family: str = "tag36h11", quad_decimate: float = 1.0,
                 decode_sharpening: float = 0.25, refine_edges: bool = True, threads: int = 1,
                 min_white_black_diff: int = 5):
        try:
            self._detector = _Detector(families=family, nthreads=threads, quad_decimate=quad_decimate,
                                       refine_edges=int(refine_edges))
        except Exception as exc:  # pupil raises bare exceptions for unknown families
            raise FvlaError(f"cannot make an AprilTag detector for {family!r}: {exc}") from None
        if not 0 <= min_white_black_diff <= 255:
            raise FvlaError(f"min_white_black_diff must lie in 0..255 grey levels, not {min_white_black_diff}")
        struct = ctypes.cast(self._detector.tag_detector_ptr, ctypes.POINTER(_DetectorStruct)).contents
        # Writing through a view of another layout would corrupt the detector: check that it
        # reads back what was set and the library's own defaults first.
        if (struct.nthreads, struct.refine_edges, struct.qtp.max_nmaxima) != (threads, int(refine_edges), 10) \
                or abs(struct.quad_decimate - quad_decimate) > 1e-6 or abs(struct.qtp.max_line_fit_mse - 10.0) > 1e-6:
            raise FvlaError("this pupil-apriltags lays out its detector unlike AprilTag 3's apriltag.h; "
                            "install the tested one: pip install 'pupil-apriltags==1.0.4.post11'")
        struct.decode_sharpening = float(decode_sharpening)
        struct.qtp.min_white_black_diff = int(min_white_black_diff)
        self.family = family

    def detect(self, gray: np.ndarray) -> list[TagDetection]:
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise FvlaError(f"tag detection needs a 2-D uint8 grey image, got {gray.dtype} {gray.shape}")
        found = self._detector.detect(np.ascontiguousarray(gray))
        return [TagDetection(int(d.tag_id), np.asarray(d.corners, np.float64) - 0.5,
                             float(d.decision_margin), int(d.hamming)) for d in found]


class ViewDetector:
    """Detection in a magnified view, faster: quads found at ``quad_decimate`` (pupil-apriltags
    takes 1, 1.5 or a whole number; their edges are still refined at full resolution), and the
    view searched again at full resolution where that pass misses a tag the caller expects (the
    tracker: those its gripper showed in the last frame) or finds none of those looked for well
    enough to use. Decimation loses a few tags outright, mostly steeply tilted or small ones, or
    decodes them with too low a margin; a gripper must lose neither its pose nor its tags for it.
    ``detect(gray, wanted, min_margin, max_hamming, expected)``; the other arguments as
    :class:`TagDetector`'s."""

    def __init__(self, family: str, quad_decimate: float, **settings):
        self.fast = TagDetector(family, quad_decimate=quad_decimate, **settings)
        self.full = TagDetector(family, **settings) if quad_decimate > 1 else self.fast
        self.passes = Counter()  # "fast", "full": views searched by each pass, for benchmarks

    def detect(self, gray: np.ndarray, wanted: Collection[int], min_margin: float = 0.0,
               max_hamming: int = 2, expected: Collection[int] = ()) -> list[TagDetection]:
        found = self.fast.detect(gray)
        self.passes["fast"] += 1
        if self.full is self.fast:
            return found
        usable = {d.tag_id for d in found if d.decision_margin >= min_margin and d.hamming <= max_hamming}
        if usable.isdisjoint(wanted) or not usable.issuperset(expected):
            self.passes["full"] += 1
            return self.full.detect(gray)
        return found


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
