"""The raw folder (DESIGN.md): what a user hands the pipeline, and how it is read.

The rule for nested folders: every folder under RAW that holds videos is a session; its
``episodes.csv`` describes the videos in that folder only. An episode's id is its video's path
relative to RAW without the extension (``ep000``, ``kitchen/day2/ep000``), and its outputs go to
``WORK/<id>/``. Hidden files and folders (``.name``, such as a recorder's unfinished temporary
files), ``truth/`` folders (the synthetic world's ground truth), ``calibration/`` folders (recordings
for ``fvla-calibrate``, not demonstrations) and the work folder itself, when
it lies inside RAW, are not scanned.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fvla.errors import FvlaError

VIDEO_SUFFIXES = (".mp4", ".mkv", ".mov", ".avi", ".webm", ".m4v", ".ts", ".mts")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm")
DOMAINS = ("human", "robot")
# Files that belong in a raw folder without being episodes.
SIDECAR_NAMES = ("episodes.csv", "camera.json", "arms.json", "target.json", "synth.json")
SIDECAR_SUFFIXES = (".frames.csv", ".mcap", ".gripper.json", ".objects.csv")
OBJECTS_SUFFIX = ".objects.csv"  # <stem>.objects.csv: the episode's instruction-referenced objects
OBJECTS_COLUMNS = ("name", "slot", "x", "y", "z")
SKIPPED_FOLDERS = {"truth": "ground truth", "calibration": "calibration recordings"}


@dataclass(frozen=True)
class RawVideo:
    """One episode's files in the raw folder."""

    episode: str  # id: path relative to RAW without the extension, "/"-separated
    video: Path
    frames_csv: Path | None  # <stem>.frames.csv, when present
    robot_log: Path | None  # <stem>.mcap, when present
    session: Path  # the folder holding it


@dataclass
class RawScan:
    videos: list[RawVideo] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)  # "path: why", for the user to read
    duplicates: list[str] = field(default_factory=list)  # episode ids claimed by two videos


def scan_raw(raw: str | Path, work: str | Path | None = None) -> RawScan:
    """Find the episodes under ``raw`` by the rule above."""
    raw = Path(raw)
    if not raw.is_dir():
        raise FvlaError(f"{raw}: no such folder; give the folder that holds the videos")
    work_resolved = Path(work).resolve() if work is not None else None
    scan = RawScan()
    seen: dict[str, Path] = {}

    def visit(folder: Path) -> None:
        for path in sorted(folder.iterdir()):
            rel = path.relative_to(raw).as_posix()
            if path.name.startswith("."):
                continue
            if path.is_dir():
                if work_resolved is not None and path.resolve() == work_resolved:
                    continue
                if path.name in SKIPPED_FOLDERS:
                    scan.ignored.append(f"{rel}/: {SKIPPED_FOLDERS[path.name]}, not episodes")
                    continue
                visit(path)
                continue
            name = path.name.lower()
            if path.suffix.lower() in VIDEO_SUFFIXES:
                episode = path.relative_to(raw).with_suffix("").as_posix()
                if episode in seen:
                    scan.duplicates.append(f"{rel}: episode {episode} is also {seen[episode].relative_to(raw)}; "
                                           "rename one of them")
                    continue
                seen[episode] = path
                stem = path.with_suffix("")
                frames_csv = stem.with_name(stem.name + ".frames.csv")
                robot_log = stem.with_name(stem.name + ".mcap")
                scan.videos.append(RawVideo(episode, path, frames_csv if frames_csv.exists() else None,
                                            robot_log if robot_log.exists() else None, folder))
            elif name in SIDECAR_NAMES or name.endswith(SIDECAR_SUFFIXES):
                continue
            else:
                scan.ignored.append(f"{rel}: not a video ({', '.join(VIDEO_SUFFIXES)}) nor a sidecar")

    visit(raw)
    for folder in sorted({p.parent for p in raw.rglob("*.frames.csv") if not _hidden(p, raw)}):
        for csv_path in sorted(folder.glob("*.frames.csv")):
            stem = csv_path.name[: -len(".frames.csv")]
            if not any((folder / (stem + s)).exists() for s in VIDEO_SUFFIXES):
                scan.ignored.append(f"{csv_path.relative_to(raw).as_posix()}: names no video")
    return scan


def _hidden(path: Path, root: Path) -> bool:
    return any(part.startswith(".") or part in SKIPPED_FOLDERS for part in path.relative_to(root).parts)


@dataclass(frozen=True)
class EpisodeInfo:
    instruction: str
    domain: str


def read_episodes_csv(path: Path) -> dict[str, EpisodeInfo]:
    """``episodes.csv``: ``episode,instruction,domain[,...]`` keyed by video stem."""
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if not reader.fieldnames or "episode" not in reader.fieldnames:
                raise FvlaError(f"{path}: needs a header with an 'episode' column "
                                "(episode,instruction,domain)")
            rows = list(reader)
    except UnicodeDecodeError:
        raise FvlaError(f"{path}: not a text CSV file") from None
    out: dict[str, EpisodeInfo] = {}
    for k, row in enumerate(rows):
        stem = (row.get("episode") or "").strip()
        if not stem:
            raise FvlaError(f"{path}, row {k + 2}: empty episode name")
        domain = (row.get("domain") or "").strip()
        if domain and domain not in DOMAINS:
            raise FvlaError(f"{path}, row {k + 2}: domain {domain!r} is not one of {', '.join(DOMAINS)}")
        out[stem] = EpisodeInfo((row.get("instruction") or "").strip(), domain)
    return out


def read_frames_csv(path: Path) -> np.ndarray:
    """``<stem>.frames.csv``: ``frame,t_ns`` with frames 0, 1, 2, ... in order; the stamps."""
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if not reader.fieldnames or not {"frame", "t_ns"} <= set(reader.fieldnames):
                raise FvlaError(f"{path}: needs the columns frame,t_ns")
            rows = list(reader)
    except UnicodeDecodeError:
        raise FvlaError(f"{path}: not a text CSV file") from None
    stamps = np.empty(len(rows), dtype=np.int64)
    for k, row in enumerate(rows):
        try:
            frame, t_ns = int(row["frame"]), int(row["t_ns"])
        except (TypeError, ValueError):
            raise FvlaError(f"{path}, row {k + 2}: frame and t_ns must be integers") from None
        if frame != k:
            raise FvlaError(f"{path}, row {k + 2}: frame {frame} where {k} was expected "
                            "(rows must list frames 0, 1, 2, ... in order)")
        stamps[k] = t_ns
    return stamps


@dataclass(frozen=True)
class SceneObject:
    """An instruction-referenced object of an episode: where it rests when the episode starts."""

    name: str
    slot: str  # the arm slot (gripper or arm name) whose task it is; "" = any slot
    p_cam: np.ndarray  # (3,) metres, camera frame


def objects_csv(video: Path) -> Path:
    """``<stem>.objects.csv`` beside an episode's video."""
    return video.with_name(video.stem + OBJECTS_SUFFIX)


def read_objects_csv(path: Path) -> list[SceneObject]:
    """``<stem>.objects.csv``: ``name,slot,x,y,z``, one row per object the instruction names
    (camera frame, metres; ``slot`` may be empty)."""
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if not reader.fieldnames or not set(OBJECTS_COLUMNS) - {"slot"} <= set(reader.fieldnames):
                raise FvlaError(f"{path}: needs the columns name,slot,x,y,z")
            rows = list(reader)
    except FileNotFoundError:
        raise FvlaError(f"{path}: no such file; the object-centred views need the episode's objects "
                        "(name,slot,x,y,z in the camera frame)") from None
    except UnicodeDecodeError:
        raise FvlaError(f"{path}: not a text CSV file") from None
    out = []
    for k, row in enumerate(rows):
        try:
            p = np.array([float(row["x"]), float(row["y"]), float(row["z"])])
        except (TypeError, ValueError):
            raise FvlaError(f"{path}, row {k + 2}: x, y and z must be numbers (metres)") from None
        if not np.all(np.isfinite(p)) or np.linalg.norm(p) < 1e-6:
            raise FvlaError(f"{path}, row {k + 2}: the position must be finite and away from the camera")
        out.append(SceneObject((row.get("name") or "").strip(), (row.get("slot") or "").strip(), p))
    if not out:
        raise FvlaError(f"{path}: lists no object")
    return out


def image_files(folder: Path) -> list[Path]:
    """The images of a folder in natural order (img2 before img10)."""
    def key(path: Path) -> list:
        return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]

    return sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=key)
