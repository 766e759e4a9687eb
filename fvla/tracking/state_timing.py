"""Where a decoded change of a jaw-view gripper goes: the frame where the fingers meet what they
close on, or leave it.

The HMM puts a change where the evidence turns, and the open-place test
(:mod:`fvla.tracking.background`) turns it as soon as the fingers leave their open place, a few
frames before they close on the object (the frame the gripper holds); opening, it turns when they
reach it, a few frames after they let go. The share of the open place that shows the scene
follows the fingers: it rises while they close and levels off where they stop, at the grasp
(the object, or the other finger), and, opening, it stays level until they start to move. So a
change into closed goes to the first frame from which the share stays level with the closed
stretch's, and a change into open to the first frame of the run off the level of the closed
stretch before it that reaches the change. Opening, the fingers may travel back into the test's
reach for a few frames (the share falls, then hovers above the threshold), so the HMM can put the
change late by most of the window: the closed level is read from the frames before the window
where it has enough shares, and the change may move back that far. A change with too few shares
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
    judged = np.isfinite(share)
    changes = transitions(out)
    n = len(out)
    for i, c in enumerate(changes):
        first = (changes[i - 1] + c) // 2 + 1 if i else 0  # half way to the neighbours
        last = (c + changes[i + 1]) // 2 if i + 1 < len(changes) else n
        lo, hi = max(c - window, first), min(c + window, last)
        closing = not out[c]
        if closing:
            closed_part = share[c:hi]
        else:
            earlier = max(c - 2 * window, first)
            if judged[earlier:lo].sum() >= min_shares:  # the level from before the fingers' departure
                closed_part, lo = share[earlier:lo], earlier
            else:
                closed_part = share[lo:c]
        closed_part = closed_part[np.isfinite(closed_part)]
        if len(closed_part) < min_shares or np.median(closed_part) <= threshold:
            continue
        level = np.median(closed_part) - level_tolerance
        off = np.flatnonzero(judged[lo:hi] & (share[lo:hi] < level)) + lo  # the fingers away from it
        if len(off) == 0:
            continue
        if closing:  # the first frame after the last one off the level
            new = int(off[-1]) + 1
        else:  # the first frame of the run off the level that reaches the change (or starts after it)
            at = np.flatnonzero(judged[lo:hi] & (share[lo:hi] >= level)) + lo
            at = at[at < max(c, int(off[0]))]
            new = int(at[-1]) + 1 if len(at) else int(off[0])
        before, after = out[c - 1], out[c]
        if new > c:
            out[c:new] = before
        else:
            out[new:c] = after
    return out
