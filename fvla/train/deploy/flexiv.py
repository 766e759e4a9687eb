"""Flexiv Rizon 4 arms through Flexiv's RDK (``pip install flexivrdk``; the paper's robots),
import-guarded: the project installs and tests without it.

Setup a user needs: the RDK's Python package matching the arms' firmware; the workstation on the
robots' network with the RDK's ports open; each arm in Remote mode on its teach pendant, released
from its E-stop, with its serial number (``Rizon4-XXXXXX``) given as ``--robot flexiv:left=SERIAL,
right=SERIAL``; the TCP on the pendant set to the flange (``arms.json``'s ``T_ee_gripper`` carries
the gripper's offset). Targets are streamed in the non-real-time Cartesian motion-force mode
(``NRT_CARTESIAN_MOTION_FORCE``, pure motion control), the gripper through the RDK's ``Gripper``
as a width. Poses cross the RDK as ``x y z qw qx qy qz`` (scalar first) in the base frame.
"""

from __future__ import annotations

import time

import numpy as np

from fvla.calibrate import se3
from fvla.errors import FvlaError
from fvla.train.deploy.robot import ArmState, Robot


def _rdk():
    try:
        import flexivrdk
    except ImportError:
        raise FvlaError("the Flexiv backend needs Flexiv's RDK: pip install flexivrdk (its version must match "
                        "the arms' firmware), or use --robot sim") from None
    return flexivrdk


def pose_to_rdk(T: np.ndarray) -> list[float]:
    x, y, z, qx, qy, qz, qw = se3.pose7_from_matrix(T)
    return [x, y, z, qw, qx, qy, qz]


def pose_from_rdk(pose) -> np.ndarray:
    x, y, z, qw, qx, qy, qz = (float(v) for v in pose)
    return se3.matrix_from_pose7(np.array([x, y, z, qx, qy, qz, qw]))


class FlexivArms(Robot):
    def __init__(self, serials: dict[str, str], gripper_width_m: float = 0.1, enable_timeout_s: float = 10.0) -> None:
        rdk = _rdk()
        self.arms = tuple(serials)
        self.width = gripper_width_m
        self.robots, self.grippers, self._sent_width = {}, {}, {}
        for arm, serial in serials.items():
            robot = rdk.Robot(serial)
            if robot.fault() and not robot.ClearFault():
                raise FvlaError(f"Flexiv {serial} ({arm}) has a fault that will not clear; see its pendant")
            robot.Enable()
            deadline = time.monotonic() + enable_timeout_s
            while not robot.operational():
                if time.monotonic() > deadline:
                    raise FvlaError(f"Flexiv {serial} ({arm}) did not become operational; is it in Remote mode "
                                    "and released from its E-stop?")
                time.sleep(0.1)
            robot.SwitchMode(rdk.Mode.NRT_CARTESIAN_MOTION_FORCE)
            self.robots[arm] = robot
            self.grippers[arm] = rdk.Gripper(robot)

    def read(self) -> dict[str, ArmState]:
        now = time.time_ns()
        out = {}
        for arm, robot in self.robots.items():
            states = robot.states()
            width = float(self.grippers[arm].states().width)
            out[arm] = ArmState(pose_from_rdk(states.tcp_pose), float(np.clip(width / self.width, 0.0, 1.0)), now)
        return out

    def send(self, targets: dict[str, tuple[np.ndarray, float]]) -> None:
        for arm, (T, g) in targets.items():
            self.robots[arm].SendCartesianMotionForce(pose_to_rdk(T))
            width = float(g) * self.width
            if abs(width - self._sent_width.get(arm, -1.0)) > 0.002:  # a gripper takes commands slower than 30 Hz
                self.grippers[arm].Move(width, 0.1, 20.0)
                self._sent_width[arm] = width

    def stop(self) -> None:
        for robot in self.robots.values():
            robot.Stop()

    def close(self) -> None:
        self.stop()
