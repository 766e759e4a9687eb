"""``target.json``: the calibration targets, an AprilGrid and a checkerboard, as points in the
target frame (DESIGN.md: origin at the top-left outer corner, x right, y down, z into the board)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

import numpy as np

from fvla.calibrate.gripper import tag_corners_tag
from fvla.errors import FvlaError


@dataclass(frozen=True)
class AprilGrid:
    rows: int = 6
    cols: int = 6
    tag_size_m: float = 0.04
    tag_spacing: float = 0.3  # the gap between tags as a fraction of the tag size
    first_id: int = 0
    tag_family: str = "tag36h11"

    @property
    def pitch_m(self) -> float:
        return self.tag_size_m * (1.0 + self.tag_spacing)

    def tag_id(self, row: int, col: int) -> int:
        return self.first_id + row * self.cols + col

    def size_m(self) -> tuple[float, float]:
        """(width, height) of the printed grid, outer tag edge to outer tag edge."""
        return (self.cols * self.pitch_m - self.tag_spacing * self.tag_size_m,
                self.rows * self.pitch_m - self.tag_spacing * self.tag_size_m)

    def tag_corners_target(self) -> dict[int, np.ndarray]:
        """Each tag's four corners (4, 3) in the target frame, pupil-apriltags' order."""
        corners = tag_corners_tag(self.tag_size_m)
        out = {}
        for r in range(self.rows):
            for c in range(self.cols):
                half = self.tag_size_m / 2
                centre = np.array([c * self.pitch_m + half, r * self.pitch_m + half, 0.0])
                out[self.tag_id(r, c)] = corners + centre
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"type": "aprilgrid", "tag_family": self.tag_family, "rows": self.rows,
                "cols": self.cols, "tag_size_m": self.tag_size_m, "tag_spacing": self.tag_spacing,
                "first_id": self.first_id}


@dataclass(frozen=True)
class Checkerboard:
    rows: int = 6  # inner corners
    cols: int = 4
    square_m: float = 0.0325

    def corners_target(self) -> np.ndarray:
        """(rows*cols, 3) inner corners, row-major from the top-left one; the target frame's
        origin is the board's top-left outer corner."""
        r, c = np.mgrid[1:self.rows + 1, 1:self.cols + 1]
        return np.stack((c.ravel() * self.square_m, r.ravel() * self.square_m,
                         np.zeros(r.size)), axis=1)

    def size_m(self) -> tuple[float, float]:
        return ((self.cols + 1) * self.square_m, (self.rows + 1) * self.square_m)

    def to_dict(self) -> dict[str, Any]:
        return {"type": "checkerboard", "rows": self.rows, "cols": self.cols, "square_m": self.square_m}


Target = Union[AprilGrid, Checkerboard]


def target_from_dict(data: Any, source: str = "target.json") -> Target:
    try:
        kind = data["type"]
        fields = {k: v for k, v in data.items() if k != "type"}
        if kind == "aprilgrid":
            target = AprilGrid(**fields)
        elif kind == "checkerboard":
            target = Checkerboard(**fields)
        else:
            raise FvlaError(f"{source}: unknown target type {kind!r}; use 'aprilgrid' or 'checkerboard'")
    except FvlaError:
        raise
    except (KeyError, TypeError) as exc:
        raise FvlaError(f"{source}: not a valid target.json ({exc}); see DESIGN.md for the format") from None
    if isinstance(target, Checkerboard) and min(target.rows, target.cols) < 2:
        raise FvlaError(f"{source}: a checkerboard needs at least 2x2 inner corners")
    return target


def load_target(path: str | Path) -> Target:
    try:
        return target_from_dict(json.loads(Path(path).read_text()), source=str(path))
    except FileNotFoundError:
        raise FvlaError(f"{path}: no such target file") from None
    except json.JSONDecodeError as exc:
        raise FvlaError(f"{path}: not JSON ({exc})") from None
