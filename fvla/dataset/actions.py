"""A sample's numbers: the state at frame t and the action chunk of the H steps after it.

Steps come at ``action_rate_hz`` (30 Hz, the paper's control rate): step k is frame t + k·s, with
s the camera's frame rate over the action rate (1 at 30 fps, 2 at 60 fps; see
:meth:`EpisodeTracks.frames_per_step`), so that a chunk means the same motion over the same time
whatever camera recorded it, and the deploy loop plays it back at the rate it was made for.

Per arm slot the state is 10 numbers, the TCP position (m), its rotation as the first two columns
of R (the continuous "6D" form; an axis-angle of an absolute orientation jumps at 180°) and the
gripper (0 closed .. 1 open). Per slot an action step is 7 numbers, an end-effector delta and the
gripper command at that step:

- ``relative`` (the default, as UMI and pi0.5's delta actions): step k against the pose at t,
  ``Δp_k = p_{t+ks} − p_t`` and ``Δr_k = log(R_{t+ks} R_tᵀ)``, both in the shared frame, so that
  every step of a chunk is anchored to the observation it is predicted from;
- ``per_step``: step k against step k−1 (the increments a velocity controller would send).

Two slots make the 14 numbers of the paper's actions (20 of the state). Masks say which numbers
are real: a slot with no arm is masked whole, steps past the end of the arm's last pose are
masked, and an unknown gripper state (no state model run) masks the gripper numbers only.
"""

from __future__ import annotations

import numpy as np

from fvla.calibrate import se3
from fvla.dataset.trajectories import EpisodeTracks, SlotTrack

STATE_PER_SLOT = 10
ACTION_PER_SLOT = 7
STATE_NAMES = ("x", "y", "z", "r11", "r21", "r31", "r12", "r22", "r32", "gripper")
ACTION_NAMES = ("dx", "dy", "dz", "drx", "dry", "drz", "gripper")


def slot_state(T_cam_tcp: np.ndarray, gripper: float) -> np.ndarray:
    """(10,) position, the first two columns of R, gripper."""
    return np.concatenate((T_cam_tcp[:3, 3], T_cam_tcp[:3, 0], T_cam_tcp[:3, 1], [gripper]))


def apply_delta(T_from: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """The pose a step's (6,) delta leads to from ``T_from``: ``p + Δp`` and ``exp(Δr) R``."""
    return se3.transform(se3.rotation_from_rotvec(delta[3:6]) @ T_from[:3, :3], T_from[:3, 3] + delta[:3])


def chunk_steps(slot: SlotTrack, t: int, horizon: int, stride: int = 1) -> int:
    """How many of the chunk's H steps (``stride`` frames apart) the slot's poses reach from t."""
    return max(0, min(horizon, (slot.last_pose - t) // stride))


def sample_reason(slot: SlotTrack, t: int, horizon: int, stride: int = 1) -> str | None:
    """Why frame t cannot be a sample for this slot, or None: its pose is ``lost``, or its chunk
    would span a frame without a pose that a later pose follows (``chunk_crosses_lost``)."""
    if not slot.has_pose[t]:
        return "lost"
    end = t + stride * chunk_steps(slot, t, horizon, stride)
    if end > t and not slot.has_pose[t + 1: end + 1].all():
        return "chunk_crosses_lost"
    return None


def slot_chunk(slot: SlotTrack, t: int, horizon: int, mode: str, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(H, 7) actions and their (H, 7) mask for frame t (which :func:`sample_reason` accepted),
    step k at frame t + k · stride."""
    actions = np.zeros((horizon, ACTION_PER_SLOT))
    mask = np.zeros((horizon, ACTION_PER_SLOT), dtype=bool)
    steps = chunk_steps(slot, t, horizon, stride)
    if steps == 0:
        return actions, mask
    frames = slice(t + stride, t + stride * steps + 1, stride)
    future = slot.T_cam_tcp[frames]
    anchors = (np.broadcast_to(slot.T_cam_tcp[t], future.shape) if mode == "relative"
               else slot.T_cam_tcp[t: t + stride * steps: stride])
    actions[:steps, :3] = future[:, :3, 3] - anchors[:, :3, 3]
    actions[:steps, 3:6] = se3.rotvec_from_rotation(future[:, :3, :3] @ anchors[:, :3, :3].transpose(0, 2, 1))
    mask[:steps, :6] = True
    gripper = slot.gripper[frames]
    known = np.isfinite(gripper)
    actions[:steps, 6] = np.where(known, gripper, 0.0)
    mask[:steps, 6] = known
    return actions, mask


def frame_numbers(tracks: EpisodeTracks, t: int, horizon: int, mode: str, stride: int = 1) -> dict[str, np.ndarray]:
    """State, actions and masks of frame t over all slots (float32 and bool arrays); the chunk's
    steps ``stride`` frames apart."""
    n_slots = len(tracks.slots)
    state = np.zeros((n_slots, STATE_PER_SLOT))
    state_mask = np.zeros((n_slots, STATE_PER_SLOT), dtype=bool)
    actions = np.zeros((horizon, n_slots, ACTION_PER_SLOT))
    action_mask = np.zeros((horizon, n_slots, ACTION_PER_SLOT), dtype=bool)
    for s, slot in enumerate(tracks.slots):
        if slot is None:
            continue
        g = slot.gripper[t]
        state[s] = slot_state(slot.T_cam_tcp[t], g if np.isfinite(g) else 0.0)
        state_mask[s] = True
        state_mask[s, -1] = bool(np.isfinite(g))
        actions[:, s], action_mask[:, s] = slot_chunk(slot, t, horizon, mode, stride)
    return {"state": state.reshape(-1).astype(np.float32), "state_mask": state_mask.reshape(-1),
            "actions": actions.reshape(horizon, -1).astype(np.float32),
            "action_mask": action_mask.reshape(horizon, -1)}


def state_pose(state: np.ndarray, slot: int) -> np.ndarray:
    """T_cam_tcp of a slot from a (raw) state vector: its position and the first two columns of R."""
    s = state[slot * STATE_PER_SLOT:(slot + 1) * STATE_PER_SLOT].astype(np.float64)
    x, y = s[3:6], s[6:9]
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, np.cross(x, y), s[:3]
    return T


def chunk_poses(T_cam_tcp_t: np.ndarray, slot_actions: np.ndarray, mode: str) -> np.ndarray:
    """(H, 4, 4) the future TCP poses a slot's (H, 7) chunk stands for (for checks and plots)."""
    out, previous = [], T_cam_tcp_t
    for step in slot_actions:
        anchor = T_cam_tcp_t if mode == "relative" else previous
        previous = apply_delta(anchor, step[:6])
        out.append(previous)
    return np.array(out)
