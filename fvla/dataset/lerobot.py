"""``fvla-dataset export-lerobot``: a built dataset in the LeRobot format, so that openpi and
LeRobot users can fine-tune pi0.5 on it.

Two layouts: v2.1, the one openpi's pinned LeRobot reads (one parquet and one mp4 per episode,
``meta/episodes.jsonl``, ``tasks.jsonl``, ``episodes_stats.jsonl``), and v3.0, current LeRobot's
(episodes concatenated in ``file-NNN`` parquet and mp4 files, ``meta/episodes/*.parquet`` with each
episode's offsets, ``tasks.parquet``, ``stats.json``).

LeRobot episodes are runs of consecutive sample frames (its loaders expect frames 1/fps apart):
a source episode with lost stretches becomes several, ``source_episode`` in ``meta/fvla.json``
says which. Features: the three views as H.264 videos (``observation.images.global``,
``.local0``, ``.local1``), ``observation.state`` (20), ``action`` (14: the chunk's first step, so
that LeRobot's ``delta_timestamps`` can gather chunks), ``action_chunk`` (H x 14, flattened: the
dataset's own chunk, relative to the state at t), their masks, the token rays, their validity and
the view geometry, ``domain`` (0 human, 1 robot), ``source_frame`` and ``t_ns``; the instruction
is the task. ``meta/stats.json`` holds statistics over all frames (with q01/q99 for state and
action, pi0.5's quantile normalisation); LeRobot has no per-domain statistics, so the manifest's
per-domain ones go to ``meta/fvla.json``.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import av
import numpy as np

from fvla.dataset.config import DOMAIN_IDS
from fvla.dataset.manifest import check_shards, read_manifest
from fvla.dataset.shards import IMAGE_KEYS, decode_sample, iter_tar_samples
from fvla.errors import FvlaError
from fvla.files import temp_dir_beside

CHUNKS_SIZE = 1000  # episodes per chunk folder (v2.1) and per data/video file (v3.0)
VIDEO_KEYS = tuple(f"observation.images.{k}" for k in IMAGE_KEYS)
V21_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V30_DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


def _require_parquet():
    import importlib.util

    if not all(importlib.util.find_spec(m) for m in ("pyarrow", "pandas")):
        raise FvlaError("the LeRobot export writes parquet: pip install 'fisheye-vla[export]' "
                        "(pyarrow and pandas)") from None


# -- what is exported ----------------------------------------------------------------------------

def features(manifest: dict) -> dict[str, dict]:
    layout = manifest["layout"]
    size, horizon = layout["view_size_px"], layout["horizon"]
    tokens = layout["tokens_per_view"]
    n_state, n_action = len(layout["state_names"]), len(layout["action_names"])
    out: dict[str, dict] = {}
    for key in VIDEO_KEYS:
        out[key] = {"dtype": "video", "shape": [size, size, 3], "names": ["height", "width", "channels"],
                    "info": {"video.height": size, "video.width": size, "video.codec": "h264",
                             "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": None,
                             "video.channels": 3, "has_audio": False}}
    vec = lambda n, names=None: {"dtype": "float32", "shape": [n], "names": names}  # noqa: E731
    out.update({
        "observation.state": vec(n_state, layout["state_names"]),
        "observation.state_mask": vec(n_state, layout["state_names"]),
        "action": vec(n_action, layout["action_names"]),
        "action_mask": vec(n_action, layout["action_names"]),
        "action_chunk": vec(horizon * n_action), "action_chunk_mask": vec(horizon * n_action),
        "observation.token_rays": vec(3 * tokens * 3), "observation.token_valid": vec(3 * tokens),
        "observation.view_geometry": vec(2 * 5),
    })
    for name in ("domain", "source_frame", "t_ns", "frame_index", "episode_index", "index", "task_index"):
        out[name] = {"dtype": "int64", "shape": [1], "names": None}
    out["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    return out


def frame_row(sample: dict) -> dict[str, np.ndarray | int]:
    meta = sample["meta"]
    return {
        "observation.state": sample["state"], "observation.state_mask": sample["state_mask"].astype(np.float32),
        "action": sample["actions"][0], "action_mask": sample["action_mask"][0].astype(np.float32),
        "action_chunk": sample["actions"].reshape(-1),
        "action_chunk_mask": sample["action_mask"].reshape(-1).astype(np.float32),
        "observation.token_rays": sample["rays"].reshape(-1),
        "observation.token_valid": sample["token_valid"].reshape(-1).astype(np.float32),
        "observation.view_geometry": sample["views"].reshape(-1),
        "domain": DOMAIN_IDS[meta["domain"]], "source_frame": int(meta["frame"]), "t_ns": int(meta["t_ns"]),
    }


def runs(folder: Path, manifest: dict, read: Callable[[str, dict, str], dict]) -> Iterator[list[dict]]:
    """The samples (each as ``read(key, files, shard)`` makes it, with its ``meta``) in runs of
    consecutive frames of one episode, train split first: the export's order."""
    stride = manifest["dataset_config"]["frame_stride"]
    for split in ("train", "val"):
        run: list[dict] = []
        for shard in manifest["splits"][split]["shards"]:
            for key, files in iter_tar_samples(folder / shard):
                item = read(key, files, shard)
                meta = item["meta"]
                if run and (run[-1]["meta"]["episode"] != meta["episode"]
                            or meta["frame"] - run[-1]["meta"]["frame"] != stride):
                    yield run
                    run = []
                run.append(item)
        if run:
            yield run


def segments(folder: Path, manifest: dict) -> Iterator[tuple[str, str, str, list[dict]]]:
    """(source episode, task, domain, decoded samples) per LeRobot episode."""
    for run in runs(folder, manifest, decode_sample):
        meta = run[0]["meta"]
        yield meta["episode"], meta["instruction"], meta["domain"], run


def dataset_fps(folder: Path, manifest: dict) -> float:
    """The frames' rate, from the first run's time stamps (LeRobot stores one fps); only the
    samples' metadata is read, no image decoded."""
    for run in runs(folder, manifest, lambda key, files, shard: {"meta": json.loads(files["json"])}):
        if len(run) > 1:
            t = np.array([s["meta"]["t_ns"] for s in run], dtype=np.float64)
            fps = float(1e9 / np.median(np.diff(t)))
            # LeRobot's timestamps are nominal (k / fps); the real ones travel as t_ns.
            return float(round(fps)) if abs(fps - round(fps)) < 0.01 * fps else round(fps, 3)
    return 30.0 / manifest["dataset_config"]["frame_stride"]


# -- statistics ----------------------------------------------------------------------------------

@dataclass
class Moments:
    """Running min, max, mean, std and count of a feature (per channel for images)."""

    total: np.ndarray | None = None
    squares: np.ndarray | None = None
    low: np.ndarray | None = None
    high: np.ndarray | None = None
    count: int = 0
    kept: list = field(default_factory=list)  # rows kept for quantiles, when asked

    def add(self, rows: np.ndarray, keep: bool = False) -> None:
        rows = rows.astype(np.float64)
        s, q, lo, hi = rows.sum(0), (rows ** 2).sum(0), rows.min(0), rows.max(0)
        if self.total is None:
            self.total, self.squares, self.low, self.high = s, q, lo, hi
        else:
            self.total, self.squares = self.total + s, self.squares + q
            self.low, self.high = np.minimum(self.low, lo), np.maximum(self.high, hi)
        self.count += len(rows)
        if keep:
            self.kept.append(rows.astype(np.float32))

    def merge(self, other: "Moments") -> None:
        if other.total is None:
            return
        if self.total is None:
            self.total, self.squares, self.low, self.high = other.total, other.squares, other.low, other.high
        else:
            self.total, self.squares = self.total + other.total, self.squares + other.squares
            self.low, self.high = np.minimum(self.low, other.low), np.maximum(self.high, other.high)
        self.count += other.count
        self.kept += other.kept

    def as_dict(self, shape: tuple = ()) -> dict:
        mean = self.total / self.count
        std = np.sqrt(np.maximum(self.squares / self.count - mean ** 2, 0.0))
        out = {"min": self.low, "max": self.high, "mean": mean, "std": std}
        out = {k: v.reshape(shape).tolist() if shape else v.tolist() for k, v in out.items()}
        out["count"] = [self.count]
        if self.kept:
            kept = np.concatenate(self.kept)
            out["q01"] = np.quantile(kept, 0.01, axis=0).tolist()
            out["q99"] = np.quantile(kept, 0.99, axis=0).tolist()
        return out


QUANTILE_FEATURES = ("observation.state", "action")


def segment_stats(rows: list[dict], images: dict[str, list[np.ndarray]], feats: dict) -> dict[str, Moments]:
    stats: dict[str, Moments] = {}
    for name, spec in feats.items():
        if spec["dtype"] == "video":
            m = Moments()
            for img in images[name]:
                m.add(img.reshape(-1, 3) / 255.0)
            pixels = images[name][0].shape[0] * images[name][0].shape[1]
            # LeRobot counts frames, not pixels: keep the pixel means with a frame count.
            m.total, m.squares, m.count = m.total / pixels, m.squares / pixels, len(images[name])
            stats[name] = m
        else:
            m = Moments()
            m.add(np.array([np.atleast_1d(r[name]) for r in rows], dtype=np.float64), keep=name in QUANTILE_FEATURES)
            stats[name] = m
    return stats


def stats_json(stats: dict[str, Moments], feats: dict) -> dict:
    return {name: m.as_dict((3, 1, 1) if feats[name]["dtype"] == "video" else ()) for name, m in stats.items()}


# -- writing ------------------------------------------------------------------------------------

class VideoFile:
    """An H.264 mp4 of 224x224 RGB frames at the dataset's fps, short GOPs for cheap seeks (as
    LeRobot's own encoder uses)."""

    def __init__(self, path: Path, size: int, fps: float) -> None:
        from fractions import Fraction

        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w")
        rate = Fraction(fps).limit_denominator(1000)
        self.stream = self.container.add_stream("libx264", rate=rate)
        self.stream.width = self.stream.height = size
        self.stream.pix_fmt = "yuv420p"
        self.stream.options = {"g": "2", "crf": "18", "preset": "fast"}
        self.stream.codec_context.time_base = 1 / rate
        self.frames = 0

    def add(self, rgb: np.ndarray) -> None:
        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
        frame.pts = self.frames
        self.frames += 1
        for packet in self.stream.encode(frame):
            self.container.mux(packet)

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def _table(rows: list[dict], feats: dict):
    import pyarrow as pa

    columns = {}
    for name, spec in feats.items():
        if spec["dtype"] == "video":
            continue
        if spec["shape"] == [1]:
            dtype = np.float32 if spec["dtype"] == "float32" else np.int64
            columns[name] = pa.array(np.array([r[name] for r in rows], dtype=dtype))
        else:
            flat = np.stack([np.asarray(r[name], dtype=np.float32) for r in rows]).reshape(-1)
            columns[name] = pa.FixedSizeListArray.from_arrays(pa.array(flat), spec["shape"][0])
    return pa.table(columns)


def _info(version: str, manifest: dict, feats: dict, fps: float, episodes: int, frames: int, tasks: int,
          splits: dict[str, str], repo_id: str) -> dict:
    feats = json.loads(json.dumps(feats))
    for key in VIDEO_KEYS:
        feats[key]["info"]["video.fps"] = fps
    info = {"codebase_version": version, "robot_type": "fisheye-vla", "total_episodes": episodes,
            "total_frames": frames, "total_tasks": tasks, "chunks_size": CHUNKS_SIZE, "fps": fps,
            "splits": splits, "features": feats, "fvla_repo_id": repo_id}
    if version == "v2.1":
        info.update(total_videos=episodes * len(VIDEO_KEYS), total_chunks=max(1, -(-episodes // CHUNKS_SIZE)),
                    data_path=V21_DATA, video_path=V21_VIDEO)
    else:
        info.update(data_files_size_in_mb=100, video_files_size_in_mb=200, data_path=V30_DATA, video_path=V30_VIDEO)
    return info


def export_version(folder: Path, manifest: dict, version: str, out: Path, repo_id: str, fps: float,
                   log: Callable[[str], None]) -> dict:
    """Write one layout into ``out`` (a fresh folder)."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    feats = features(manifest)
    size = manifest["layout"]["view_size_px"]
    tasks: dict[str, int] = {}
    episodes_meta, episode_stats, sources = [], [], []
    all_stats: dict[str, Moments] = {}
    index = 0
    v30_rows: list[dict] = []
    v30_videos: dict[str, VideoFile] = {}
    split_counts = {"train": 0, "val": 0}
    split_of = {e: v["split"] for e, v in manifest["episodes"].items()}
    for ep, (source, task, domain, run) in enumerate(segments(folder, manifest)):
        task_index = tasks.setdefault(task, len(tasks))
        split_counts[split_of[source]] += 1
        chunk = ep // CHUNKS_SIZE
        rows, images = [], {k: [] for k in VIDEO_KEYS}
        for k, sample in enumerate(run):
            row = frame_row(sample)
            row.update(frame_index=k, episode_index=ep, index=index + k, task_index=task_index,
                       timestamp=np.float32(k / fps))
            rows.append(row)
            for key, img in zip(VIDEO_KEYS, sample["images"]):
                images[key].append(img)
        stats = segment_stats(rows, images, feats)
        if version == "v2.1":
            path = out / V21_DATA.format(episode_chunk=chunk, episode_index=ep)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(_table(rows, feats), path)
            for key in VIDEO_KEYS:
                video = VideoFile(out / V21_VIDEO.format(episode_chunk=chunk, video_key=key, episode_index=ep), size, fps)
                for img in images[key]:
                    video.add(img)
                video.close()
            episodes_meta.append({"episode_index": ep, "tasks": [task], "length": len(run)})
            episode_stats.append({"episode_index": ep, "stats": stats_json(stats, feats)})
        else:
            if not v30_videos or ep % CHUNKS_SIZE == 0:
                for video in v30_videos.values():
                    video.close()
                if v30_rows:
                    _write_v30_data(out, v30_rows, feats, (ep - 1) // CHUNKS_SIZE)
                    v30_rows = []
                v30_videos = {key: VideoFile(out / V30_VIDEO.format(video_key=key, chunk_index=chunk, file_index=0), size, fps)
                              for key in VIDEO_KEYS}
            offset = v30_videos[VIDEO_KEYS[0]].frames
            entry = {"episode_index": ep, "tasks": [task], "length": len(run),
                     "data/chunk_index": chunk, "data/file_index": 0,
                     "dataset_from_index": index, "dataset_to_index": index + len(run),
                     "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            for key in VIDEO_KEYS:
                for img in images[key]:
                    v30_videos[key].add(img)
                entry.update({f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": 0,
                              f"videos/{key}/from_timestamp": offset / fps,
                              f"videos/{key}/to_timestamp": (offset + len(run)) / fps})
            episodes_meta.append(entry)
            v30_rows += rows
        for name, m in stats.items():
            all_stats.setdefault(name, Moments()).merge(m)
        sources.append({"episode_index": ep, "source_episode": source, "domain": domain,
                        "first_frame": int(run[0]["meta"]["frame"]), "length": len(run)})
        index += len(run)
    if not sources:
        raise FvlaError(f"{folder}: the dataset holds no samples to export")
    if version == "v3.0":
        for video in v30_videos.values():
            video.close()
        _write_v30_data(out, v30_rows, feats, (len(sources) - 1) // CHUNKS_SIZE)
    meta = out / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    train = split_counts["train"]
    splits = {"train": f"0:{train}"}
    if split_counts["val"]:
        splits["val"] = f"{train}:{train + split_counts['val']}"
    info = _info(version, manifest, feats, fps, len(sources), index, len(tasks), splits, repo_id)
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (meta / "stats.json").write_text(json.dumps(stats_json(all_stats, feats), indent=1))
    if version == "v2.1":
        (meta / "tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n" for t, i in tasks.items()))
        (meta / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes_meta))
        (meta / "episodes_stats.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episode_stats))
    else:
        pd.DataFrame({"task_index": list(tasks.values())}, index=list(tasks)).to_parquet(meta / "tasks.parquet")
        (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(episodes_meta), meta / "episodes" / "chunk-000" / "file-000.parquet")
    (meta / "fvla.json").write_text(json.dumps({
        "schema": manifest["schema"], "stats_by_domain": manifest["stats"], "calibration": manifest["calibration"],
        "camera": manifest["camera"], "layout": manifest["layout"], "episodes": sources}, indent=1))
    log(f"{version}: {len(sources)} episodes, {index} frames")
    return {"episodes": len(sources), "frames": index}


def _write_v30_data(out: Path, rows: list[dict], feats: dict, chunk: int) -> None:
    import pyarrow.parquet as pq

    path = out / V30_DATA.format(chunk_index=chunk, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(_table(rows, feats), path)


def export_lerobot(dataset: str | Path, out: str | Path, fmt: str = "both", repo_id: str = "local/fisheye-vla",
                   log: Callable[[str], None] = lambda m: None) -> dict:
    """Export ``dataset`` to ``out`` (``out/v2.1`` and ``out/v3.0`` for ``both``); each layout is
    written into a temporary folder and renamed into place, replacing an older export."""
    _require_parquet()
    folder = Path(dataset)
    manifest = read_manifest(folder)
    check_shards(folder, manifest)
    out = Path(out)
    versions = ("v2.1", "v3.0") if fmt == "both" else (fmt,)
    fps = dataset_fps(folder, manifest)
    summary = {"fps": fps}
    for version in versions:
        target = out / version if fmt == "both" else out
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = temp_dir_beside(target)
        try:
            summary[version] = export_version(folder, manifest, version, tmp, repo_id, fps, log)
            if target.exists():
                shutil.rmtree(target)
            tmp.rename(target)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        summary[version]["out"] = str(target)
    return summary
