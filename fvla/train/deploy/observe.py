"""The policy's observation at deployment, built exactly as the training samples were: each arm
slot's tool point from the robot (``T_cam_base · T_base_ee · T_ee_gripper`` of ``arms.json``),
focal tracking with the motion lead from a causal velocity (the backward difference of
:class:`~fvla.render.focal.FocalTracker`, or a filterpy constant-velocity Kalman filter), the
shared renderer's global and local views with their token rays, the state vector of the
dataset, normalised with the fine-tuning statistics.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from fvla.calibrate.arms import ArmMount
from fvla.calibrate.camera import FisheyeCamera
from fvla.dataset.actions import STATE_PER_SLOT, slot_state
from fvla.dataset.config import DOMAIN_IDS
from fvla.dataset.stats import Normaliser
from fvla.errors import FvlaError
from fvla.render.config import RenderConfig
from fvla.render.focal import FocalTracker, lead_view
from fvla.render.renderer import Renderer
from fvla.render.views import VirtualView
from fvla.train.deploy.config import DeployConfig
from fvla.train.deploy.robot import ArmState


class KalmanLead:
    """A constant-velocity Kalman filter per tool point (filterpy); the view leads by its velocity."""

    def __init__(self, camera: FisheyeCamera, config: RenderConfig, accel_sigma: float, measurement_m: float = 0.002) -> None:
        from filterpy.kalman import KalmanFilter

        self.camera, self.config = camera, config
        self.accel_sigma, self.kf, self.t_ns = accel_sigma, KalmanFilter(dim_x=6, dim_z=3), None
        self.kf.H = np.hstack((np.eye(3), np.zeros((3, 3))))
        self.kf.R = np.eye(3) * measurement_m**2
        self.kf.P = np.diag([measurement_m**2] * 3 + [1.0] * 3)

    def update(self, t_ns: int, x_cam: np.ndarray) -> VirtualView:
        if self.t_ns is None:
            self.kf.x = np.concatenate((x_cam, np.zeros(3)))
        else:
            dt = (t_ns - self.t_ns) * 1e-9
            if dt <= 0:
                raise FvlaError(f"time stamps must increase: got {t_ns} after {self.t_ns}")
            F = np.eye(6)
            F[:3, 3:] = np.eye(3) * dt
            q = self.accel_sigma**2
            Q = np.zeros((6, 6))  # white acceleration, per axis [[dt⁴/4, dt³/2], [dt³/2, dt²]]
            Q[:3, :3], Q[:3, 3:], Q[3:, :3], Q[3:, 3:] = (np.eye(3) * q * dt**4 / 4, np.eye(3) * q * dt**3 / 2,
                                                          np.eye(3) * q * dt**3 / 2, np.eye(3) * q * dt**2)
            self.kf.predict(F=F, Q=Q)
            self.kf.update(x_cam)
        self.t_ns = t_ns
        return lead_view(self.camera, self.kf.x[:3], self.kf.x[3:], self.config)


class ObservationBuilder:
    def __init__(self, camera: FisheyeCamera, render_config: RenderConfig, mounts: dict[str, ArmMount],
                 slots: list[str], normaliser: Normaliser, instruction: str, config: DeployConfig) -> None:
        missing = [s for s in slots if s not in mounts]
        if missing:
            raise FvlaError(f"the policy's arm slots {', '.join(missing)} are not in arms.json "
                            f"(it has {', '.join(mounts)}); name the arms as the training data did")
        self.renderer = Renderer(camera, render_config)
        self.renderer.warm_up()  # before the loop: its first tick must not compile the map kernels
        self.mounts, self.slots, self.normaliser, self.instruction = mounts, slots, normaliser, instruction
        self.trackers = [KalmanLead(camera, render_config, config.kalman_accel_sigma) if config.velocity == "kalman"
                         else FocalTracker(camera, render_config) for _ in slots]
        self.render_s = 0.0

    def tcp(self, arm: str, state: ArmState) -> np.ndarray:
        m = self.mounts[arm]
        return m.T_cam_base @ state.T_base_ee @ m.T_ee_gripper

    def __call__(self, image: np.ndarray, t_ns: int, states: dict[str, ArmState]) -> tuple[dict, dict[str, np.ndarray]]:
        """The policy's batch of one, and each slot's T_cam_tcp the actions are relative to."""
        tcps = {arm: self.tcp(arm, states[arm]) for arm in self.slots}
        views = [tracker.update(t_ns, tcps[arm][:3, 3]) for arm, tracker in zip(self.slots, self.trackers)]
        start = time.perf_counter()
        obs = self.renderer.observe(image, views)
        self.render_s = time.perf_counter() - start  # the renderer's share, the paper's "rendering"
        state = np.concatenate([slot_state(tcps[a], states[a].gripper) for a in self.slots]).astype(np.float32)
        mask = np.ones(len(self.slots) * STATE_PER_SLOT, bool)
        batch = {
            "images": torch.from_numpy(np.stack([obs.global_image, *obs.local_images]))[None],
            "token_rays": torch.from_numpy(obs.token_rays_cam.astype(np.float32))[None],
            "token_valid": torch.from_numpy(obs.token_valid)[None],
            "state": torch.from_numpy(self.normaliser("robot", "state", state, mask))[None],
            "state_mask": torch.from_numpy(mask)[None],
            "domain": torch.tensor([DOMAIN_IDS["robot"]]), "instruction": [self.instruction],
        }
        return batch, tcps
