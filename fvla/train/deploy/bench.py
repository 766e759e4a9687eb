"""``fvla-train deploy-bench``: the loop's achieved rate and latency breakdown on this machine, in
real time (wall clock, the policy in its own process), at the paper camera's 1944² with the
simulated arms: once with the built-in policy at the bench's small size (random weights: speed,
not skill) and once with the renderer alone (a policy that answers at once), each with the loop
sleeping between ticks and spinning (``DeployConfig.spin_wait``). First, the same observation
rendered without the loop (back to back, and once per period), which separates what the loop
costs from what waiting a period costs the machine. Targets: the loop sustains 30 Hz and
rendering stays under 5 % of the control period.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from fvla.calibrate.camera import FisheyeCamera
from fvla.dataset.stats import Normaliser
from fvla.render.bench import bench_views
from fvla.render.config import RenderConfig
from fvla.render.renderer import Renderer
from fvla.train.bench import BENCH_MODEL, emit
from fvla.train.deploy.config import DeployConfig
from fvla.train.deploy.robot import Camera, WallClock
from fvla.train.deploy.session import PolicySetup, run_session
from fvla.train.deploy.sim import SimConfig, SimRig, SimRobot
from fvla.train.policy import FisheyeVLA
from fvla.threads import one_thread


class BenchPolicy:
    """The built-in policy at the bench's size with seeded random weights (speed, not skill); its
    chunks are scaled down to small moves."""

    def load(self) -> None:
        torch.manual_seed(0)
        self.policy = FisheyeVLA(BENCH_MODEL).eval()
        self.generator = torch.Generator().manual_seed(0)

    def __call__(self, batch: dict, tcps: dict) -> np.ndarray:
        with torch.no_grad():
            return self.policy.sample_actions(batch, self.generator)[0].numpy() * 1e-3


def hold_still(batch: dict, tcps: dict) -> np.ndarray:
    """A policy that answers at once: the loop with the renderer alone."""
    return np.zeros((30, 14), np.float32)


class ReplayCamera(Camera):
    """A camera delivering one pre-rendered frame anew every period of ``fps``, stamped with the
    wall clock (so capture costs what a driver's hand-over costs, not a render of the world)."""

    def __init__(self, frame: np.ndarray, fps: float) -> None:
        self.frame, self.period_ns, self.t0 = frame, int(1e9 / fps), time.time_ns()

    def read(self):
        k = (time.time_ns() - self.t0) // self.period_ns
        return self.frame, self.t0 + k * self.period_ns


class RealTimeSimRobot(SimRobot):
    """The simulated arms advanced to the wall clock whenever they are read."""

    def read(self):
        now = time.time_ns()
        if now > self.rig.t_ns:
            self.rig.advance((now - self.rig.t_ns) * 1e-9)
        return super().read()


def render_alone(camera: FisheyeCamera, frame: np.ndarray, period_s: float, repeats: int = 90) -> dict:
    """The loop's observation rendering without the loop: back to back, and once per control
    period with the thread sleeping or spinning in between. The gap between the two is this
    machine's, not the loop's: a core that waited a period comes back with its caches cold."""
    renderer = Renderer(camera, RenderConfig())
    views = bench_views(camera, RenderConfig())
    out = {}
    with one_thread():
        for wait in ("back to back", "sleep", "spin"):
            times = []
            for _ in range(repeats):
                if wait != "back to back":
                    WallClock(wait == "spin").sleep_until(time.time_ns() + int(period_s * 1e9))
                start = time.perf_counter()
                renderer.observe(frame, views)
                times.append(time.perf_counter() - start)
            out[wait.replace(" ", "_") + "_p50_ms"] = round(float(np.median(times)) * 1e3, 3)
    return out


def main_bench(seconds: float = 10.0, scale: float = 1.0) -> list[dict]:
    rig = SimRig(SimConfig(scale=scale))
    frame = rig.render()
    config = DeployConfig(duration_s=seconds, inference_threads=1)  # one core for the policy, one for control
    slots = list(rig.mounts)
    alone = render_alone(rig.camera, frame, config.period_s)
    line = {"bench": "deploy-render-alone", "camera": f"{rig.camera.width}x{rig.camera.height}", **alone,
            "share_of_period_back_to_back": round(alone["back_to_back_p50_ms"] / (1e3 * config.period_s), 4),
            "target_share_of_period": 0.05}
    emit(line)
    lines = [line]
    for spin in (False, True):
        for name, fn in (("built-in policy", BenchPolicy()), ("renderer alone", hold_still)):
            rig.t_ns = time.time_ns()
            setup = PolicySetup(fn, slots, "relative", RenderConfig(), Normaliser({}, "none"), "bench")
            summary = run_session(setup, RealTimeSimRobot(rig), ReplayCamera(frame, 30.0), WallClock(spin), rig.camera,
                                  rig.mounts, rig.workspaces(), config, None, realtime=True, log=lambda m: None)
            render = summary["latency"]["render"]
            line = {"bench": "deploy", "condition": name, "wait": "spin" if spin else "sleep",
                    "camera": f"{rig.camera.width}x{rig.camera.height}",
                    "model": "width 64, 2+2 layers, 10 denoising steps" if fn is not hold_still else None,
                    "achieved_hz": summary["achieved_hz"], "reason": summary["reason"], "latency": summary["latency"],
                    "render_share_of_period": round(render["p50_ms"] / (1e3 * config.period_s), 4),
                    "stale_steps_dropped": summary["stale_steps_dropped"],
                    "targets": {"achieved_hz": 30.0, "render_share_of_period": 0.05}}
            emit(line)
            lines.append(line)
    return lines
