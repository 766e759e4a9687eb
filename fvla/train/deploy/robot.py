"""What the loop needs of a robot and a camera, small enough that another arm is one file.

A :class:`Robot` reports each arm's end effector in its own base frame (as robots do) and takes
Cartesian targets in that frame; ``arms.json`` (``T_cam_base``, ``T_ee_gripper``) maps them into
the camera frame the policy works in. A :class:`Camera` gives the latest fisheye frame with its
capture time. A :class:`Clock` is the loop's time: the wall clock on a robot, a virtual one in
simulation (so a slow CPU slows the simulation, not the control it measures).
"""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ArmState:
    T_base_ee: np.ndarray  # (4, 4) the end effector (flange) in the arm's base frame
    gripper: float  # open fraction, 0 closed .. 1 open
    t_ns: int  # when it was measured


class Robot(abc.ABC):
    arms: tuple[str, ...]

    @abc.abstractmethod
    def read(self) -> dict[str, ArmState]:
        """Every arm's latest state."""

    @abc.abstractmethod
    def send(self, targets: dict[str, tuple[np.ndarray, float]]) -> None:
        """Cartesian targets: per arm ``(T_base_ee, gripper open fraction)``, already made safe."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop every arm where it is (the watchdog's and the operator's stop)."""

    def close(self) -> None:
        """Release the connection."""


class Camera(abc.ABC):
    @abc.abstractmethod
    def read(self) -> tuple[np.ndarray | None, int | None]:
        """The latest frame (H, W, 3) RGB and its capture time, or (None, None) when none came."""

    def close(self) -> None:
        """Release the device."""


class Clock(abc.ABC):
    @abc.abstractmethod
    def now_ns(self) -> int: ...

    @abc.abstractmethod
    def sleep_until(self, t_ns: int) -> None: ...

    def charge(self, seconds: float) -> None:
        """Work that took ``seconds`` of wall time (a virtual clock lets that time pass)."""


class WallClock(Clock):
    """``time.time_ns()``: the clock capture stamps frames with and robot recordings use.

    ``spin``: wait for the next tick by polling the clock instead of sleeping, the way real-time
    control loops hold a dedicated core. A core that waited comes back slow: on this virtual
    machine the observation rendered once per 33 ms period took 3.9 ms after a sleep and 2.2 ms
    after spinning, against 1.3 ms back to back (caches and TLBs refilled; ``fvla-train
    deploy-bench`` measures it), so spinning recovers part of it, at the price of one busy core.
    """

    def __init__(self, spin: bool = False) -> None:
        self.spin = spin

    def now_ns(self) -> int:
        return time.time_ns()

    def sleep_until(self, t_ns: int) -> None:
        if self.spin:
            while time.time_ns() < t_ns:
                pass
            return
        delay = (t_ns - time.time_ns()) * 1e-9
        if delay > 0:
            time.sleep(delay)


class LatestFrameCamera(Camera):
    """A capture source (``fvla.collect.capture.open_source``: a UVC/V4L2 device, or a recorded
    video played back at its own rate) read on its own thread; the loop takes the latest frame
    and never waits for one. When the source ends or stalls, the last frame only grows older,
    which is what the watchdog watches."""

    def __init__(self, source) -> None:
        import threading

        self.source = source
        self._latest: tuple[np.ndarray | None, int | None] = (None, None)
        self._lock = threading.Lock()
        self._running = True
        self._thread = threading.Thread(target=self._run, daemon=True, name="fvla-camera")
        self._thread.start()

    def _run(self) -> None:
        while self._running:
            frame = self.source.next_frame()
            if frame is None:
                return
            t_ns, rgb = frame
            with self._lock:
                self._latest = (rgb, t_ns)

    def read(self) -> tuple[np.ndarray | None, int | None]:
        with self._lock:
            return self._latest

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=2.0)
        self.source.close()
