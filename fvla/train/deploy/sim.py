"""A simulated bimanual robot in the synthetic world, with the fisheye that sees it: the demo's
and the tests' backend, closing the loop with rendered frames.

Each arm is kinematic with a first-order lag toward its commanded pose (time constant
``lag_s``), as an impedance-controlled arm follows a stiff spring; the grippers follow their
commands the same way. The camera renders the synthetic world (room, table, the arms and their
tagged grippers) at the rig's current time. Time is virtual (:class:`SimClock`): the rig advances
exactly one control period per tick however long this CPU takes to render.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.arms import ArmMount
from fvla.calibrate.camera import FisheyeCamera, paper_camera
from fvla.calibrate.gripper import BoxBody
from fvla.collect.actors import Arm, HandheldGripper
from fvla.collect.furniture import Tabletop, room
from fvla.collect.motion import grasp_rotation
from fvla.collect.synth import T_EE_GRIPPER, arm_bases, default_grippers, gripper_shapes, scaled_camera
from fvla.collect.world import World
from fvla.train.deploy.robot import ArmState, Camera, Clock, Robot
from fvla.train.deploy.safety import Workspace

EPOCH_NS = 1_700_000_000 * 10**9


@dataclass(frozen=True)
class SimConfig:
    scale: float = 1 / 3  # the camera's resolution against the paper camera's 1944²
    lag_s: float = 0.08  # the arms' first-order lag (impedance control's response)
    tag_size_m: float = 0.04
    seed: int = 0


class SimRig:
    """The simulated world's state: two arms, their grippers, the time."""

    def __init__(self, config: SimConfig = SimConfig(), camera: FisheyeCamera | None = None,
                 arms: tuple[str, str] = ("left", "right")) -> None:
        """``camera``: the fisheye the world is seen through (default: the paper's), at
        ``config.scale``; ``arms``: the two arms' names, left of the camera first."""
        self.config = config
        self.camera = scaled_camera(camera or paper_camera(), config.scale)
        self.top = Tabletop()
        rng = np.random.default_rng([config.seed, 7])
        self.world = World(self.camera, room(self.top, rng), supersample=1)
        grippers = default_grippers(config.tag_size_m)
        self.actors = {arm: HandheldGripper(g, BoxBody(), held_by_hand=False) for arm, g in zip(arms, grippers)}
        bases = arm_bases(self.top, np.random.default_rng([config.seed, 3]))
        self.mounts = {arm: ArmMount(arm, bases[side], T_EE_GRIPPER) for arm, side in zip(arms, ("left", "right"))}
        self.arm_shapes = {name: Arm(m.T_cam_base) for name, m in self.mounts.items()}
        self.t_ns = EPOCH_NS
        self.pose: dict[str, np.ndarray] = {}
        self.gripper: dict[str, float] = {}
        for name, side in zip(self.mounts, (-1.0, 1.0)):
            T_cam_tcp = se3.transform(grasp_rotation(np.radians(25), 0.0, np.radians(side * 10)),
                                      self.top.on_table(side * 0.25, 0.05, 0.18))
            self.pose[name] = self.base_from_tcp(name, T_cam_tcp)
            self.gripper[name] = 1.0
        self.target = {k: (v.copy(), self.gripper[k]) for k, v in self.pose.items()}

    def workspaces(self, half_m: float = 0.3) -> dict[str, Workspace]:
        """Each arm's box: ``half_m`` around where its end effector starts, in its base frame."""
        return {a: Workspace(T[:3, 3] - half_m, T[:3, 3] + half_m) for a, T in self.pose.items()}

    def tcp_in_camera(self, arm: str, T_base_ee: np.ndarray) -> np.ndarray:
        m = self.mounts[arm]
        return m.T_cam_base @ T_base_ee @ m.T_ee_gripper

    def base_from_tcp(self, arm: str, T_cam_tcp: np.ndarray) -> np.ndarray:
        m = self.mounts[arm]
        return se3.invert(m.T_cam_base) @ T_cam_tcp @ se3.invert(m.T_ee_gripper)

    def advance(self, dt_s: float) -> None:
        a = 1.0 - np.exp(-dt_s / self.config.lag_s)
        for arm, (T, g) in self.target.items():
            P = self.pose[arm]
            self.pose[arm] = se3.transform(se3.slerp(P[:3, :3], T[:3, :3], a), P[:3, 3] + a * (T[:3, 3] - P[:3, 3]))
            self.gripper[arm] += a * (g - self.gripper[arm])
        self.t_ns += int(round(dt_s * 1e9))

    def render(self) -> np.ndarray:
        shapes = []
        for arm, T in self.pose.items():
            actor = self.actors[arm]
            jaw = actor.gripper.jaw
            s, _ = gripper_shapes(actor, self.arm_shapes[arm], self.tcp_in_camera(arm, T), jaw.width_m(self.gripper[arm]))
            shapes += s
        return self.world.render([shapes])


class SimClock(Clock):
    """Virtual time: sleeping to the next tick advances the rig by exactly that much."""

    def __init__(self, rig: SimRig) -> None:
        self.rig = rig

    def now_ns(self) -> int:
        return self.rig.t_ns

    def sleep_until(self, t_ns: int) -> None:
        if t_ns > self.rig.t_ns:
            self.rig.advance((t_ns - self.rig.t_ns) * 1e-9)


class SimRobot(Robot):
    def __init__(self, rig: SimRig) -> None:
        self.rig = rig
        self.arms = tuple(rig.mounts)
        self.stopped = False

    def read(self) -> dict[str, ArmState]:
        return {a: ArmState(self.rig.pose[a].copy(), float(self.rig.gripper[a]), self.rig.t_ns) for a in self.arms}

    def send(self, targets: dict[str, tuple[np.ndarray, float]]) -> None:
        if not self.stopped:
            self.rig.target.update({a: (T.copy(), float(g)) for a, (T, g) in targets.items()})

    def stop(self) -> None:
        self.stopped = True
        self.rig.target = {a: (self.rig.pose[a].copy(), self.rig.gripper[a]) for a in self.arms}


class SimCamera(Camera):
    """Renders the rig now; ``stall_after_s`` makes it stop delivering (the watchdog's test)."""

    def __init__(self, rig: SimRig, stall_after_s: float | None = None) -> None:
        self.rig = rig
        self.stall_ns = None if stall_after_s is None else rig.t_ns + int(stall_after_s * 1e9)
        self._last: tuple[np.ndarray, int] | None = None

    def read(self) -> tuple[np.ndarray | None, int | None]:
        if self.stall_ns is not None and self.rig.t_ns >= self.stall_ns:
            return self._last if self._last is not None else (None, None)  # the last frame, ever older
        self._last = (self.rig.render(), self.rig.t_ns)
        return self._last
