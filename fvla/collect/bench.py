"""``fvla-collect bench``: how fast the synthetic world renders, on one core; and
``fvla-collect bench-read``: the frame reader against OpenCV's ``VideoCapture``.

Per frame: the moving shapes cast over the cached background (with edge supersampling and
motion blur) and the sensor model, medians over consecutive frames of a generated two-handed
episode; the H.264 encoder's mean (it buffers frames and works in bursts). Baseline, in the same run: one frame made from scratch, as a ray caster
without the background cache would: every pixel's ray unprojected and cast through the whole
scene, static and moving shapes, at one ray per pixel (edges sampled once more).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from fvla.calibrate.camera import FisheyeCamera, paper_camera
from fvla.calibrate.gripper import BoxBody
from fvla.collect.actors import HandheldGripper
from fvla.collect.furniture import Tabletop, room
from fvla.collect.sensor import Sensor
from fvla.collect.synth import (SynthConfig, default_grippers, exposure_instants,
                                plan_episode, scaled_camera)
from fvla.collect.reader import FrameReader
from fvla.collect.video import VideoWriter
from fvla.collect.world import World


def bench_synth(camera: FisheyeCamera | None = None, config: SynthConfig = SynthConfig(),
                frames: int = 60) -> dict:
    cam = scaled_camera(camera or paper_camera(), config.scale)
    top = Tabletop(camera_height_m=config.camera_height_m)
    with threadpool_limits(1):
        t = time.perf_counter()
        static = room(top, np.random.default_rng([config.seed, 0]))
        world = World(cam, static, supersample=config.supersample)
        background_s = time.perf_counter() - t
        actors = [HandheldGripper(g, BoxBody()) for g in default_grippers(config.tag_size_m)]
        # two hands and no occluder: the benchmark times the harder, steadier case
        two_hands = replace(config, hands=2, occluder_prob=0.0)
        episode = plan_episode("bench", np.random.default_rng([config.seed, 1, 0]), two_hands,
                               top, actors)
        world = world.with_static(episode.static)
        sensor = Sensor(config.sensor(), cam.width, cam.height, episode.duration_s,
                        np.random.default_rng(0))
        # consecutive frames from the reach on, as a recording has them (the encoder cares)
        times = 1.0 + np.arange(frames) / config.fps

        render_ms, sensor_ms, instants, encode_s = [], [], [], 0.0
        with tempfile.TemporaryDirectory() as tmp:
            video = VideoWriter(Path(tmp) / "bench.mp4", cam.width, cam.height, config.fps,
                                config.crf, config.preset, threads=1)  # one core, like the rest
            for ts in times:
                t0 = time.perf_counter()
                at = exposure_instants(cam, float(ts), episode.tool_points, config)
                frame = world.render([episode.shapes(ti)[0] for ti in at])
                t1 = time.perf_counter()
                frame = sensor.apply(frame, float(ts))
                t2 = time.perf_counter()
                video.write(frame, int(ts * 1e9))
                encode_s += time.perf_counter() - t2
                render_ms.append((t1 - t0) * 1e3)
                sensor_ms.append((t2 - t1) * 1e3)
                instants.append(len(at))
            t2 = time.perf_counter()
            video.close()  # the encoder's look-ahead frames are flushed here: count them
            encode_s += time.perf_counter() - t2
        encode_ms = encode_s * 1e3 / frames
        t = time.perf_counter()
        everything = list(static) + list(episode.static) + episode.shapes(float(times[len(times) // 2]))[0]
        World(cam, everything, supersample=1)
        naive_ms = (time.perf_counter() - t) * 1e3
    frame_ms = float(np.median(np.add(render_ms, sensor_ms)))
    return {
        "bench": "synth", "width": cam.width, "height": cam.height, "threads": 1,
        "frames": frames, "hands": len(episode.hands),
        "render_ms": round(float(np.median(render_ms)), 1),
        "sensor_ms": round(float(np.median(sensor_ms)), 1),
        "encode_ms": round(encode_ms, 1),  # mean: the encoder works in bursts
        "frames_per_s": round(1e3 / frame_ms, 1),
        "frames_per_s_with_encoding": round(1e3 / (frame_ms + encode_ms), 1),
        "blur_instants_mean": round(float(np.mean(instants)), 2),
        "background_s": round(background_s, 1),
        "baseline_full_cast_ms": round(naive_ms, 1),
        "speedup_vs_full_cast": round(naive_ms / float(np.median(render_ms)), 1),
        "target_frames_per_s": 10.0,
    }


def main_bench(camera: FisheyeCamera | None, config: SynthConfig, frames: int) -> dict:
    result = bench_synth(camera, config, frames)
    print(json.dumps(result))
    return result


def _frames_per_s(read_all) -> float:
    t = time.perf_counter()
    n = read_all()
    return n / (time.perf_counter() - t)


def bench_reader(video: Path, rounds: int = 3) -> dict:
    """Frames/s decoding a whole video: the frame reader (RGB and grey) and OpenCV's
    ``VideoCapture.read`` (BGR), each on all cores, interleaved; the best round of each."""
    import cv2

    def opencv() -> int:
        cap = cv2.VideoCapture(str(video))
        n = 0
        while cap.read()[0]:
            n += 1
        cap.release()
        return n

    def reader(colour: str):
        def run() -> int:
            with FrameReader(video, colour) as frames:
                return sum(1 for _ in frames)
        return run

    runs = {"opencv_videocapture": opencv, "reader_rgb": reader("rgb"), "reader_grey": reader("grey")}
    counts = {name: fn() for name, fn in runs.items()}  # warm the file cache; frame counts agree?
    if len(set(counts.values())) != 1:
        raise RuntimeError(f"the readers disagree on the frame count: {counts}")
    best = {name: 0.0 for name in runs}
    for _ in range(rounds):
        for name, fn in runs.items():
            best[name] = max(best[name], _frames_per_s(fn))
    with FrameReader(video) as r:
        size = f"{r.width}x{r.height}"
    return {"bench": "read", "video": size, "frames": counts["reader_rgb"], "cpu_cores": os.cpu_count(),
            **{f"{k}_fps": round(v, 1) for k, v in best.items()},
            "rgb_vs_opencv": round(best["reader_rgb"] / best["opencv_videocapture"], 2),
            "grey_vs_opencv": round(best["reader_grey"] / best["opencv_videocapture"], 2),
            "target_vs_opencv": 1.0}


def main_bench_read(video: Path | None, frames: int) -> dict:
    from fvla.collect.synth import synth

    with tempfile.TemporaryDirectory() as tmp:
        if video is None:
            config = SynthConfig(episodes=1, seconds=frames / 30.0, robot_episodes=0,
                                 calibration_frames=0, hands=2)
            synth(Path(tmp), config, log=lambda m: None)
            video = Path(tmp) / "handheld" / "ep000.mp4"
        result = bench_reader(video)
    print(json.dumps(result))
    return result
