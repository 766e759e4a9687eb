"""Scripted policies for the loop's demo and tests: they read the observation's tool points and
answer with chunks in the trained policy's action format (relative deltas, gripper commands)."""

from __future__ import annotations

import numpy as np

from fvla.dataset.actions import ACTION_PER_SLOT


class ReachPolicy:
    """Moves each slot's tool point straight toward its goal (camera frame) at ``speed_mps``,
    keeping its orientation, the gripper open."""

    def __init__(self, goals_cam: dict[str, np.ndarray], slots: list[str], horizon: int = 30,
                 speed_mps: float = 0.15, period_s: float = 1 / 30) -> None:
        self.goals, self.slots, self.horizon, self.speed, self.period = goals_cam, slots, horizon, speed_mps, period_s

    def __call__(self, batch: dict, tcps: dict[str, np.ndarray]) -> np.ndarray:
        actions = np.zeros((self.horizon, len(self.slots) * ACTION_PER_SLOT), np.float32)
        steps = np.arange(1, self.horizon + 1)[:, None]
        for k, arm in enumerate(self.slots):
            gap = self.goals[arm] - tcps[arm][:3, 3]
            distance = float(np.linalg.norm(gap))
            reach = np.minimum(steps * self.speed * self.period, distance)
            actions[:, k * ACTION_PER_SLOT:k * ACTION_PER_SLOT + 3] = gap / max(distance, 1e-9) * reach
            actions[:, k * ACTION_PER_SLOT + 6] = 1.0
        return actions


class WildPolicy:
    """Adversarial chunks: metres-long jumps in random directions, wild turns, a gripper flipping
    every step (what the safety filter must contain)."""

    def __init__(self, slots: list[str], horizon: int = 30, seed: int = 0) -> None:
        self.slots, self.horizon, self.rng = slots, horizon, np.random.default_rng(seed)

    def __call__(self, batch: dict, tcps: dict[str, np.ndarray]) -> np.ndarray:
        actions = np.zeros((self.horizon, len(self.slots) * ACTION_PER_SLOT), np.float32)
        for k in range(len(self.slots)):
            actions[:, k * ACTION_PER_SLOT:k * ACTION_PER_SLOT + 3] = self.rng.normal(0, 3.0, (self.horizon, 3))
            actions[:, k * ACTION_PER_SLOT + 3:k * ACTION_PER_SLOT + 6] = self.rng.normal(0, 2.0, (self.horizon, 3))
            actions[:, k * ACTION_PER_SLOT + 6] = np.arange(self.horizon) % 2
        return actions
