"""``fvla-train deploy-bench``: the loop's achieved rate and latency breakdown on this machine, in
real time (wall clock, inference on its own thread), at the paper camera's 1944² with the
simulated arms: once with the built-in policy at the bench's small size (random weights: speed,
not skill) and once with the renderer alone (a policy that answers at once). Targets: the loop
sustains 30 Hz and rendering stays under 5 % of the control period.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from fvla.dataset.stats import Normaliser
from fvla.render.config import RenderConfig
from fvla.train.bench import BENCH_MODEL, emit
from fvla.train.deploy.config import DeployConfig
from fvla.train.deploy.robot import Camera, WallClock
from fvla.train.deploy.session import PolicySetup, run_session
from fvla.train.deploy.sim import SimConfig, SimRig, SimRobot
from fvla.train.policy import FisheyeVLA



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


def main_bench(seconds: float = 10.0, scale: float = 1.0) -> list[dict]:
    torch.set_num_threads(1)  # one core for inference, one for the control thread
    rig = SimRig(SimConfig(scale=scale))
    frame = rig.render()
    rig.t_ns = time.time_ns()
    config = DeployConfig(duration_s=seconds)
    slots = list(rig.mounts)
    policy = FisheyeVLA(BENCH_MODEL).eval()
    generator = torch.Generator().manual_seed(0)

    def built_in(batch, tcps):
        with torch.no_grad():
            return policy.sample_actions(batch, generator)[0].numpy() * 1e-3  # small moves: timing, not skill

    def renderer_alone(batch, tcps):
        return np.zeros((30, 14), np.float32)

    lines = []
    for name, fn in (("built-in policy", built_in), ("renderer alone", renderer_alone)):
        rig.t_ns = time.time_ns()
        setup = PolicySetup(fn, slots, "relative", RenderConfig(), Normaliser({}, "none"), "bench")
        summary = run_session(setup, RealTimeSimRobot(rig), ReplayCamera(frame, 30.0), WallClock(), rig.camera,
                              rig.mounts, rig.workspaces(), config, None, threaded=True, log=lambda m: None)
        render = summary["latency"]["render"]
        line = {"bench": "deploy", "condition": name, "camera": f"{rig.camera.width}x{rig.camera.height}",
                "model": "width 64, 2+2 layers, 10 denoising steps" if fn is built_in else None,
                "achieved_hz": summary["achieved_hz"], "reason": summary["reason"],
                "latency": summary["latency"], "render_share_of_period": round(render["p50_ms"] / (1e3 * config.period_s), 4),
                "stale_steps_dropped": summary["stale_steps_dropped"],
                "targets": {"achieved_hz": 30.0, "render_share_of_period": 0.05}}
        emit(line)
        lines.append(line)
    return lines
