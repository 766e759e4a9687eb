"""``fvla-render bench``: the observation's cost against the OpenCV route a user would write.

Renders the full observation of a 1944x1944 frame (global view + two focal-tracked local views
+ their token rays) on one CPU core, and, interleaved with it in the same run, the baseline for
one local view:
``cv2.fisheye.initUndistortRectifyMap`` with the view's rotation and intrinsics, then
``cv2.remap``, with fixed-point maps (``CV_16SC2``, OpenCV's usual advice) and with float maps
(``CV_32FC1``), the faster of the two counting as the baseline. Maps are recomputed every frame,
as they are when the views follow moving hands.
Prints one JSON line: the medians (the targets' figures) and, beside them, the fastest repeat of
each, what it costs when nothing else on the machine competes for its caches and memory (as
``timeit`` advises for noisy machines; this one's shared memory swings the medians 2-5x).
"""

from __future__ import annotations

import json
import statistics
import time
from typing import Callable

import cv2
import numpy as np
import torch
from threadpoolctl import threadpool_limits

from fvla.calibrate.camera import FisheyeCamera
from fvla.render.batched import BatchedRenderer
from fvla.render.config import RenderConfig
from fvla.render.focal import lead_view
from fvla.render.renderer import Renderer
from fvla.render.views import VirtualView
from fvla.render.warp import exact_source_map, fixed_point_maps, source_map, source_maps

# Two tool points over the table and their velocities (m, m/s, camera frame): one hand
# reaching at the reference speed, one nearly still.
BENCH_TOOLS = (((-0.25, 0.10, 0.60), (0.15, 0.10, -0.05)), ((0.35, -0.05, 0.62), (0.0, 0.02, 0.0)))


def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    return statistics.median(_interleaved_ms({"fn": fn}, repeats)["fn"])


def _interleaved_ms(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, list[float]]:
    """Each function's times (ms), timed in turn within every repeat, so that the machine's
    drift (other load, clock changes) falls on all of them alike and their ratios hold."""
    for fn in fns.values():
        fn()  # warm caches and lazy initialisation
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) * 1e3)
    return times


def opencv_local_view(camera: FisheyeCamera, image: np.ndarray, view: VirtualView,
                      map_type: int = cv2.CV_16SC2) -> np.ndarray:
    """The baseline: OpenCV's own fisheye rectification into the view (wrong past 90°)."""
    map1, map2 = cv2.fisheye.initUndistortRectifyMap(
        camera.K, camera.D, view.R_cam_view.T, view.K, (view.width_px, view.height_px), map_type)
    return cv2.remap(image, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def bench_views(camera: FisheyeCamera, config: RenderConfig) -> list[VirtualView]:
    return [lead_view(camera, np.array(x), np.array(v), config) for x, v in BENCH_TOOLS]


def run_bench(camera: FisheyeCamera, image: np.ndarray, config: RenderConfig = RenderConfig(),
              repeats: int = 300, torch_device: str | None = None) -> dict:
    """Time the observation, one local view and the OpenCV baseline; one result dict."""
    renderer = Renderer(camera, config)
    views = bench_views(camera, config)
    # The floor any map-then-sample route shares: cv2.remap alone with the maps made beforehand;
    # and making those maps alone (grey frames are sampled from float maps, colour ones from
    # fixed-point maps, as the renderer does).
    make_maps = source_maps if image.ndim == 2 else fixed_point_maps
    maps = tuple(m[0] for m in make_maps(camera, views[:1], config))
    with threadpool_limits(limits=1):
        cv2.setNumThreads(1)
        times = _interleaved_ms({
            "observation": lambda: renderer.observe(image, views),
            "local": lambda: renderer.local_view(image, views[0]),
            "baseline_fixed": lambda: opencv_local_view(camera, image, views[0], cv2.CV_16SC2),
            "baseline_float": lambda: opencv_local_view(camera, image, views[0], cv2.CV_32FC1),
            "global": lambda: renderer.global_view(image),
            "sampling": lambda: cv2.remap(image, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
            "map": lambda: make_maps(camera, views[:1], config),
        }, repeats)
    ms = {name: statistics.median(t) for name, t in times.items()}
    # the fastest repeat: what each costs when nothing else on the machine competes for its
    # caches and memory (the median is the target's figure)
    fastest = {name: min(t) for name, t in times.items()}
    obs_ms, local_ms, global_ms, sample_ms = (ms[k] for k in ("observation", "local", "global", "sampling"))
    base_ms = min(ms["baseline_fixed"], ms["baseline_float"])
    map_error = 0.0
    for view in views:
        map_x, map_y = source_map(camera, view, config)
        exact = exact_source_map(camera, view)
        map_error = max(map_error, float(np.abs(np.stack((map_x, map_y), -1) - exact).max()))
    result = {
        "bench": "render", "camera": f"{camera.width}x{camera.height} {camera.max_fov_deg:g}deg",
        "cpu_threads": 1, "repeats": repeats, "views": len(views),
        "local_fov_deg": [round(v.hfov_deg, 1) for v in views],
        "observation_ms": round(obs_ms, 4), "local_view_ms": round(local_ms, 4),
        "global_view_ms": round(global_ms, 4), "opencv_baseline_ms": round(base_ms, 4),
        "opencv_fixed_maps_ms": round(ms["baseline_fixed"], 4), "opencv_float_maps_ms": round(ms["baseline_float"], 4),
        "speedup_vs_opencv": round(base_ms / local_ms, 2),
        "sampling_only_ms": round(sample_ms, 4), "map_only_ms": round(ms["map"], 4),
        "speedup_bound_free_map": round(base_ms / sample_ms, 2),
        "map_error_px_max": round(map_error, 4),
        "fastest_ms": {k: round(fastest[k], 4) for k in ("observation", "local", "baseline_fixed", "baseline_float",
                                                         "sampling")},
        "speedup_vs_opencv_fastest": round(min(fastest["baseline_fixed"], fastest["baseline_float"]) / fastest["local"], 2),
        "targets": {"observation_ms": 1.3, "speedup_vs_opencv": 4.0, "map_error_px_max": 0.05},
    }
    if torch_device:
        result.update(bench_torch(camera, image, config, views, torch_device, max(repeats // 10, 10)))
    return result


def bench_torch(camera: FisheyeCamera, image: np.ndarray, config: RenderConfig,
                views: list[VirtualView], device: str, repeats: int, batch: int = 8) -> dict:
    """The batched path: ``batch`` frames x two views per call, per observation."""
    renderer = BatchedRenderer(camera, config, device)
    frames = torch.from_numpy(np.stack([image] * batch)).to(renderer.device)
    sync = torch.cuda.synchronize if renderer.device.type == "cuda" else (lambda: None)

    def step() -> None:
        renderer.global_views(frames)
        renderer.local_views(frames, [views] * batch)
        sync()

    ms = _median_ms(step, repeats)
    return {"torch_device": str(renderer.device), "torch_batch": batch,
            "torch_observation_ms": round(ms / batch, 4)}


def main_bench(camera: FisheyeCamera, image: np.ndarray, config: RenderConfig, repeats: int,
               torch_device: str | None) -> dict:
    result = run_bench(camera, image, config, repeats, torch_device)
    print(json.dumps(result), flush=True)
    return result
