"""Action chunks in time: each chunk is stamped with its observation's capture time, so step k of
it is the target for ``t_obs + k·period``; at a control tick the step for that time is taken,
and steps whose time passed while the chunk was being computed are dropped (counted).

Blending: when a new chunk arrives, the targets crossfade from the old chunk's to the new one's
over ``blend_steps`` ticks (positions and gripper linearly, rotations by slerp), so a new chunk
never makes the arm jump; once the old chunk runs out, the new one is taken alone. This is
temporal ensembling reduced to its last two chunks (ACT averages all overlapping ones), which
keeps the newest observation in charge after ``blend_steps`` ticks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fvla.calibrate import se3

Targets = dict[str, tuple[np.ndarray, float]]  # per arm: T_cam_tcp (4x4), gripper open fraction


@dataclass(frozen=True)
class Chunk:
    t_obs_ns: int  # the observation's capture time
    period_ns: int
    steps: tuple[Targets, ...]  # step k (from 1) is the target for t_obs + k·period

    def at(self, t_ns: int) -> Targets | None:
        k = int(round((t_ns - self.t_obs_ns) / self.period_ns))
        if k < 1 or k > len(self.steps):
            return None
        return self.steps[k - 1]


def blend(a: Targets, b: Targets, w: float) -> Targets:
    """(1 − w)·a + w·b per arm (slerp for the rotation)."""
    out = {}
    for arm in b:
        if arm not in a:
            out[arm] = b[arm]
            continue
        (Ta, ga), (Tb, gb) = a[arm], b[arm]
        R = se3.slerp(Ta[:3, :3], Tb[:3, :3], w)
        out[arm] = (se3.transform(R, (1 - w) * Ta[:3, 3] + w * Tb[:3, 3]), (1 - w) * ga + w * gb)
    return out


class ChunkScheduler:
    def __init__(self, blend_steps: int) -> None:
        self.blend_steps = blend_steps
        self.current: Chunk | None = None
        self.previous: Chunk | None = None
        self.blend_start_ns = 0
        self.dropped = 0  # steps that were stale when their chunk arrived

    def add(self, chunk: Chunk, now_ns: int) -> None:
        self.dropped += sum(1 for k in range(1, len(chunk.steps) + 1)
                            if chunk.t_obs_ns + k * chunk.period_ns < now_ns - chunk.period_ns // 2)
        self.previous, self.current, self.blend_start_ns = self.current, chunk, now_ns

    def target(self, now_ns: int) -> Targets | None:
        if self.current is None:
            return None
        new = self.current.at(now_ns)
        old = self.previous.at(now_ns) if self.previous is not None else None
        if new is None:
            return None  # the newest chunk has run out: hold
        if old is None or self.blend_steps == 0:
            return new
        ticks = round((now_ns - self.blend_start_ns) / self.current.period_ns)  # since the new chunk arrived
        w = (ticks + 1) / (self.blend_steps + 1)
        return new if w >= 1.0 else blend(old, new, w)
