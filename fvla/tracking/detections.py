"""The detect stage's per-episode files, beside ``track.csv`` in ``WORK/<episode>/``:

- ``tags.csv``: every detection of a gripper's tag, one row per tag and frame: the corners in
  fisheye pixels (OpenCV's convention, pupil's order), the decision margin, the view that found
  it, and why it was not used (``rejected``: ``margin``, ``hamming``, ``layout``; empty when used);
  ``blur_u, blur_v``: the exposure's motion in fisheye pixels where the corners were fitted to
  the tag's pattern (tag_fit.py), empty where they are pupil-apriltags' own.
  The smoother reads the used corners of the body's tags from here, the state stage those of the
  finger tags (which never make the pose: their screening is all they get).
- ``coverage.csv``: per frame and gripper, why it has a pose or not (``reason``: ``measured``,
  ``not_in_view``, ``rejected``, ``nothing_found``, ``decode_failed``), the tags found (finger tags
  included) and used for the pose, and the views searched, so that a user sees where coverage is
  lost.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fvla.files import read_csv_rows

TAG_COLUMNS = ("frame", "t_ns", "gripper", "tag_id", "view", "decision_margin", "hamming", "rejected",
               "u0", "v0", "u1", "v1", "u2", "v2", "u3", "v3", "blur_u", "blur_v")
COVERAGE_COLUMNS = ("frame", "t_ns", "gripper", "reason", "tags_found", "tags_used", "views")


@dataclass(frozen=True, eq=False)
class TagRow:
    frame: int
    t_ns: int
    gripper: str
    tag_id: int
    corners_px: np.ndarray  # (4, 2)
    decision_margin: float
    view: str
    rejected: str
    blur_px: np.ndarray | None = None  # (2,) the exposure's motion the corner fit found; None: pupil's corners


def read_tags(path: str | Path, used_only: bool = True) -> list[TagRow]:
    """The rows of a ``tags.csv`` (by default only the detections a pose was built on)."""
    out = []
    for row in read_csv_rows(path, TAG_COLUMNS[:-2], "tags.csv", "run fvla-track detect first"):  # (older files have no blur)
        if used_only and row["rejected"]:
            continue
        corners = np.array([[float(row[f"u{k}"]), float(row[f"v{k}"])] for k in range(4)])
        blur = np.array([float(row["blur_u"]), float(row["blur_v"])]) if row.get("blur_u") else None
        out.append(TagRow(int(row["frame"]), int(row["t_ns"]), row["gripper"], int(row["tag_id"]),
                          corners, float(row["decision_margin"]), row["view"], row["rejected"], blur))
    return out


def read_coverage(path: str | Path) -> list[dict[str, str]]:
    return read_csv_rows(path, COVERAGE_COLUMNS, "coverage.csv", "run fvla-track detect first")
