"""Where a decoded change goes when the open place's share shows the fingers moving: on the
frame they stop on what they hold, or the frame they leave it."""

from __future__ import annotations

import numpy as np

from fvla.tracking.state_decode import transitions
from fvla.tracking.state_timing import changes_at_the_grasp

# The share of the open fingers' place showing the scene as a jaw closes on an object at frame 30
# (the fingers leave their open place from frame 26 on) and lets go at frame 70 (they reach the
# open place again at frame 73), as the bench's synthetic grippers do.
SHARE = np.concatenate([np.full(26, 0.02), [0.12, 0.37, 0.64, 0.89], np.full(40, 0.94),
                        [0.94, 0.78, 0.55, 0.24], np.full(26, 0.15)])
TRUTH = np.ones(len(SHARE), bool)
TRUTH[30:70] = False


def decoded(*changes: int) -> np.ndarray:
    out = np.ones(len(SHARE), bool)
    out[changes[0]:changes[1]] = False
    return out


def test_a_change_moves_to_where_the_fingers_stop_on_the_object_and_where_they_leave_it():
    # the open-place test turned closed two frames early and open three frames late
    moved = changes_at_the_grasp(decoded(28, 73), SHARE, 0.4, 8, 0.05)
    # the first frame level with the closed stretch (0.89: within 0.05 of 0.94, a frame before the
    # grasp), and the first frame off it (a frame after the fingers let go)
    assert transitions(moved).tolist() == [29, 71]
    assert np.sum(moved != TRUTH) == 2 < np.sum(decoded(28, 73) != TRUTH)
    # a change already there stays
    assert transitions(changes_at_the_grasp(decoded(29, 71), SHARE, 0.4, 8, 0.05)).tolist() == [29, 71]


def test_a_change_stays_without_shares_or_where_the_closed_place_does_not_show_the_scene():
    states = decoded(28, 73)
    assert np.array_equal(changes_at_the_grasp(states, np.full(len(SHARE), np.nan), 0.4, 8, 0.05), states)
    few = np.full(len(SHARE), np.nan)
    few[27:29] = SHARE[27:29]  # two shares: too few to tell a level
    assert np.array_equal(changes_at_the_grasp(states, few, 0.4, 8, 0.05), states)
    # an object in front of the open place: the closed stretch's share stays under the threshold
    assert np.array_equal(changes_at_the_grasp(states, SHARE * 0.4, 0.4, 8, 0.05), states)
    assert np.array_equal(changes_at_the_grasp(states, SHARE, 0.4, 0, 0.05), states)  # no window: off


def test_a_change_moves_only_where_its_window_sees_the_level_and_never_past_half_way_to_the_next():
    # a window too short to reach the closed stretch's level leaves the changes where they are
    assert transitions(changes_at_the_grasp(decoded(24, 76), SHARE, 0.4, 3, 0.05)).tolist() == [24, 76]
    # a closed blip two frames long: half way to each other leaves its changes no room to move
    blip = np.ones(len(SHARE), bool)
    blip[50:52] = False
    share = np.full(len(SHARE), 0.94)
    share[50] = 0.5
    assert np.array_equal(changes_at_the_grasp(blip, share, 0.4, 8, 0.05), blip)
    # one dip of the share inside a long closed stretch, far from the change, moves nothing
    dipped = SHARE.copy()
    dipped[50] = 0.3
    assert transitions(changes_at_the_grasp(decoded(28, 73), dipped, 0.4, 8, 0.05)).tolist() == [29, 71]


def test_an_opening_the_open_place_test_held_late_moves_back_to_where_the_fingers_left():
    # The jaw opens at frame 31: the share leaves the closed level (0.97) at once, falls under the
    # threshold for a frame, then hovers above it for four while the fingers travel (the test holds
    # those down), so the HMM turns the state only at 41, ten frames late, and the window before
    # it reads a level partway down the departure; moved again from where it lands, the level
    # read anew each time, it reaches where the departure began.
    share = np.concatenate([np.full(20, 0.6), np.full(11, 0.97),
                            [0.85, 0.59, 0.49, 0.16, np.nan, np.nan, 0.56, 0.59, 0.52, 0.51],
                            np.full(18, 0.02)])
    late = np.zeros(len(share), bool)
    late[41:] = True
    moved = changes_at_the_grasp(late, share, 0.4, 8, 0.05)
    assert transitions(moved).tolist() == [31]
    # A closed share that drifts lower farther back (the view changing as the hand moves: 0.91,
    # then 0.80 for the twelve frames before the fingers leave) is not the departure: the level is
    # read from the frames just before the change, and the change stays where the fingers left.
    drift = np.concatenate([np.full(20, 0.91), np.full(12, 0.80), [0.45, 0.1], np.full(10, 0.01)])
    change = np.zeros(len(drift), bool)
    change[32:] = True
    assert transitions(changes_at_the_grasp(change, drift, 0.4, 8, 0.05)).tolist() == [32]
