"""``fvla-track bench``: per-frame gripper poses against the naive baseline, on synthetic
handheld episodes with ground truth (the synthetic world's, written beside the videos).

- Ours: ``fvla-track detect`` end to end (decoding, ingest excluded) on each episode.
- The naive baseline, on the same frames: pupil-apriltags on the full frame at quad_decimate 1
  (all cores), the corners undistorted with ``cv2.fisheye.undistortPoints``, ``cv2.solvePnP``
  on all of a gripper's tags.
- The decoder alone (the collect frame reader, grey), which bounds any tracker's throughput,
  and the tracker alone on frames decoded beforehand (what is left once decoding is paid).
- Each setup twice: on the synthetic world's videos (x264 at crf 18 over its sensor noise, about
  65 Mbit/s at 1944², which costs this machine's decoder more than a camera's stream would), and
  on the same frames re-encoded at a camera's rate (``camera_mbps``, 20 Mbit/s by default).

Accuracy: position (mm) and rotation (deg) error of every pose against the truth, median and
95th percentile; coverage: the share of frames with a tag facing the camera that get a pose.
Prints one JSON line.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.camera import FisheyeCamera, load_camera, paper_camera
from fvla.calibrate.gripper import Gripper, load_gripper
from fvla.collect.ingest import ingest, read_index
from fvla.collect.reader import FrameReader
from fvla.collect.synth import SynthConfig, scaled_camera, synth
from fvla.collect.video import reencode_folder
from fvla.config import changed_settings
from fvla.trackfile import read_track, row_pose
from fvla.tracking.apriltag import TagDetector
from fvla.tracking.config import DetectConfig
from fvla.errors import FvlaError
from fvla.files import write_text_atomic
from fvla.threads import one_thread
from fvla.tracking.detect import detect
from fvla.tracking.tracker import GripperTracker

SEED = 7  # not the default session's: the bench runs on episodes nothing was tuned on


@dataclass(frozen=True)
class Setup:
    """A synthetic camera and gripper to bench on."""

    name: str
    size_px: int  # square images
    fov_deg: float
    tag_mm: float

    def camera(self) -> FisheyeCamera:
        """The paper's lens scaled onto a ``size_px`` sensor, its valid field ``fov_deg``."""
        cam = scaled_camera(paper_camera(), self.size_px / paper_camera().width)
        return replace(cam, max_fov_deg=self.fov_deg)


# The independent check (where the baseline's single-tag flips show) and the paper's camera.
SETUPS = (Setup("1600px-210deg-26mm", 1600, 210.0, 26.0), Setup("1944px-220deg-30mm", 1944, 220.0, 30.0))


def bench_session(cache: Path, setup: Setup, episodes: int, seconds: float, **synth_settings) -> Path:
    """The synthetic session (made once, kept in ``cache``); returns its handheld folder.
    ``synth_settings`` override the bench's :class:`SynthConfig` (seed, hands, jaw, ...)."""
    config = SynthConfig(**{"episodes": episodes, "seconds": seconds, "seed": SEED, "calibration_frames": 0,
                            "robot_episodes": 0, "tag_size_m": setup.tag_mm / 1000, **synth_settings})
    wanted = {"config": json.loads(json.dumps(config.__dict__)), "camera": setup.camera().to_dict()}
    try:
        if json.loads((cache / "bench.json").read_text()) == wanted:
            return cache / "handheld"
    except (OSError, ValueError):
        pass
    shutil.rmtree(cache, ignore_errors=True)
    synth(cache, config, camera=setup.camera(), log=lambda m: print(f"fvla-track bench: {m}", flush=True))
    write_text_atomic(cache / "bench.json", json.dumps(wanted))
    return cache / "handheld"


def _truth(folder: Path, episode: str) -> dict[tuple[str, int, str], tuple[np.ndarray, int]]:
    """(episode, frame, gripper) -> (true T_cam_gripper, tags facing the camera)."""
    return {(episode, int(r["frame"]), r["gripper"]): (row_pose(r), int(r["visible_tags"]))
            for r in read_track(folder / "truth" / f"{episode}.truth.csv")}


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(mm, deg) between an estimated and a true T_cam_gripper."""
    d = T_true[:3, :3].T @ T_est[:3, :3]
    return (float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])) * 1000,
            float(np.degrees(np.linalg.norm(se3.rotvec_from_rotation(d)))))


def accuracy(estimates: dict, truth: dict) -> dict:
    """Errors of the poses on the truth's frames, and the share of those frames with a
    visible tag that got one."""
    visible = [k for k in truth if truth[k][1] > 0]
    errors = np.array([pose_errors(estimates[k], truth[k][0]) for k in truth if k in estimates])
    if not len(errors):
        return {"posed_fraction": 0.0}
    return {"posed_fraction": round(sum(k in estimates for k in visible) / max(len(visible), 1), 4),
            "median_mm": round(float(np.median(errors[:, 0])), 3),
            "p95_mm": round(float(np.percentile(errors[:, 0], 95)), 3),
            "median_deg": round(float(np.median(errors[:, 1])), 3),
            "p95_deg": round(float(np.percentile(errors[:, 1], 95)), 3),
            "max_mm": round(float(errors[:, 0].max()), 1), "poses": len(errors)}


def naive_poses(video: Path, camera: FisheyeCamera, grippers: list[Gripper], every: int) -> tuple[dict, set[int], float]:
    """The baseline's poses, the frames it ran on, and its frames per second (decoding
    included)."""
    detector = TagDetector(grippers[0].tag_family, quad_decimate=1.0, threads=os.cpu_count() or 1)
    owner = {i: g for g in grippers for i in g.tag_ids}
    corners = {g.name: g.tag_corners_gripper() for g in grippers}
    K, D = np.asarray(camera.K, dtype=np.float64), np.asarray(camera.D, dtype=np.float64)
    out, frames = {}, set()
    started = time.perf_counter()
    with FrameReader(video, "grey") as reader:
        for frame in reader:
            if frame.index % every:
                continue
            frames.add(frame.index)
            found: dict[str, list] = {}
            for d in detector.detect(frame.image):
                if d.tag_id in owner and d.hamming <= 1:
                    found.setdefault(owner[d.tag_id].name, []).append(d)
            for name, dets in found.items():
                obj = np.concatenate([corners[name][d.tag_id] for d in dets])
                uv = np.concatenate([d.corners_px for d in dets]).reshape(-1, 1, 2)
                xy = cv2.fisheye.undistortPoints(uv, K, D).reshape(-1, 2)
                ok, rvec, tvec = cv2.solvePnP(obj, xy, np.eye(3), None)
                if ok:
                    out[(frame.index, name)] = se3.transform(cv2.Rodrigues(rvec)[0], tvec.ravel())
    return out, frames, len(frames) / (time.perf_counter() - started)


def tracking_only_fps(video: Path, camera: FisheyeCamera, grippers: list[Gripper], config: DetectConfig,
                      frames: int = 120) -> tuple[float, float]:
    """The tracker alone, on frames decoded beforehand (what decoding leaves it): frames/s, and
    the share of tracking views searched a second time at full resolution."""
    with FrameReader(video, "grey") as reader:
        decoded = [(f.t_ns, f.image) for f, _ in zip(reader, range(frames))]
    tracker = GripperTracker(camera, grippers, config)
    with one_thread():  # as detect runs it
        started = time.perf_counter()
        for t_ns, image in decoded:
            tracker.process(t_ns, image)
        fps = len(decoded) / (time.perf_counter() - started)
    passes = tracker.view_detector.passes
    return fps, passes["full"] / max(passes["fast"], 1)


def decode_fps(video: Path) -> float:
    started = time.perf_counter()
    with FrameReader(video, "grey") as reader:
        n = sum(1 for _ in reader)
    return n / (time.perf_counter() - started)


@dataclass(frozen=True, eq=False)
class Detected:
    """A bench session detected afresh by ``fvla-track detect``."""

    folder: Path  # the raw handheld folder, with truth/
    work: Path
    camera: FisheyeCamera
    grippers: list[Gripper]
    summary: dict
    seconds: float  # the detect stage's run time (decoding included, ingest not)
    cpu_seconds: float  # the CPU time it took, all its threads (the decoder's included)


def detected_session(cache: Path, setup: Setup, episodes: int, seconds: float, work_name: str,
                     config: DetectConfig = DetectConfig(), mbps: float = 0.0, **synth_settings) -> Detected:
    """The setup's session detected into ``work_name``; with ``mbps``, its videos re-encoded at
    that rate first."""
    folder = bench_session(cache / setup.name, setup, episodes, seconds, **synth_settings)
    if mbps:
        folder = reencode_folder(folder, cache / setup.name / f"handheld-{mbps:g}mbps", mbps)
    camera = load_camera(folder / "camera.json")
    grippers = [load_gripper(p) for p in sorted(folder.glob("*.gripper.json"))]
    work = cache / setup.name / work_name
    shutil.rmtree(work, ignore_errors=True)
    ingest(folder, work, camera)
    started, cpu_started = time.perf_counter(), time.process_time()
    summary = detect(work, camera, grippers, config)
    return Detected(folder, work, camera, grippers, summary, time.perf_counter() - started,
                    time.process_time() - cpu_started)


def bench_setup(setup: Setup, episodes: int, seconds: float, baseline_every: int, cache: Path,
                config: DetectConfig, mbps: float = 0.0) -> dict:
    """Ours and the baseline on one setup's session (re-encoded at ``mbps`` if given)."""
    d = detected_session(cache, setup, episodes, seconds, f"work-{mbps:g}mbps" if mbps else "work", config, mbps)
    folder, work, camera, grippers, summary, ours_s = d.folder, d.work, d.camera, d.grippers, d.summary, d.seconds
    ours, base, truth, base_frames = {}, {}, {}, set()
    base_s = decode_s = 0.0
    n_frames = 0
    records = read_index(work)
    for record in records:
        ep = record.episode
        truth.update(_truth(folder, ep))
        for row in read_track(work / ep / "track.csv"):
            if row["status"] == "measured":
                ours[(ep, int(row["frame"]), row["gripper"])] = row_pose(row)
        poses, frames, fps = naive_poses(folder / record.source, camera, grippers, baseline_every)
        base.update({(ep, *k): v for k, v in poses.items()})
        base_frames |= {(ep, f) for f in frames}
        base_s += len(frames) / fps
        decode_s += record.frames / decode_fps(folder / record.source)
        n_frames += record.frames
    track_fps, second_passes = tracking_only_fps(folder / records[0].source, camera, grippers, config)
    on_base = {k: v for k, v in truth.items() if k[:2] in base_frames}
    base_acc, ours_on_base = accuracy(base, on_base), accuracy(ours, on_base)
    ours_fps, base_fps = n_frames / ours_s, len(base_frames) / base_s
    return {
        "video": f"{camera.width}x{camera.height}", "fov_deg": camera.max_fov_deg, "tag_mm": setup.tag_mm,
        "bitrate_mbps": round(_bitrate_mbps(folder, records), 1),
        "episodes": episodes, "frames": n_frames,
        "ours": {**accuracy(ours, truth), "fps": round(ours_fps, 1),
                 "cpu_ms_per_frame": round(d.cpu_seconds / n_frames * 1e3, 1)},  # decoding included, all threads
        "baseline": {**base_acc, "fps": round(base_fps, 2), "frames": len(base_frames)},
        "ours_on_baseline_frames": ours_on_base,
        "decode_only_fps": round(n_frames / decode_s, 1),
        "tracking_only_fps": round(track_fps, 1),  # first episode, frames decoded beforehand
        "view_second_pass_share": round(second_passes, 3),  # there: views searched again undecimated
        "p95_mm_ratio": round(base_acc.get("p95_mm", np.nan) / max(ours_on_base.get("p95_mm", np.nan), 1e-9), 2),
        "median_mm_ratio": round(base_acc.get("median_mm", np.nan) / max(ours_on_base.get("median_mm", np.nan), 1e-9), 2),
        "fps_ratio": round(ours_fps / base_fps, 1),
        "reasons": {ep: {g: s["reasons"] for g, s in _summaries(work, ep).items()}
                    for ep in (r.episode for r in records)},
        "failed": summary["failures"],
    }


def main_bench(episodes: int, seconds: float, baseline_every: int, cache: Path, setups: str = "all",
               config: DetectConfig = DetectConfig(), camera_mbps: float = 20.0) -> dict:
    """Every setup (or those named in ``setups``), on its synthetic videos and (unless
    ``camera_mbps`` is 0) re-encoded at that rate; ``config`` is ours (the settings it changes
    from the defaults are printed with the figures)."""
    chosen = [s for s in SETUPS if setups == "all" or s.name in setups.split(",")]
    if not chosen:
        raise FvlaError(f"no bench setup named {setups!r}; choose from {', '.join(s.name for s in SETUPS)}")
    result = {"bench": "track-detect", "cpu_cores": os.cpu_count(),
              "targets": {"posed_fraction": 0.995, "p95_mm_ratio": 3.0, "median_mm_ratio": 1.0,
                          "fps_1944": 60.0, "fps_ratio": 3.0},
              "settings": changed_settings(config),
              "camera_mbps": camera_mbps,
              **{s.name: bench_setup(s, episodes, seconds, baseline_every, cache, config) for s in chosen}}
    if camera_mbps:
        result.update({f"{s.name}@{camera_mbps:g}mbps": bench_setup(s, episodes, seconds, baseline_every, cache,
                                                                    config, camera_mbps) for s in chosen})
    print(json.dumps(result), flush=True)
    return result


def _bitrate_mbps(folder: Path, records) -> float:
    """The session's videos' mean bit rate."""
    seconds = sum(r.duration_s for r in records)
    return sum((folder / r.source).stat().st_size for r in records) * 8 / 1e6 / max(seconds, 1e-9)


def _summaries(work: Path, episode: str) -> dict:
    return json.loads((work / episode / "detect.json").read_text())["summary"]["grippers"]
