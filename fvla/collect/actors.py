"""What moves in the synthetic world: a handheld gripper with its tags, fingers, hand and
forearm; the objects it picks and places; occluders that cross the line of sight."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.gripper import BodyBounds, BoxBody, Gripper
from fvla.calibrate.tags import bordered_size_m
from fvla.collect.primitives import Box, Capsule, Ellipsoid, Quad, Shape
from fvla.collect.textures import tag_albedo

# The pistol grip and the hand around it, half extents (m) in the gripper frame.
GRIP_HALF_M = np.array([0.014, 0.045, 0.02])
HAND_HALF_M = np.array([0.042, 0.05, 0.046])


@dataclass(frozen=True)
class HandheldGripper:
    """A rigid gripper of ``gripper.json`` with the shapes that make it visible (a robot's
    gripper too, with ``held_by_hand`` off).

    ``body`` is the box under the tags (``None``: the gripper.json's declared ``body``, else the
    box around the tags' plates, which fits any layout whose tags sit on the faces of a box); a
    pistol grip under the body's -y face is
    held by a hand, whose forearm leaves toward ``forearm_dir_gripper``.
    """

    gripper: Gripper
    body: BoxBody | None = None
    body_rgb: tuple[float, float, float] = (0.22, 0.23, 0.25)
    finger_rgb: tuple[float, float, float] = (0.12, 0.12, 0.13)
    skin_rgb: tuple[float, float, float] = (0.80, 0.60, 0.48)
    sleeve_rgb: tuple[float, float, float] = (0.25, 0.32, 0.55)
    grip_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the hand's shift on the grip
    forearm_dir_gripper: tuple[float, float, float] = (0.0, -0.77, -0.64)
    forearm_length_m: float = 0.26
    finger_thickness_m: float = 0.012
    held_by_hand: bool = True  # False: a robot's gripper, mounted on its flange (no grip, hand, arm)
    _plates: tuple = field(init=False, repr=False, compare=False, default=())

    def __post_init__(self) -> None:
        g = self.gripper
        plates = tuple(tag_albedo(g.tag_family, i) for i in g.all_tag_ids())
        object.__setattr__(self, "_plates", plates)

    def body_box_gripper(self) -> tuple[np.ndarray, np.ndarray]:
        """(centre, half extents) of the body in the gripper frame."""
        if self.body is not None:
            return self.body.centre_gripper(self.gripper.jaw), self.body.half_extents_m()
        if self.gripper.body is not None:
            lo, hi = self.gripper.body.lo_gripper, self.gripper.body.hi_gripper
            return (lo + hi) / 2, (hi - lo) / 2
        corners = np.concatenate([c * 1.25 - c.mean(0) * 0.25
                                  for c in self.gripper.tag_corners_gripper().values()])
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        return (lo + hi) / 2, np.maximum((hi - lo) / 2 - 0.001, 0.005)

    def shapes(self, T_cam_gripper: np.ndarray, gap_m: float, fingers: bool = True) -> tuple[list[Shape], list[Quad]]:
        """The shapes at a pose with the fingers ``gap_m`` apart, and the tag plates among them
        (in the order of ``gripper.all_tag_ids()``: the body's, then the fingers'); ``fingers=False``
        leaves the two fingers and their tags out (what can hide them)."""
        g = self.gripper
        T = np.asarray(T_cam_gripper, dtype=np.float64)

        def at(centre_g, R_g=np.eye(3)):
            return T @ se3.transform(R_g, centre_g)

        def point(p_g):
            return T[:3, :3] @ np.asarray(p_g) + T[:3, 3]

        centre, half = self.body_box_gripper()
        # A plate is the black square and its one-module quiet zone.
        plate_half = bordered_size_m(g.tag_family, g.tag_size_m) / 2
        plates = [Quad(T @ T_tag, plate_half, plate_half, img) for T_tag, img in zip(g.T_gripper_tag, self._plates)]
        if fingers:
            for f, img in zip(g.finger_tags, self._plates[len(g.tag_ids):]):
                f_half = bordered_size_m(g.tag_family, f.size_m) / 2
                plates.append(Quad(T @ f.T_gripper_tag(gap_m), f_half, f_half, img))
        th = self.finger_thickness_m
        front = centre[2] + half[2]  # the body's face toward the fingers
        shapes: list[Shape] = [Box(at(centre), half, self.body_rgb)]
        rail_centre, rail_half = self._rail_gripper(front)
        shapes.append(Box(at(rail_centre), tuple(rail_half), self.finger_rgb))
        for side in (-1.0, 1.0) if fingers else ():
            shapes.append(Box(at([side * (gap_m / 2 + th / 2), 0.0, (front + 0.012) / 2]),
                              (th / 2, 0.01, (-(front + 0.012)) / 2), self.finger_rgb))
        if not self.held_by_hand:
            return shapes + plates, plates
        grip_centre, hand = self._grip_and_hand_gripper(centre, half)
        shapes.append(Box(at(grip_centre), tuple(GRIP_HALF_M), self.body_rgb))
        shapes.append(Ellipsoid(at(hand), tuple(HAND_HALF_M), self.skin_rgb))
        wrist = grip_centre - np.array([0.0, GRIP_HALF_M[1], 0.0])
        elbow = wrist + se3.normalize(np.asarray(self.forearm_dir_gripper)) * self.forearm_length_m
        shapes.append(Capsule(point(wrist), point(elbow), 0.033, self.sleeve_rgb))
        return shapes + plates, plates

    def _rail_gripper(self, body_front_z: float) -> tuple[np.ndarray, np.ndarray]:
        """(centre, half extents) of the rail the fingers slide on, in front of the body and as
        wide as the open jaw with its fingers."""
        half = np.array([self.gripper.jaw.open_width_m / 2 + self.finger_thickness_m, 0.011, 0.006])
        return np.array([0.0, 0.0, body_front_z + half[2]]), half

    def _grip_and_hand_gripper(self, body_centre: np.ndarray, body_half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The centres of the grip (under the body's -y face) and of the hand on it."""
        grip = body_centre - np.array([0.0, body_half[1] + GRIP_HALF_M[1], 0.0])
        return grip, grip + np.asarray(self.grip_offset_m)

    def declared_occluders(self, hand: bool = True, rail: bool = False) -> tuple[BodyBounds, ...]:
        """What rides with the gripper and can stand in front of its fingers, as
        ``gripper.json``'s ``occluders`` would declare it: with ``rail`` the rail the fingers
        slide on (seen from behind, it covers where the open fingers would be), with ``hand``
        the grip and the hand holding a hand-held gripper. The hand's box is its bulk, three
        quarters of the ellipsoid's semi-axes: the box around it would also hide the fingers from
        rays that pass its rounded edges (over random viewpoints that errs more than the bulk
        does). The forearm is left out: it leaves away from the fingers, and the box around its
        slanted capsule would cover far more than it."""
        centre, half = self.body_box_gripper()
        boxes = []
        if rail:
            rail_centre, rail_half = self._rail_gripper(centre[2] + half[2])
            boxes.append(BodyBounds(rail_centre - rail_half, rail_centre + rail_half))
        if hand and self.held_by_hand:
            grip_centre, hand_centre = self._grip_and_hand_gripper(centre, half)
            bulk = 0.75 * HAND_HALF_M
            boxes += [BodyBounds(grip_centre - GRIP_HALF_M, grip_centre + GRIP_HALF_M),
                      BodyBounds(hand_centre - bulk, hand_centre + bulk)]
        return tuple(replace(b, where=f"occluders[{k}]") for k, b in enumerate(boxes))

    def declared_gripper(self, hand: bool = True, rail: bool = False) -> Gripper:
        """The gripper.json a user of this gripper would write: the given one, with its
        :meth:`declared_occluders` unless it declares its own."""
        if self.gripper.occluders:
            return self.gripper
        return replace(self.gripper, occluders=self.declared_occluders(hand, rail))


@dataclass(frozen=True)
class Occluder:
    """A pole (a capsule) swept through the scene between ``t0_s`` and ``t1_s``: a passer-by's
    arm, a tool, anything that hides the gripper from the lens for a while."""

    t0_s: float
    t1_s: float
    start_cam: tuple[float, float, float]
    end_cam: tuple[float, float, float]
    axis_cam: tuple[float, float, float]
    half_length_m: float = 0.3
    radius_m: float = 0.04
    rgb: tuple[float, float, float] = (0.35, 0.3, 0.28)

    def shape(self, t_s: float) -> Shape:
        s = float(np.clip((t_s - self.t0_s) / (self.t1_s - self.t0_s), 0.0, 1.0))
        c = (1 - s) * np.asarray(self.start_cam) + s * np.asarray(self.end_cam)
        if not 0.0 < s < 1.0:  # parked far outside the scene when idle
            c = np.array([0.0, 0.0, -50.0])
        a = se3.normalize(np.asarray(self.axis_cam)) * self.half_length_m
        return Capsule(c - a, c + a, self.radius_m, self.rgb)


@dataclass(frozen=True)
class Arm:
    """A robot arm as the lens sees it: a column on its base, an upper arm and a forearm
    (capsules) reaching the gripper's flange, the elbow bent upward (two-link inverse
    kinematics). ``T_cam_base`` is the base frame in the camera frame (z up the column)."""

    T_cam_base: np.ndarray
    column_m: float = 0.25
    upper_m: float = 0.45
    fore_m: float = 0.45
    radius_m: float = 0.045
    rgb: tuple[float, float, float] = (0.82, 0.83, 0.85)

    def shapes(self, flange_cam: np.ndarray) -> list[Shape]:
        base = self.T_cam_base[:3, 3]
        up = self.T_cam_base[:3, 2]
        shoulder = base + up * self.column_m
        reach = np.asarray(flange_cam, dtype=np.float64) - shoulder
        dist = float(np.clip(np.linalg.norm(reach), 1e-6, self.upper_m + self.fore_m - 1e-6))
        axis = reach / np.linalg.norm(reach)
        bend = up - axis * (up @ axis)
        bend = bend / max(np.linalg.norm(bend), 1e-9)
        along = (self.upper_m**2 - self.fore_m**2 + dist**2) / (2 * dist)
        height = np.sqrt(max(self.upper_m**2 - along**2, 0.0))
        elbow = shoulder + axis * along + bend * height
        wrist = shoulder + axis * dist
        r = self.radius_m
        return [Capsule(base, shoulder, r * 1.2, self.rgb), Capsule(shoulder, elbow, r, self.rgb),
                Capsule(elbow, wrist, r * 0.85, self.rgb)]
