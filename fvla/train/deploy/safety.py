"""Safety by construction: every target the loop sends passes these limits, in each arm's base
frame, and every clamp is counted.

Per arm: the target's position is clamped into the arm's workspace box, its step from the last
command limited by the speed and by the change of velocity (acceleration), its rotation by the
angular speed, the gripper command by its rate. Across arms: targets that would bring the two tool
points closer than ``min_gripper_distance_m`` are refused, both arms hold. The watchdog
(:class:`Watchdog`) stops the arms when camera frames or robot state go stale.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.arms import ArmMount
from fvla.errors import FvlaError
from fvla.files import read_json, write_text_atomic
from fvla.train.deploy.config import DeployConfig


@dataclass(frozen=True)
class Workspace:
    """An axis-aligned box in an arm's base frame (metres)."""

    low: np.ndarray
    high: np.ndarray

    def clamp(self, p: np.ndarray) -> np.ndarray:
        return np.clip(p, self.low, self.high)

    def contains(self, p: np.ndarray, tol: float = 1e-9) -> bool:
        return bool(np.all(p >= self.low - tol) and np.all(p <= self.high + tol))


def load_workspaces(path: str | Path, arms: list[str]) -> dict[str, Workspace]:
    """``workspace.json``: ``{"left": {"min": [x, y, z], "max": [x, y, z]}, ...}`` (base frames)."""
    data = read_json(path, f"{path}: no such workspace file; write each arm's box in its base frame "
                           '({"left": {"min": [x, y, z], "max": [x, y, z]}, ...})')
    boxes = {}
    for arm in arms:
        try:
            low, high = np.array(data[arm]["min"], float), np.array(data[arm]["max"], float)
        except (KeyError, TypeError, ValueError):
            raise FvlaError(f"{path}: arm {arm!r} needs a box {{\"min\": [x, y, z], \"max\": [x, y, z]}}") from None
        if low.shape != (3,) or high.shape != (3,) or np.any(low >= high):
            raise FvlaError(f"{path}: arm {arm!r}: min must lie below max on every axis")
        boxes[arm] = Workspace(low, high)
    return boxes


def save_workspaces(path: str | Path, boxes: dict[str, Workspace]) -> None:
    write_text_atomic(path, json.dumps({a: {"min": b.low.tolist(), "max": b.high.tolist()} for a, b in boxes.items()},
                                       indent=1) + "\n")


class SafetyFilter:
    """Turns wished-for targets into safe ones; ``counts`` holds every clamp by kind."""

    def __init__(self, config: DeployConfig, workspaces: dict[str, Workspace], mounts: dict[str, ArmMount]) -> None:
        self.config = config
        self.workspaces = workspaces
        self.mounts = mounts
        self.counts: Counter = Counter()
        self._last: dict[str, tuple[np.ndarray, float]] = {}  # the last command: T_base_ee, gripper
        self._velocity: dict[str, np.ndarray] = {}

    def start(self, arm: str, T_base_ee: np.ndarray, gripper: float) -> None:
        """The arm's state when the loop starts: the first step is limited against it."""
        self._last[arm] = (T_base_ee.copy(), float(gripper))
        self._velocity[arm] = np.zeros(3)

    def __call__(self, targets: dict[str, tuple[np.ndarray, float]]) -> dict[str, tuple[np.ndarray, float]]:
        dt = self.config.period_s
        out = {}
        for arm, (T, g) in targets.items():
            last_T, last_g = self._last[arm]
            p = T[:3, 3]
            box = self.workspaces[arm]
            if not box.contains(p):
                self.counts["workspace"] += 1
                p = box.clamp(p)
            v = (p - last_T[:3, 3]) / dt
            dv = v - self._velocity[arm]
            if np.linalg.norm(dv) > self.config.max_accel_mps2 * dt:
                self.counts["acceleration"] += 1
                v = self._velocity[arm] + dv * (self.config.max_accel_mps2 * dt / np.linalg.norm(dv))
            if np.linalg.norm(v) > self.config.max_speed_mps:
                self.counts["speed"] += 1
                v = v * (self.config.max_speed_mps / np.linalg.norm(v))
            p = box.clamp(last_T[:3, 3] + v * dt)  # the limited step stays inside the box
            R = T[:3, :3]
            turn = se3.rotvec_from_rotation(R @ last_T[:3, :3].T)
            limit = math.radians(self.config.max_angular_speed_dps) * dt
            if np.linalg.norm(turn) > limit:
                self.counts["rotation"] += 1
                R = se3.rotation_from_rotvec(turn * (limit / np.linalg.norm(turn))) @ last_T[:3, :3]
            step = self.config.max_gripper_rate * dt
            if abs(g - last_g) > step:
                self.counts["gripper_rate"] += 1
                g = last_g + math.copysign(step, g - last_g)
            out[arm] = (se3.transform(R, p), float(np.clip(g, 0.0, 1.0)))
        if len(out) == 2 and self._too_close(out):
            self.counts["min_distance"] += 1
            out = {arm: self._last[arm] for arm in out}  # both hold where they were commanded last
        for arm, (T, g) in out.items():
            self._velocity[arm] = (T[:3, 3] - self._last[arm][0][:3, 3]) / dt
            self._last[arm] = (T, g)
        return out

    def _too_close(self, targets: dict[str, tuple[np.ndarray, float]]) -> bool:
        tcp = [self.mounts[a].T_cam_base @ T @ self.mounts[a].T_ee_gripper for a, (T, _) in targets.items()]
        return float(np.linalg.norm(tcp[0][:3, 3] - tcp[1][:3, 3])) < self.config.min_gripper_distance_m


class Watchdog:
    """Stale inputs stop the arms: a camera frame or robot state older than
    ``stale_after_periods`` control periods at a tick is a stop (so within two periods)."""

    def __init__(self, config: DeployConfig) -> None:
        self.limit_ns = int(config.stale_after_periods * config.period_s * 1e9)

    def check(self, now_ns: int, frame_ns: int | None, state_ns: dict[str, int]) -> str | None:
        if frame_ns is None or now_ns - frame_ns > self.limit_ns:
            return "camera frames stale"
        old = [a for a, t in state_ns.items() if now_ns - t > self.limit_ns]
        if old:
            return f"robot state stale ({', '.join(old)})"
        return None
