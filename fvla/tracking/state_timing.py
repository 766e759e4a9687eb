"""Where a decoded change of a jaw-view gripper goes: the frame where the fingers meet what they
close on, or leave it.

The HMM puts a change where the evidence turns, and the open-place test
(:mod:`fvla.tracking.background`) turns it as soon as the fingers leave their open place, a few
frames before they close on the object (the frame the gripper holds); opening, it turns when they
reach it, a few frames after they let go. The share of the open place that shows the scene
follows the fingers: it rises while they close and levels off where they stop, at the grasp
(the object, or the other finger), and, opening, it stays level until they start to move. So a
change into closed goes to the first frame from which the share stays level with the closed
stretch's, and a change into open to the first frame off the level of the closed frames before
it. Opening, the fingers may travel back into the test's reach for a few frames (the share falls,
then hovers above the threshold), so the HMM can put the change late by most of the window, with
that window's level partway down the departure: so an opening is moved again from where it
lands, while that moves it back, reading the level anew each time. A change with too few shares
around it, or whose closed stretch's share does not pass the test's threshold (its open place
never shows the scene), stays where the HMM put it.
"""

from __future__ import annotations

import numpy as np

from fvla.tracking.state_decode import transitions


def changes_at_the_grasp(is_open: np.ndarray, share: np.ndarray, threshold: float, window: int,
                         level_tolerance: float, min_shares: int = 3) -> np.ndarray:
    """``is_open`` (N,) with each change moved to where the fingers stop on the object or leave
    it, read from ``share`` (N,): the share of the open fingers' place showing the scene, NaN
    where it was not judged. A change moves at most ``window`` frames (a change into open, up to
    twice that back), and never past half way to its neighbours; "level" is within
    ``level_tolerance`` of the closed stretch's median share over ``window`` frames, which must be
    above ``threshold``."""
    out = np.asarray(is_open, dtype=bool).copy()
    share = np.asarray(share, dtype=np.float64)
    changes = transitions(out)
    n = len(out)
    for i, c in enumerate(changes):
        first = (changes[i - 1] + c) // 2 + 1 if i else 0  # half way to the neighbours
        last = (c + changes[i + 1]) // 2 if i + 1 < len(changes) else n
        hi = min(c + window, last)
        if out[c]:
            new = _where_the_fingers_left(share, c, max(c - 2 * window, first), hi, window, threshold,
                                          level_tolerance, min_shares)
        else:
            new = _where_the_fingers_stopped(share, c, max(c - window, first), hi, threshold, level_tolerance,
                                             min_shares)
        before, after = out[c - 1], out[c]
        if new > c:
            out[c:new] = before
        else:
            out[new:c] = after
    return out


def _level(closed_share: np.ndarray, threshold: float, level_tolerance: float, min_shares: int) -> float | None:
    """The share under which the fingers are away from where they closed, or None where the closed
    frames hold too few shares, or too low a one to tell."""
    closed_share = closed_share[np.isfinite(closed_share)]
    if len(closed_share) < min_shares:
        return None
    median = float(np.median(closed_share))
    return median - level_tolerance if median > threshold else None


def _off_level(share: np.ndarray, lo: int, hi: int, level: float) -> np.ndarray:
    return np.flatnonzero(np.isfinite(share[lo:hi]) & (share[lo:hi] < level)) + lo


def _where_the_fingers_stopped(share: np.ndarray, c: int, lo: int, hi: int, threshold: float,
                               level_tolerance: float, min_shares: int) -> int:
    """A change into closed at ``c``: the first frame after the last one in ``[lo, hi)`` off the
    level of the closed frames ``[c, hi)``."""
    level = _level(share[c:hi], threshold, level_tolerance, min_shares)
    off = _off_level(share, lo, hi, level) if level is not None else []
    return int(off[-1]) + 1 if len(off) else c


def _where_the_fingers_left(share: np.ndarray, c: int, reach: int, hi: int, window: int, threshold: float,
                            level_tolerance: float, min_shares: int) -> int:
    """A change into open at ``c``: the first frame off the level of the ``window`` closed frames
    before it, and again from there while that moves it back (not past ``reach``), so that it
    follows the fingers' whole departure even where the test held part of it closed; the level
    is read anew before each step, so a closed share that drifts lower, farther back, does not
    count as the departure."""
    new = c
    while True:
        lo = max(new - window, reach)
        level = _level(share[lo:new], threshold, level_tolerance, min_shares)
        off = _off_level(share, lo, hi, level) if level is not None else []
        if len(off) == 0 or off[0] == new or (new != c and off[0] > new):
            return new
        new = int(off[0])
