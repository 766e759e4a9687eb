"""``fvla-dataset bench-scale``: episodes per minute through the per-episode stages (ingest,
detect, smooth, build) with 1 worker (this process), a local pool of 2 and of every core (when
that is more than 2), and Ray on this machine (``ray.init`` with every core), on one synthetic
session; each run starts from the raw folder with no stage done, and its outputs are checked to
be the same bytes as the first run's. JSON lines.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from pathlib import Path

from fvla.calibrate.camera import load_camera
from fvla.calibrate.gripper import load_gripper
from fvla.collect.ingest import ingest
from fvla.collect.synth import SynthConfig, synth
from fvla.dataset.bench import emit
from fvla.dataset.build import build
from fvla.dataset.config import DatasetConfig
from fvla.executor import Executor, PoolExecutor, RayExecutor
from fvla.render.config import RenderConfig
from fvla.tracking.config import DetectConfig
from fvla.tracking.detect import detect
from fvla.tracking.smooth import smooth
from fvla.tracking.smoother import SmoothConfig

OUTPUTS = ("frames.csv", "episode.json", "track.csv", "tags.csv", "samples.tar")


def digest(work: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(p for p in work.rglob("*") if p.name in OUTPUTS):
        h.update(path.relative_to(work).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def cpu_jiffies() -> tuple[int, int] | None:
    """(busy, total) CPU time of the whole machine from /proc/stat (Linux), else None: a pool's or
    Ray's workers are not this process's children, so only the machine's count sees them all."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return sum(fields) - idle, sum(fields)


def main_bench(cache: Path, episodes: int = 4, seconds: float = 3.0, scale: float = 0.5) -> list[dict]:
    session = cache / "session"
    config = SynthConfig(episodes=episodes, robot_episodes=0, hands=2, seconds=seconds, scale=scale,
                         calibration_frames=0, seed=41, tag_size_m=0.04)
    if not (session / "synth.json").exists() or json.loads((session / "synth.json").read_text())["config"] != \
            json.loads(json.dumps(config.__dict__)):
        shutil.rmtree(cache, ignore_errors=True)
        synth(session, config, log=lambda m: None)
    raw = session / "handheld"
    camera = load_camera(raw / "camera.json")
    grippers = [load_gripper(raw / f"{n}.gripper.json") for n in ("left", "right")]
    cores = os.cpu_count() or 1
    runs = [("1 worker", lambda: Executor()), ("2 workers", lambda: PoolExecutor(2))]
    if cores > 2:
        runs.append((f"{cores} workers", lambda: PoolExecutor(cores)))
    runs.append((f"ray, {cores} CPUs", lambda: RayExecutor("local", num_cpus=cores)))
    lines, first = [], None
    for name, make in runs:
        work = cache / "work"
        shutil.rmtree(work, ignore_errors=True)
        executor = make()
        stages = {
            "ingest": lambda: ingest(raw, work, camera, log=lambda m: None, executor=executor),
            "detect": lambda: detect(work, camera, grippers, DetectConfig(), executor=executor),
            "smooth": lambda: smooth(work, camera, grippers, SmoothConfig(max_sigma_mm=15.0), executor=executor),
            "build": lambda: build(work, camera, None, RenderConfig(), DatasetConfig(val_fraction=0.0), None, grippers,
                                   executor=executor),
        }
        stage_s, cpu_before = {}, cpu_jiffies()
        try:
            for stage, run in stages.items():
                started = time.perf_counter()
                run()
                stage_s[stage] = round(time.perf_counter() - started, 1)
        finally:
            if isinstance(executor, RayExecutor):
                executor.ray.shutdown()
        cpu_after = cpu_jiffies()
        busy = (None if cpu_before is None or cpu_after is None
                else round((cpu_after[0] - cpu_before[0]) / max(cpu_after[1] - cpu_before[1], 1), 2))
        seconds_taken = sum(stage_s.values())
        video_s = episodes * seconds
        outputs = digest(work)
        first = first or outputs
        line = {"bench": "scale", "executor": name, "episodes": episodes, "frames_per_episode": int(seconds * 30),
                "camera": f"{camera.width}x{camera.height}", "seconds": round(seconds_taken, 1),
                "episodes_per_min": round(60 * episodes / seconds_taken, 2), "stage_s": stage_s,
                # this machine's wall seconds per second of video (= its hours per hour of video)
                "wall_s_per_video_s": {k: round(v / video_s, 2) for k, v in {**stage_s, "all": seconds_taken}.items()},
                "machine_cpu_busy": busy, "same_bytes_as_first": outputs == first}
        emit(line)
        lines.append(line)
    return lines
