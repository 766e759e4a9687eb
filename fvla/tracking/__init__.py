"""Gripper tracking: rectified tag detection, per-frame poses, the GTSAM smoother and the
open/closed state (arrives with the tracking issues)."""
