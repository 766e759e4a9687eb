"""``track.csv`` (DESIGN.md): one row per video frame and gripper, ``T_cam_gripper`` and its
status. The tracker writes it, the synthetic world writes its truth in the same columns, and
datasets, tests and the renderer's sheets read it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fvla.calibrate import se3
from fvla.errors import FvlaError
from fvla.files import read_csv_rows

TRACK_COLUMNS = ("frame", "t_ns", "gripper", "x", "y", "z", "qx", "qy", "qz", "qw", "status",
                 "open", "n_tags", "reproj_px")
STATUSES = ("measured", "interpolated", "lost")
POSE_COLUMNS = TRACK_COLUMNS[3:10]  # x, y, z, qx, qy, qz, qw


def read_track(path: str | Path) -> list[dict[str, str]]:
    """The rows of a track.csv (or truth.csv), checked for the columns and statuses."""
    rows = read_csv_rows(path, TRACK_COLUMNS, "track.csv", "run fvla-track run (or detect) first")
    for k, row in enumerate(rows):
        if row["status"] not in STATUSES:
            raise FvlaError(f"{path}, row {k + 2}: status {row['status']!r} is not one of "
                            f"{', '.join(STATUSES)}")
    return rows


def tool_points_at(rows: list[dict[str, str]], frame: int) -> dict[str, np.ndarray]:
    """Each gripper's TCP position (camera frame) at a frame, for the grippers with a pose."""
    out = {}
    for row in rows:
        if int(row["frame"]) == frame and row["status"] != "lost":
            out[row["gripper"]] = np.array([float(row[c]) for c in ("x", "y", "z")])
    return out


def row_pose(row: dict[str, str]) -> np.ndarray | None:
    """A row's ``T_cam_gripper`` (4x4), None for a ``lost`` row."""
    if row["status"] == "lost":
        return None
    return se3.matrix_from_pose7([float(row[c]) for c in POSE_COLUMNS])


def track_row(frame: int, t_ns: int, gripper: str, T_cam_gripper: np.ndarray | None, status: str,
              n_tags: int, reproj_px: float | None, open_state: str = "") -> list:
    """One row of track.csv in its column order (a ``lost`` row leaves the pose empty)."""
    pose = [""] * 7 if T_cam_gripper is None else [f"{v:.6f}" for v in se3.pose7_from_matrix(T_cam_gripper)]
    reproj = "" if reproj_px is None else f"{reproj_px:.3f}"
    return [frame, t_ns, gripper, *pose, status, open_state, n_tags, reproj]
