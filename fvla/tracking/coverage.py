"""Which viewpoints a state model's labelled clip taught it: a frame seen from elsewhere is one
the classifier extrapolates to.

A jaw view is normalised for where the gripper is in the image, not for the side it is seen
from: looking at the fingers from behind, from above or along the jaw axis shows different
faces of them, and a classifier trained on one short clip knows the state only from the sides
that clip showed, each state from its own. The direction from the fingers' centre to the
camera, in the gripper frame, names that side; the training's left-right flip (the jaw is
symmetric in x) makes a direction and its mirror in x the same, so x is folded to its size.
A classified frame is *outside the clip's views* when no labelled training frame of one of the
states was seen from within ``max_deg`` of it: reported so that a user knows to label a clip
from those sides, and counted for less in the decoding (``StateConfig.outside_evidence``): the
network's confidence there was never checked against a label.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.gripper import Jaw
from fvla.tracking.jaw import jaw_centre_gripper


def view_direction_gripper(T_cam_gripper: np.ndarray, jaw: Jaw) -> np.ndarray:
    """(3,) the unit direction from the fingers' centre to the camera in the gripper frame,
    its x folded to ``|x|``."""
    camera_g = se3.invert(np.asarray(T_cam_gripper, dtype=np.float64))[:3, 3]
    d = se3.normalize(camera_g - jaw_centre_gripper(jaw))
    d[0] = abs(d[0])
    return d


@dataclass(frozen=True, eq=False)
class ClipViews:
    """The view directions (:func:`view_direction_gripper`) of a clip's labelled training
    frames, per state."""

    closed: np.ndarray  # (M, 3)
    open: np.ndarray  # (N, 3)

    def nearest_deg(self, directions: np.ndarray) -> np.ndarray:
        """(K, 2) the angle in degrees from each of the (K, 3) directions to the nearest labelled
        closed frame's and open frame's (inf where the clip has none of a state)."""
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        out = np.full((len(d), 2), np.inf)
        for k, ref in enumerate((self.closed, self.open)):
            if len(ref):
                out[:, k] = np.degrees(np.arccos(np.clip(d @ ref.T, -1.0, 1.0).max(axis=1)))
        return out

    def outside(self, directions: np.ndarray, max_deg: float) -> np.ndarray:
        """(K,) bool: seen from farther than ``max_deg`` from every labelled frame of a state."""
        return self.nearest_deg(directions).max(axis=1) > max_deg

    def to_dict(self) -> dict:
        return {"closed": self.closed.round(5).tolist(), "open": self.open.round(5).tolist()}

    @classmethod
    def from_dict(cls, data: dict) -> ClipViews:
        return cls(*(np.asarray(data[s], dtype=np.float64).reshape(-1, 3) for s in ("closed", "open")))
