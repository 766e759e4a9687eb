"""The scene behind the grippers: ``background.png``, written by the detect stage.

The camera is fixed, so a pixel's median over an episode is the scene there, unless something
stays in front of it most of the time. A gripper (and the hand holding it) often does: a hand
rests open in one place for a good part of a clip. So each sampled frame leaves out the pixels
its tracked grippers may cover (their body, their occluders and the open jaw's sweep, each box
grown by a pad for the pose's error), and the median is taken over the samples that remain.
Frames where some gripper has no measured pose are not sampled: it could be anywhere.

The state stage compares the place where a gripper's open fingers would show with this scene
(:meth:`fvla.tracking.jaw.JawRenderer.render_with_scene`): where that place shows the empty
scene, the jaw is not open, whatever the clip's views taught the classifier.

The samples' exposures differ (auto-exposure); the median is the scene at a typical exposure, and
each frame is compared with it scaled by :func:`scene_gain`.

Pixels that no sampled frame showed free are 0 in the image (the scene's own pixels are 1..255),
which reads as "not known"; so are those where the samples that showed it free disagree with the
median (the scene changed during the episode: an object was put down or taken away).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.calibrate.gripper import Gripper
from fvla.errors import FvlaError
from fvla.files import write_bytes_atomic

FILE = "background.png"
UNKNOWN = 0  # a pixel no sampled frame showed free


def cover_boxes_gripper(gripper: Gripper, pad_m: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The boxes ``(lo, hi)`` in the gripper frame a gripper may cover: its body and occluders
    and the open jaw's sweep between the fingers' inner faces (they reach ``finger_length_m``
    back from the TCP), each grown by ``pad_m``, which must cover the fingers' own thickness."""
    jaw = gripper.jaw
    boxes = [(np.asarray(b.lo_gripper, float), np.asarray(b.hi_gripper, float)) for b in gripper.blocking_boxes()]
    half = jaw.open_width_m / 2.0
    boxes.append((np.array([-half, 0.0, -jaw.finger_length_m]), np.array([half, 0.0, 0.0])))
    return [(lo - pad_m, hi + pad_m) for lo, hi in boxes]


def _box_edge_points(lo: np.ndarray, hi: np.ndarray, per_edge: int = 9) -> np.ndarray:
    """Points along a box's twelve edges: a fisheye bends them, so their hull needs more than corners."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    s = np.linspace(0.0, 1.0, per_edge)[:, None]
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if np.count_nonzero(corners[a] != corners[b]) == 1]
    return np.concatenate([corners[a] + (corners[b] - corners[a]) * s for a, b in edges])


def cover_mask(camera: FisheyeCamera, gripper: Gripper, T_cam_gripper: np.ndarray, pad_m: float,
               shape: tuple[int, int], out: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: the pixels the gripper at ``T_cam_gripper`` may cover (OR-ed into ``out``)."""
    mask = np.zeros(shape, np.uint8) if out is None else out.view(np.uint8)
    T = np.asarray(T_cam_gripper, float)
    for lo, hi in cover_boxes_gripper(gripper, pad_m):
        uv, valid = camera.project(_box_edge_points(lo, hi) @ T[:3, :3].T + T[:3, 3])
        if valid.sum() >= 3:
            hull = cv2.convexHull(np.round(uv[valid]).astype(np.int32))
            cv2.fillConvexPoly(mask, hull, 1)
    return mask.view(bool)


class SceneSampler:
    """Collects up to ``samples`` frames spread over a ``frames``-long episode, each with the
    pixels its grippers may cover, and gives their median (:meth:`scene`)."""

    def __init__(self, camera: FisheyeCamera, grippers: list[Gripper], frames: int, samples: int, pad_m: float) -> None:
        self.camera, self.grippers, self.pad_m = camera, grippers, pad_m
        self.every = max(1, -(-frames // samples)) if samples > 0 else 0  # ceil: at most `samples`
        self.images: list[np.ndarray] = []
        self.covered: list[np.ndarray] = []
        self._due = 0

    def offer(self, index: int, grey: np.ndarray, poses: dict[str, np.ndarray | None]) -> None:
        """A frame and its grippers' measured poses (None: not measured); kept when due and every
        gripper was measured."""
        if not self.every or index < self._due or any(poses.get(g.name) is None for g in self.grippers):
            return
        covered = np.zeros(grey.shape[:2], bool)
        for g in self.grippers:
            cover_mask(self.camera, g, poses[g.name], self.pad_m, grey.shape[:2], out=covered)
        self.images.append(grey.copy())
        self.covered.append(covered)
        self._due = max(self._due + self.every, index + 1)  # a frame passed over does not push the rest back

    def scene(self, min_samples: int, tolerance: float, agreement: float) -> np.ndarray | None:
        """The median scene (uint8, UNKNOWN where no sample showed it free, or too few of those
        that did agreed with it: :func:`settled`), None with fewer than ``min_samples`` samples."""
        if len(self.images) < max(min_samples, 1):
            return None
        images, covered = np.stack(self.images), np.stack(self.covered)
        return settled(images, covered, masked_median(images, covered), tolerance, agreement)


def masked_median(images: np.ndarray, covered: np.ndarray, rows: int = 128) -> np.ndarray:
    """Per pixel, the median of the (N, H, W) uint8 ``images`` where not ``covered``; UNKNOWN
    where every sample was covered. In bands of ``rows`` rows, to bound the memory."""
    n, h, w = images.shape
    out = np.empty((h, w), np.uint8)
    for a in range(0, h, rows):
        band = images[:, a:a + rows].astype(np.float32)
        band[covered[:, a:a + rows]] = np.nan
        free = ~covered[:, a:a + rows].all(axis=0)
        med = np.zeros(band.shape[1:], np.float32)
        if free.any():
            med[free] = np.nanmedian(band[:, free], axis=0)
        out[a:a + rows] = np.where(free, np.clip(np.rint(med), 1, 255), UNKNOWN).astype(np.uint8)
    return out


def settled(images: np.ndarray, covered: np.ndarray, scene: np.ndarray, tolerance: float, agreement: float,
            rows: int = 128) -> np.ndarray:
    """``scene`` with UNKNOWN where fewer than ``agreement`` of the samples that showed a pixel
    free lie within ``tolerance`` (grey, in [0, 1]) of it, each at its own exposure: the scene
    there changed during the episode (an object put down or taken away), so frames from before or
    after the change would read the difference as something in front of it."""
    gains = np.array([scene_gain(image, scene) for image in images], np.float32)[:, None, None]
    out = scene.copy()
    h = scene.shape[0]
    for a in range(0, h, rows):
        band = images[:, a:a + rows].astype(np.float32)
        free = ~covered[:, a:a + rows]
        near = np.abs(band - gains * scene[a:a + rows].astype(np.float32)) <= tolerance * 255.0
        shown = free.sum(axis=0)
        agreed = (near & free).sum(axis=0)
        out[a:a + rows][(shown > 0) & (agreed < agreement * shown)] = UNKNOWN
    return out


def scene_gain(grey: np.ndarray, scene: np.ndarray, step: int = 16) -> float:
    """The frame's exposure relative to the scene's: the median ratio of their pixels on a
    sparse grid (the grippers cover a small part of it), where the scene is known and not dark.
    Auto-exposure moves a whole frame by several percent, more than the tolerance a pixel is
    compared with."""
    a = grey[::step, ::step].astype(np.float32)
    b = scene[::step, ::step].astype(np.float32)
    ok = (b >= 16) & (a > 0)
    return float(np.median(a[ok] / b[ok])) if ok.sum() >= 16 else 1.0


def write_scene(folder: Path, scene: np.ndarray | None) -> None:
    """``background.png`` (or no file, and an old one removed, when there is no scene)."""
    path = folder / FILE
    if scene is None:
        path.unlink(missing_ok=True)
        return
    ok, data = cv2.imencode(".png", scene)
    if not ok:
        raise FvlaError(f"{path}: could not encode the background image")
    write_bytes_atomic(path, data.tobytes())


def read_scene(folder: Path) -> np.ndarray | None:
    """The episode's scene, None where the detect stage had too few frames to make one."""
    path = folder / FILE
    if not path.is_file():
        return None
    scene = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if scene is None or scene.ndim != 2:
        raise FvlaError(f"{path}: not a grey background image; re-run fvla-track detect on this episode")
    return scene
