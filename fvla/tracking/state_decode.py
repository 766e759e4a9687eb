"""Temporal decoding of the open/closed state: a two-state hidden Markov model over the
per-frame probabilities.

The state switches at a prior rate ``switch_per_s`` (the switch probability over a frame
interval dt is ``1 - exp(-rate dt)``, so irregular stamps are handled), scaled per interval by a
weight: a person (or a robot) holds the hand still while the jaw works, so the tracker's TCP
speed makes a change likelier where the hand is still (:func:`still_weights`), and a change that
no frame shows (the jaw hidden) is placed in the hidden stretch's pause, not where a reach slows
to zero between two moves. A frame's P(open) is its emission, clipped to
``[p_floor, 1 - p_floor]`` so that no single frame outweighs its neighbours (one blurred frame
cannot flip the state, a few consistent ones can); a frame with no evidence (jaw hidden, tags
lost) emits nothing, and a classifier's frame from a side its labelled clip did not show counts
for less (:func:`tempered`). Viterbi gives the states, forward-backward the posterior P(open) per frame.
"""

from __future__ import annotations

import numpy as np


def _switch_probabilities(t_ns: np.ndarray, switch_per_s: float, weights: np.ndarray | None) -> np.ndarray:
    dt = np.maximum(np.diff(np.asarray(t_ns, dtype=np.float64)) * 1e-9, 0.0)
    rate = switch_per_s * (1.0 if weights is None else np.asarray(weights, dtype=np.float64))
    return np.minimum(-np.expm1(-rate * dt), 0.5)  # (N-1,)


def _emissions(p_open: np.ndarray, p_floor: float) -> np.ndarray:
    """(N, 2) likelihoods of (closed, open); a NaN probability (no evidence) emits nothing."""
    p = np.clip(np.asarray(p_open, dtype=np.float64), p_floor, 1.0 - p_floor)
    e = np.stack([1.0 - p, p], axis=1)
    e[~np.isfinite(p)] = 0.5
    return e


def tempered(p_open: np.ndarray, weight: float) -> np.ndarray:
    """``p_open`` with its log-odds times ``weight`` (a power likelihood, ``p^w / (p^w + (1-p)^w)``):
    evidence counted as ``weight`` of a frame, for a classifier whose confidence was not checked
    where it spoke. A confident frame keeps most of its say (0.999 at 0.5 becomes 0.97, against
    ``p_floor``'s 0.98) and still moves the state; a run of middling ones moves it less."""
    p = np.clip(np.asarray(p_open, dtype=np.float64), 1e-12, 1.0 - 1e-12)  # NaN (no evidence) stays NaN
    return 1.0 / (1.0 + np.exp(-weight * (np.log(p) - np.log1p(-p))))


def decode_states(t_ns: np.ndarray, p_open: np.ndarray, switch_per_s: float, p_floor: float,
                  switch_weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(states (N,) bool, True = open; posterior P(open) (N,)) for frames at ``t_ns`` with
    per-frame ``p_open`` (NaN where the frame has no evidence); ``switch_weights`` (N-1,) scale
    the switch rate between consecutive frames (None: 1 throughout)."""
    n = len(p_open)
    if n == 0:
        return np.zeros(0, bool), np.zeros(0)
    switch = _switch_probabilities(t_ns, switch_per_s, switch_weights)
    e = _emissions(p_open, p_floor)
    log_e = np.log(e)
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


def still_weights(t_ns: np.ndarray, positions_m: np.ndarray, window_s: float, still_mps: float,
                  boost: float) -> np.ndarray:
    """(N-1,) switch-rate weights from the TCP's speed: ``1 + boost`` where the hand is still,
    falling to 1 as its speed passes ``still_mps`` (``1 + boost · exp(-(v / still_mps)²)``). The
    speed is the displacement over about ``window_s`` around each interval, so the tracker's
    millimetre noise does not read as motion, and, with a window about as long as the jaw takes
    to move, neither does the moment a hand's reach slows to zero between two moves: only a pause
    that long does. ``positions_m`` (N, 3) is NaN where the track is lost, and an interval
    without a speed (the track lost) keeps the plain rate."""
    t = np.asarray(t_ns, dtype=np.float64) * 1e-9
    p = np.asarray(positions_m, dtype=np.float64)
    n = len(t)
    if n < 2:
        return np.ones(0)
    mid = (t[:-1] + t[1:]) / 2
    lo = np.clip(np.searchsorted(t, mid - window_s / 2, side="left"), 0, n - 1)
    hi = np.clip(np.searchsorted(t, mid + window_s / 2, side="right") - 1, 0, n - 1)
    hi = np.maximum(hi, np.arange(1, n))
    lo = np.minimum(lo, np.arange(n - 1))
    speed = np.linalg.norm(p[hi] - p[lo], axis=1) / np.maximum(t[hi] - t[lo], 1e-9)
    weights = 1.0 + boost * np.exp(-(speed / still_mps) ** 2)
    weights[~np.isfinite(weights)] = 1.0
    return weights


def transitions(states: np.ndarray) -> np.ndarray:
    """The frames where the state differs from the frame before."""
    s = np.asarray(states).astype(np.int8)
    return np.flatnonzero(np.diff(s)) + 1
