"""Human-like handheld motions: reach, grasp, transfer, release, retreat, as minimum-jerk
segments between waypoints (the speed profile of human point-to-point reaches), each with an
arc and a peak speed drawn from the range people move at."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fvla.calibrate import se3


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Position fraction 10s³ - 15s⁴ + 6s⁵ of a minimum-jerk move at time fraction s ∈ [0, 1];
    its peak speed is 1.875 times the mean speed."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s)


MIN_JERK_PEAK = 1.875


@dataclass(frozen=True)
class Waypoint:
    p_cam: np.ndarray  # TCP position (3,)
    R_cam_gripper: np.ndarray  # (3, 3)
    open_fraction: float  # 1 open, 0 closed: the command once this waypoint is reached
    dwell_s: float = 0.0  # time spent here before moving on (the jaw moves during it)


@dataclass(frozen=True)
class Segment:
    t0_s: float
    t1_s: float
    a: Waypoint
    b: Waypoint
    arc_m: float  # height of the arc over the straight line, along arc_dir
    arc_dir: np.ndarray


class HandPlan:
    """A gripper's trajectory through waypoints: dwell (the jaw moves while it waits), then
    move with a minimum-jerk profile whose duration gives the drawn peak speed."""

    def __init__(self, waypoints: list[Waypoint], peak_speeds_mps: list[float],
                 up_cam: np.ndarray, jaw_time_s: float = 0.35, start_s: float = 0.0):
        self.segments: list[Segment] = []
        self.waypoints = waypoints
        self.jaw_time_s = jaw_time_s
        self.jaw_events: list[tuple[float, float, float]] = []  # (t, from, to)
        t, state = start_s, 1.0
        for a, b, v in zip(waypoints[:-1], waypoints[1:], peak_speeds_mps):
            t, state = self._dwell(t, state, a)
            dist = float(np.linalg.norm(b.p_cam - a.p_cam))
            duration = max(MIN_JERK_PEAK * dist / v, 0.4)
            self.segments.append(Segment(t, t + duration, a, b, 0.15 * dist, up_cam))
            t += duration
        self.end_s, _ = self._dwell(t, state, waypoints[-1])

    def _dwell(self, t: float, state: float, wp: Waypoint) -> tuple[float, float]:
        """Wait at a waypoint; if its jaw command differs, the jaw moves while waiting."""
        if wp.open_fraction != state:
            self.jaw_events.append((t, state, wp.open_fraction))
            return t + max(wp.dwell_s, self.jaw_time_s), wp.open_fraction
        return t + wp.dwell_s, state

    def pose(self, t_s: float) -> np.ndarray:
        """T_cam_gripper (4x4) at time t: moving along a segment, or held at a waypoint."""
        done = [seg for seg in self.segments if seg.t0_s <= t_s]
        if not done:
            wp = self.waypoints[0]
            return se3.transform(wp.R_cam_gripper, wp.p_cam)
        seg = done[-1]
        m = float(min_jerk(np.array((t_s - seg.t0_s) / (seg.t1_s - seg.t0_s))))
        p = seg.a.p_cam + (seg.b.p_cam - seg.a.p_cam) * m + seg.arc_dir * seg.arc_m * np.sin(np.pi * m)
        return se3.transform(se3.slerp(seg.a.R_cam_gripper, seg.b.R_cam_gripper, m), p)

    def open_fraction(self, t_s: float) -> float:
        value = 1.0
        for t0, a, b in self.jaw_events:
            if t_s >= t0:
                s = min((t_s - t0) / self.jaw_time_s, 1.0)
                value = a + (b - a) * float(min_jerk(np.array(s)))
        return value

    def is_open(self, t_s: float) -> bool:
        """The state label: open while the jaw is more than half open (the truth's ``open``)."""
        return self.open_fraction(t_s) >= 0.5


def grasp_rotation(tilt_rad: float, yaw_rad: float, heading_rad: float) -> np.ndarray:
    """R_cam_gripper of a gripper held by a person across the table on the camera's +y side:
    approach (z) down the camera's +z, tilted away from the person by ``tilt``, turned about
    the approach by ``yaw``, with the person's arm at ``heading`` about the vertical."""
    base = np.column_stack(([-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]))
    c, s = np.cos(tilt_rad), np.sin(tilt_rad)
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # about x: z leans to -y
    return se3.rotation_about_z(heading_rad) @ tilt @ base @ se3.rotation_about_z(yaw_rad)
