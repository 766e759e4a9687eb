"""The deployment loop's settings, with the paper's defaults (30 Hz Cartesian control)."""

from __future__ import annotations

from dataclasses import dataclass

VELOCITY_ESTIMATORS = ("difference", "kalman")


@dataclass(frozen=True)
class DeployConfig:
    rate_hz: float = 30.0  # the control loop's rate (the paper's impedance control runs at 30 Hz)
    duration_s: float = 20.0  # the rollout stops after this long
    instruction: str = ""  # the prompt ("" = the policy's training data's first instruction)
    blend_steps: int = 5  # a new chunk crossfades linearly from the old one over this many steps
    velocity: str = "difference"  # the motion lead's causal velocity: backward difference or a Kalman filter
    kalman_accel_sigma: float = 2.0  # the Kalman filter's white-acceleration noise (m/s²)
    spin_wait: bool = False  # on a robot: busy-wait for each tick (one core held; renders come faster, WallClock)
    inference_threads: int = 0  # torch threads of the policy's process (0: all cores but the control loop's)
    # safety: every limit is applied to every target, and every clamp is counted
    max_speed_mps: float = 0.25
    max_accel_mps2: float = 2.0
    max_angular_speed_dps: float = 90.0
    max_gripper_rate: float = 2.0  # open fraction per second
    min_gripper_distance_m: float = 0.08  # the two tool points never come closer
    stale_after_periods: float = 1.5  # camera frames or robot state older than this stop the arms

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.duration_s <= 0 or self.blend_steps < 0 or self.inference_threads < 0:
            raise ValueError("rate_hz and duration_s must be positive, blend_steps and inference_threads non-negative")
        if self.velocity not in VELOCITY_ESTIMATORS:
            raise ValueError(f"velocity must be one of {VELOCITY_ESTIMATORS}, got {self.velocity!r}")
        if min(self.max_speed_mps, self.max_accel_mps2, self.max_angular_speed_dps, self.max_gripper_rate) <= 0:
            raise ValueError("the speed, acceleration and gripper-rate limits must be positive")
        if not 1.0 <= self.stale_after_periods < 2.0:
            raise ValueError("stale_after_periods must lie in [1, 2): a stall must stop the arms within two periods")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz
