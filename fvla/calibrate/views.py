"""Target views from the user's input: a video (a well-spread subset of its frames chosen
automatically) or a folder of images (all of them)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from fvla.calibrate.board import BoardDetector, BoardView
from fvla.collect.raw import IMAGE_SUFFIXES, VIDEO_SUFFIXES, image_files
from fvla.collect.reader import FrameReader
from fvla.errors import FvlaError

@dataclass(frozen=True)
class ViewSelection:
    max_views: int = 40  # views a video contributes at most
    max_candidates: int = 240  # frames of a video searched for the target (evenly spaced)
    max_motion_px: float = 2.0  # a candidate whose corners move more per frame is blurred: skipped
    grid_cells: int = 12  # coverage is counted on a grid_cells x grid_cells grid over the image
    duplicate_px: float = 8.0  # a view whose points lie this close to a chosen one's adds nothing
    min_points: int = 8  # a video frame showing fewer target points is not a candidate


class TargetInput:
    """Grey images by index from a video or an image folder."""

    def __init__(self, path: Path):
        self.path = path
        self._reader: FrameReader | None = None
        if path.is_dir():
            self.images = image_files(path)
            if not self.images:
                raise FvlaError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)}) to calibrate from")
            first = self._load(0)
            self.size = (first.shape[1], first.shape[0])
            self.count = len(self.images)
        elif path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES:
            self._reader = FrameReader(path, "grey")
            self.size = (self._reader.width, self._reader.height)
            self.count = self._reader.frame_count()
        else:
            raise FvlaError(f"{path}: give a video ({', '.join(VIDEO_SUFFIXES)}) or a folder of images")

    @property
    def is_video(self) -> bool:
        return self._reader is not None

    def name(self, k: int) -> str:
        return f"frame {k}" if self.is_video else self.images[k].name

    def _load(self, k: int) -> np.ndarray:
        path = self.images[k]
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if grey is None:
            raise FvlaError(f"{path}: not an image OpenCV reads")
        if k and (grey.shape[1], grey.shape[0]) != self.size:
            raise FvlaError(f"{path} is {grey.shape[1]}x{grey.shape[0]}, unlike the first image "
                            f"({self.size[0]}x{self.size[1]}); calibrate one camera mode at a time")
        return grey

    def images(self, indices: list[int]) -> dict[int, np.ndarray]:
        """Several images at once: one sequential pass through a video (seeking to each would
        decode from its keyframe every time)."""
        if not self.is_video:
            return {k: self._load(k) for k in indices}
        wanted, out = set(indices), {}
        self._reader.seek(min(wanted)) if wanted else None
        for frame in self._reader:
            if frame.index in wanted:
                out[frame.index] = frame.image
                if len(out) == len(wanted):
                    break
        return out

    def every(self, step: int) -> Iterator[tuple[int, np.ndarray]]:
        if self.is_video:
            self._reader.seek(0)
            for frame in self._reader:
                if frame.index % step == 0:
                    yield frame.index, frame.image
        else:
            for k in range(0, self.count, step):
                yield k, self._load(k)

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()


def find_views(source: TargetInput, detector: BoardDetector, selection: ViewSelection,
               log: Callable[[str], None] = lambda m: None) -> list[BoardView]:
    """Every image of a folder; for a video, evenly spaced candidates, blurred ones dropped,
    and a well-spread subset of the rest."""
    step = max(1, int(np.ceil(source.count / selection.max_candidates))) if source.is_video else 1
    found = []
    for k, grey in source.every(step):
        view = detector.detect(grey, k, source.name(k))
        if not source.is_video:
            log(f"{source.name(k)}: " + ("target not found" if view is None else
                                         f"{len(view.uv_px)} points" + (" (partial)" if view.partial else "")))
        if view is not None:
            found.append(view)
    if not source.is_video:
        return found
    searched = len(range(0, source.count, step))
    log(f"{source.path.name}: target found in {len(found)} of {searched} frames searched")
    sharp = [v for k, v in enumerate(found) if _motion_px(found, k, step) <= selection.max_motion_px
             and len(v.uv_px) >= selection.min_points]
    if len(found) > len(sharp):
        log(f"{len(found) - len(sharp)} frames skipped as blurred (corners moving more than "
            f"{selection.max_motion_px:g} px per frame) or showing under {selection.min_points} points")
    return select_spread(sharp, source.size, selection.max_views, selection.grid_cells,
                         selection.duplicate_px)


def _motion_px(views: list[BoardView], k: int, step: int) -> float:
    """Corner speed in px per frame against the nearest searched neighbour showing the same
    points (0 when neither neighbour does: nothing says it moved)."""
    speeds = []
    for j in (k - 1, k + 1):
        if 0 <= j < len(views) and abs(views[j].frame - views[k].frame) == step:
            a, b = views[k], views[j]
            if len(a.uv_px) == len(b.uv_px) and np.array_equal(a.points_target, b.points_target):
                speeds.append(float(np.median(np.linalg.norm(a.uv_px - b.uv_px, axis=1))) / step)
    return min(speeds) if speeds else 0.0


def select_spread(views: list[BoardView], size: tuple[int, int], max_views: int, cells: int,
                  duplicate_px: float = 0.0) -> list[BoardView]:
    """Greedy coverage: repeatedly take the view whose points fall in the most grid cells not
    yet covered (more points break ties); once nothing new is covered, start covering again.
    Views that repeat a chosen one (the same points within ``duplicate_px``: the target held
    still) are left out."""
    w, h = size
    cell_sets = []
    for v in views:
        cx = np.clip((v.uv_px[:, 0] / w * cells).astype(int), 0, cells - 1)
        cy = np.clip((v.uv_px[:, 1] / h * cells).astype(int), 0, cells - 1)
        cell_sets.append(set((cy * cells + cx).tolist()))
    chosen: list[int] = []
    rest = list(range(len(views)))
    covered: set[int] = set()
    while rest and len(chosen) < max_views:
        gains = [(len(cell_sets[k] - covered), len(views[k].uv_px), -k) for k in rest]
        best = max(range(len(rest)), key=lambda i: gains[i])
        if gains[best][0] == 0 and covered:
            covered = set()
            continue
        pick = rest[best]
        chosen.append(pick)
        covered |= cell_sets[pick]
        rest = [k for k in rest if k != pick and not _repeats(views[k], views[pick], duplicate_px)]
    return [views[k] for k in sorted(chosen)]


def _repeats(a: BoardView, b: BoardView, duplicate_px: float) -> bool:
    if duplicate_px <= 0 or len(a.uv_px) != len(b.uv_px) or not np.array_equal(a.points_target, b.points_target):
        return False
    return float(np.median(np.linalg.norm(a.uv_px - b.uv_px, axis=1))) < duplicate_px
