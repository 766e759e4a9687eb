"""Whether the camera can see a gripper's fingers at a pose.

A jaw view shows the state only where the fingers are in sight: inside the lens's valid field and
not behind the gripper's own body (``gripper.json``'s ``body`` box, else the box its tags span) or
its declared ``occluders`` (the rail the fingers slide on, the handle, the hand holding it). The
closed jaw of a gripper seen from behind usually sits behind its body while the open one reaches
past it, so a view counts as informative when the fingers would be in sight at either end of
the travel: then what it shows (fingers, or none where open ones would be) tells the state.
Where neither could be seen the classifier would only guess, so the frame gets no evidence and
the temporal decoding carries the state across it.

Within a view, only the pixels whose rays reach the jaw's box (the space the fingers sweep)
before the body's show the state; the rest show the body's tags, the hand or the room, which
change with the viewpoint and not with the state, so the classifier is given the former alone
(:meth:`JawRays.in_sight`), with the pixels where the fingers would show, closed and open
(:meth:`JawRays.fingers`), so that it can tell the fingers' presence from their absence at
viewpoints the labelled clip never had. Of the open fingers' pixels, those with nothing of the
gripper behind them (:meth:`JawRays.clear_of_gripper`) show the scene whenever the jaw is not
open: the open-place test (:mod:`fvla.tracking.background`) counts those.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.calibrate.gripper import BodyBounds, Gripper, Jaw
from fvla.tracking.sight_kernel import slab_entry


def finger_points_gripper(jaw: Jaw, width_m: float, samples: int = 5) -> np.ndarray:
    """(2 * samples, 3) points along the middle of both fingers' distal part (10-60 % of their
    length back from the TCP) with the jaw open to ``width_m``, in the gripper frame."""
    z = -np.linspace(0.1, 0.6, samples) * jaw.finger_length_m
    return np.array([[side * width_m / 2, 0.0, zz] for side in (-1.0, 1.0) for zz in z])


def _slab_entry(origin: np.ndarray, inv: np.ndarray, box: BodyBounds) -> np.ndarray:
    """(N,) where each ray, ``inv`` (3, N) holding 1 / its direction per axis, enters ``box``
    (:func:`fvla.tracking.sight_kernel.slab_entry`)."""
    return slab_entry(np.asarray(origin, dtype=np.float64), inv, np.asarray(box.lo_gripper, dtype=np.float64),
                      np.asarray(box.hi_gripper, dtype=np.float64))


def _inverse(directions: np.ndarray) -> np.ndarray:
    d = np.ascontiguousarray(np.asarray(directions, dtype=np.float64).T)
    d[np.abs(d) < 1e-12] = 1e-12  # parallel to a slab: its planes at infinity
    return 1.0 / d


def box_entry(origin: np.ndarray, directions: np.ndarray, box: BodyBounds) -> np.ndarray:
    """(N,) the parameter t >= 0 at which ``origin + t * direction`` enters ``box`` (0 from
    inside it), inf for a ray that misses it; ``directions`` (N, 3), all in the box's frame."""
    return _slab_entry(origin, _inverse(directions), box)


def _blocked_entry(origin: np.ndarray, inv: np.ndarray, gripper: Gripper) -> np.ndarray:
    """(N,) where each ray first meets the body or an occluder (inf: none)."""
    boxes = gripper.blocking_boxes()
    t = _slab_entry(origin, inv, boxes[0])
    for box in boxes[1:]:
        np.minimum(t, _slab_entry(origin, inv, box), out=t)
    return t


def jaw_box_gripper(jaw: Jaw, region_m: float) -> BodyBounds:
    """The space the fingers sweep, in the gripper frame: from the TCP back along the fingers,
    as wide as the open jaw, ``region_m`` beyond the fingers' inner faces to either side
    (their thickness, with a margin) and deep."""
    half_x = jaw.open_width_m / 2 + region_m
    return BodyBounds(np.array([-half_x, -region_m, -jaw.finger_length_m]), np.array([half_x, region_m, region_m / 2]))


def finger_sight(camera: FisheyeCamera, gripper: Gripper, T_cam_gripper: np.ndarray, width_m: float) -> float:
    """The share of the fingers' sample points the camera sees with the jaw open to ``width_m``."""
    T = np.asarray(T_cam_gripper, dtype=np.float64)
    points_g = finger_points_gripper(gripper.jaw, width_m)
    camera_g = -T[:3, :3].T @ T[:3, 3]
    _, in_field = camera.project(points_g @ T[:3, :3].T + T[:3, 3])
    hidden = _blocked_entry(camera_g, _inverse(points_g - camera_g), gripper) < 1.0
    return float(np.mean(in_field & ~hidden))


def jaw_can_show(camera: FisheyeCamera, gripper: Gripper, T_cam_gripper: np.ndarray, min_sight: float) -> bool:
    """Whether a jaw view at this pose can show the state: at least ``min_sight`` of the fingers
    in sight with the jaw closed or open (0: always)."""
    if min_sight <= 0:
        return True
    jaw = gripper.jaw
    return max(finger_sight(camera, gripper, T_cam_gripper, w) for w in (jaw.closed_width_m, jaw.open_width_m)) \
        >= min_sight


# In the gripper frame, so the same for every view of a gripper; finding them costs a tenth of a view.
@lru_cache(maxsize=64)
def finger_boxes_gripper(gripper: Gripper, width_m: float, thickness_m: float) -> tuple[BodyBounds, BodyBounds]:
    """The two fingers of the symmetric jaw open to ``width_m`` as boxes in the gripper frame:
    ``thickness_m`` thick outward from their inner faces and as deep, from the TCP back
    ``finger_length_m``, or to the front of a blocker (the body, a declared rail) their back end
    lies in: the fingers come out of it, and a box reaching into it would claim, past its end
    (``thickness_m`` is a margin over the true thickness), pixels that show the blocker."""
    jaw = gripper.jaw
    y = np.array([-thickness_m / 2, thickness_m / 2])
    inner, outer = width_m / 2, width_m / 2 + thickness_m
    out = []
    for x in ((inner, outer), (-outer, -inner)):
        lo, hi = np.array([x[0], y[0], -jaw.finger_length_m]), np.array([x[1], y[1], 0.0])
        moved = True
        while moved:  # a rail in front of the body: out of the body, then out of the rail
            moved = False
            for box in gripper.blocking_boxes():
                overlaps = np.all(box.lo_gripper[:2] < hi[:2]) and np.all(box.hi_gripper[:2] > lo[:2])
                if overlaps and box.lo_gripper[2] <= lo[2] < box.hi_gripper[2] < hi[2]:
                    lo[2], moved = box.hi_gripper[2], True
        out.append(BodyBounds(lo, hi))
    return out[0], out[1]


def jaw_inside_gripper(jaw: Jaw, thickness_m: float) -> BodyBounds:
    """The space between the open fingers' inner faces, as deep as a finger (``thickness_m``, as
    :func:`finger_boxes_gripper`'s) and from the TCP back along the fingers: where they are
    whenever the jaw is not wide open (closed, or on what they hold)."""
    half = jaw.open_width_m / 2
    return BodyBounds(np.array([-half, -thickness_m / 2, -jaw.finger_length_m]),
                      np.array([half, thickness_m / 2, 0.0]))


@dataclass(frozen=True, eq=False)
class JawRays:
    """A view's rays (any length: unit rays are not needed) cast at a gripper: which can show
    the state, and where its fingers would show."""

    gripper: Gripper
    origin_g: np.ndarray  # (3,) the camera centre in the gripper frame
    inv_g: np.ndarray  # (3, N) 1 / the rays' directions in the gripper frame, per axis

    @classmethod
    def cast(cls, rays_cam: np.ndarray, gripper: Gripper, T_cam_gripper: np.ndarray) -> JawRays:
        """``rays_cam`` (N, 3) in the camera frame."""
        T = np.asarray(T_cam_gripper, dtype=np.float64)
        return cls(gripper, -T[:3, :3].T @ T[:3, 3], _inverse(np.asarray(rays_cam).reshape(-1, 3) @ T[:3, :3]))

    @cached_property
    def _blocked_t(self) -> np.ndarray:
        return _blocked_entry(self.origin_g, self.inv_g, self.gripper)

    def _unblocked_before(self, t: np.ndarray) -> np.ndarray:
        """The rays that reach ``t`` before the body or an occluder."""
        return np.isfinite(t) & (t <= self._blocked_t)

    def in_sight(self, region_m: float) -> np.ndarray:
        """(N,) bool: the ray reaches the jaw's box (:func:`jaw_box_gripper`) before the body's
        or an occluder's, so that what it sees can show the state."""
        return self._unblocked_before(_slab_entry(self.origin_g, self.inv_g, jaw_box_gripper(self.gripper.jaw, region_m)))

    def fingers(self, width_m: float, thickness_m: float) -> np.ndarray:
        """(N,) bool: the ray would meet a finger of the jaw open to ``width_m`` before the body
        (:func:`finger_boxes_gripper`: where the fingers would show in the image)."""
        right, left = finger_boxes_gripper(self.gripper, width_m, thickness_m)
        return self._unblocked_before(np.minimum(_slab_entry(self.origin_g, self.inv_g, right),
                                                 _slab_entry(self.origin_g, self.inv_g, left)))

    def clear_of_gripper(self, thickness_m: float) -> np.ndarray:
        """(N,) bool: the ray meets neither the body nor an occluder, nor the space between the
        open fingers' inner faces (:func:`jaw_inside_gripper`), where closed or holding fingers
        would be: of the pixels where open fingers would show (:meth:`fingers`), these alone
        show the scene behind the gripper whenever the jaw is not open. Seen from behind and
        aside, a held finger lines up with the open one's place, and seen from the front the
        body stands behind it."""
        inside = _slab_entry(self.origin_g, self.inv_g, jaw_inside_gripper(self.gripper.jaw, thickness_m))
        return ~np.isfinite(self._blocked_t) & ~np.isfinite(inside)
