"""Temporal decoding of the open/closed state: a two-state hidden Markov model over the
per-frame probabilities.

The state switches at a prior rate ``switch_per_s`` (the switch probability over a frame
interval dt is ``1 - exp(-rate dt)``, so irregular stamps are handled); a classified frame's
P(open) is its emission, clipped to ``[p_floor, 1 - p_floor]`` so that no single frame outweighs
its neighbours (one blurred frame cannot flip the state, a few consistent ones can); a frame
that was not classified (interpolated, lost) emits nothing and takes the state its neighbours
imply. Viterbi gives the states, forward-backward the posterior P(open) per frame.
"""

from __future__ import annotations

import numpy as np


def _transitions(t_ns: np.ndarray, switch_per_s: float) -> np.ndarray:
    dt = np.maximum(np.diff(np.asarray(t_ns, dtype=np.float64)) * 1e-9, 0.0)
    return -np.expm1(-switch_per_s * dt)  # (N-1,) switch probabilities


def _emissions(p_open: np.ndarray, p_floor: float) -> np.ndarray:
    """(N, 2) likelihoods of (closed, open); a NaN probability (no view) emits nothing."""
    p = np.clip(np.asarray(p_open, dtype=np.float64), p_floor, 1.0 - p_floor)
    e = np.stack([1.0 - p, p], axis=1)
    e[~np.isfinite(p)] = 0.5
    return e


def decode_states(t_ns: np.ndarray, p_open: np.ndarray, switch_per_s: float, p_floor: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(states (N,) bool, True = open; posterior P(open) (N,)) for frames at ``t_ns`` with
    per-frame ``p_open`` (NaN where the frame has no view)."""
    n = len(p_open)
    if n == 0:
        return np.zeros(0, bool), np.zeros(0)
    switch = _transitions(t_ns, switch_per_s)
    log_e = np.log(_emissions(p_open, p_floor))
    log_stay, log_switch = np.log1p(-switch), np.log(np.maximum(switch, 1e-300))

    # Viterbi
    score = np.log(0.5) + log_e[0]
    back = np.zeros((n, 2), dtype=np.int8)
    for k in range(1, n):
        stay, move = score + log_stay[k - 1], score[::-1] + log_switch[k - 1]
        back[k] = np.where(stay >= move, [0, 1], [1, 0])
        score = np.maximum(stay, move) + log_e[k]
    states = np.zeros(n, dtype=np.int8)
    states[-1] = int(np.argmax(score))
    for k in range(n - 1, 0, -1):
        states[k - 1] = back[k, states[k]]

    # forward-backward, normalised per step
    e = _emissions(p_open, p_floor)
    alpha = np.zeros((n, 2))
    alpha[0] = 0.5 * e[0]
    alpha[0] /= alpha[0].sum()
    for k in range(1, n):
        s = switch[k - 1]
        a = alpha[k - 1] * (1 - s) + alpha[k - 1][::-1] * s
        alpha[k] = a * e[k]
        alpha[k] /= alpha[k].sum()
    beta = np.ones(2)
    posterior = np.zeros(n)
    posterior[-1] = alpha[-1, 1]
    for k in range(n - 2, -1, -1):
        s = switch[k]
        b = e[k + 1] * beta
        beta = b * (1 - s) + b[::-1] * s
        beta /= beta.sum()
        post = alpha[k] * beta
        posterior[k] = post[1] / post.sum()
    return states.astype(bool), posterior


def transitions(states: np.ndarray) -> np.ndarray:
    """The frames where the state differs from the frame before."""
    s = np.asarray(states).astype(np.int8)
    return np.flatnonzero(np.diff(s)) + 1
