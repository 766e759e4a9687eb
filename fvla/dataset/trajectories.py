"""An episode's arm slots over its frames: the TCP pose in the shared frame and the gripper state
at every frame's time stamp, from a human episode's ``track.csv`` or a robot episode's MCAP
mapped into the camera with ``arms.json``, so that human and robot actions live in one frame.

The shared frame is the camera frame (DESIGN.md); a table frame would be one more transform
here once a table calibration exists.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fvla.calibrate.arms import ArmMount, interpolate_pose
from fvla.collect.recording import RobotRecording
from fvla.errors import FvlaError
from fvla.trackfile import read_track, row_pose


@dataclass(frozen=True, eq=False)
class SlotTrack:
    """One arm slot over an episode's N frames."""

    name: str  # the gripper's (human) or arm's (robot) name
    T_cam_tcp: np.ndarray  # (N, 4, 4), NaN where there is no pose
    has_pose: np.ndarray  # (N,) bool
    gripper: np.ndarray  # (N,) 0 closed .. 1 open, NaN where unknown

    @property
    def last_pose(self) -> int:
        """The last frame with a pose (-1 for none)."""
        found = np.flatnonzero(self.has_pose)
        return int(found[-1]) if len(found) else -1


@dataclass(frozen=True, eq=False)
class EpisodeTracks:
    t_ns: np.ndarray  # (N,) the frames' capture times
    slots: tuple[SlotTrack | None, ...]  # per arm slot; None: the episode has no such arm
    source: str  # "track.csv" or "mcap"

    def frames_per_step(self, action_rate_hz: float) -> int:
        """How many frames apart an action chunk's steps lie: the camera's frame rate over the
        action rate, a whole number (a 60 fps camera gives 30 Hz steps every other frame); 1 for
        ``action_rate_hz`` 0, a step per frame."""
        if action_rate_hz == 0 or len(self.t_ns) < 2:
            return 1
        fps = 1e9 / float(np.median(np.diff(self.t_ns)))
        ratio = fps / action_rate_hz
        k = round(ratio)
        if k < 1 or abs(ratio - k) > 0.03 * k:
            raise FvlaError(f"the video's {fps:.3g} fps is not a whole multiple of action_rate_hz={action_rate_hz:g}: "
                            f"set action_rate_hz={fps:.3g} (and the deploy loop's rate_hz to match), or 0 for a "
                            "step per frame")
        return k


def _slot_index(slots: tuple[str, ...], name: str, what: str) -> int:
    if name not in slots:
        raise FvlaError(f"{what} {name!r} is not an arm slot ({', '.join(slots)}); name it after a "
                        f"slot or set arm_slots=... to the names in use")
    return slots.index(name)


def human_tracks(track_csv: Path, stamps_ns: np.ndarray, slots: tuple[str, ...]) -> EpisodeTracks:
    """Slots from a tracked episode; a gripper never measured in it leaves its slot empty."""
    n = len(stamps_ns)
    rows = read_track(track_csv)
    poses: dict[str, np.ndarray] = {}
    opens: dict[str, np.ndarray] = {}
    for k, row in enumerate(rows):
        frame = int(row["frame"])
        if not 0 <= frame < n:
            raise FvlaError(f"{track_csv}, row {k + 2}: frame {frame} is not in the video ({n} frames); "
                            "the track belongs to another recording: re-run fvla-track run")
        if int(row["t_ns"]) != int(stamps_ns[frame]):
            raise FvlaError(f"{track_csv}, row {k + 2}: frame {frame}'s time stamp {row['t_ns']} differs "
                            f"from frames.csv's {stamps_ns[frame]}; re-run fvla-track run")
        name = row["gripper"]
        if name not in poses:
            poses[name] = np.full((n, 4, 4), np.nan)
            opens[name] = np.full(n, np.nan)
        T = row_pose(row)
        if T is not None:
            poses[name][frame] = T
        if row["open"] != "":
            opens[name][frame] = float(row["open"])
    out: list[SlotTrack | None] = [None] * len(slots)
    for name, T in poses.items():
        has = np.isfinite(T[:, 0, 0])
        if has.any():
            out[_slot_index(slots, name, "gripper")] = SlotTrack(name, T, has, opens[name])
    return EpisodeTracks(np.asarray(stamps_ns, dtype=np.int64), tuple(out), "track.csv")


def robot_tracks(recording: RobotRecording, mounts: dict[str, ArmMount], stamps_ns: np.ndarray,
                 slots: tuple[str, ...], max_gap_s: float) -> EpisodeTracks:
    """Slots from a robot recording: ``T_cam_tcp = T_cam_base · T_base_ee(t) · T_ee_gripper``,
    the end effector interpolated at each frame's time stamp; the gripper command likewise."""
    arms = [a for a in recording.arms if len(recording.poses[a].t_ns)]
    missing = [a for a in arms if a not in mounts]
    if missing:
        raise FvlaError(f"the recording has arm(s) {', '.join(missing)} that arms.json lacks "
                        f"(it has {', '.join(sorted(mounts))}); calibrate every arm with fvla-calibrate arms")
    n = len(stamps_ns)
    out: list[SlotTrack | None] = [None] * len(slots)
    for arm in arms:
        mount = mounts[arm]
        T = np.full((n, 4, 4), np.nan)
        for k, t in enumerate(stamps_ns):
            T_base_ee = interpolate_pose(recording.poses[arm], int(t), max_gap_s)
            if T_base_ee is not None:
                T[k] = mount.T_cam_base @ T_base_ee @ mount.T_ee_gripper
        g = recording.grippers[arm]
        grip = np.full(n, np.nan)
        if len(g.t_ns):
            inside = (stamps_ns >= g.t_ns[0]) & (stamps_ns <= g.t_ns[-1])
            grip[inside] = np.interp(stamps_ns[inside].astype(np.float64), g.t_ns.astype(np.float64), g.command)
        has = np.isfinite(T[:, 0, 0])
        if has.any():
            out[_slot_index(slots, arm, "arm")] = SlotTrack(arm, T, has, grip)
    return EpisodeTracks(np.asarray(stamps_ns, dtype=np.int64), tuple(out), "mcap")
