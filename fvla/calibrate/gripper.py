"""``gripper.json``: a rigid gripper carrying AprilTags, and its nominal GN01-like layout.

A tag's frame is AprilTag 3's (DESIGN.md): origin at the tag centre, x right, y down, z into the
tag, so a tag glued on a face has its z along the face's inward normal.

Tags on the body (``tags``) give the gripper's pose; tags on the moving fingers
(``finger_tags``, optional) give the jaw's opening, measured along each finger's travel once the
body's pose is known (as UMI measures its gripper's width). The body's box (``body``, optional)
says what hides the fingers from the camera; without it the box spanning the body's tags stands in.
Other boxes that ride with the gripper and hide the fingers too (``occluders``, optional: the
handle and the hand that holds it) are declared the same way.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.tags import bordered_size_m
from fvla.errors import FvlaError
from fvla.files import read_json, write_text_atomic


def tag_corners_tag(tag_size_m: float) -> np.ndarray:
    """(4, 3) corners in the tag frame, in pupil-apriltags' order (bottom-left, bottom-right,
    top-right, top-left of the upright tag)."""
    h = tag_size_m / 2
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class Jaw:
    open_width_m: float = 0.084
    closed_width_m: float = 0.012
    finger_length_m: float = 0.085

    def width_m(self, open_fraction: float) -> float:
        return self.closed_width_m + open_fraction * (self.open_width_m - self.closed_width_m)


# A finger named by its side: it moves along ±x by half the opening (a symmetric parallel jaw).
FINGER_TRAVEL = {"+x": (0.5, 0.0, 0.0), "-x": (-0.5, 0.0, 0.0)}


@dataclass(frozen=True, eq=False)
class FingerTag:
    """A tag on a moving finger. With the jaw opened to width w its pose in the gripper frame is
    ``T_gripper_tag(w) = Trans(w · travel_gripper) · T_gripper_tag_shut``: ``T_gripper_tag_shut`` is
    its pose with the jaw shut to width 0 (the fingers' inner faces touching), ``travel_gripper``
    (3,) how far it moves per metre of opening (±x/2 for either finger of a symmetric jaw; x for
    the moving finger of a jaw whose other finger is fixed)."""

    tag_id: int
    size_m: float
    travel_gripper: np.ndarray
    T_gripper_tag_shut: np.ndarray

    def T_gripper_tag(self, width_m: float) -> np.ndarray:
        T = self.T_gripper_tag_shut.copy()
        T[:3, 3] += width_m * self.travel_gripper
        return T

    def corners_gripper(self, width_m: float) -> np.ndarray:
        """(4, 3) corners in the gripper frame at opening ``width_m``, pupil-apriltags' order."""
        T = self.T_gripper_tag(width_m)
        return tag_corners_tag(self.size_m) @ T[:3, :3].T + T[:3, 3]

    @classmethod
    def from_dict(cls, data: Any, default_size_m: float) -> FingerTag:
        if ("finger" in data) == ("travel" in data):
            raise FvlaError(f"finger tag {data.get('id')}: give either 'finger' (+x or -x) or 'travel' [x, y, z]")
        if "finger" in data:
            if data["finger"] not in FINGER_TRAVEL:
                raise FvlaError(f"finger tag {data['id']}: 'finger' must be +x or -x, not {data['finger']!r}; "
                                "give 'travel' [x, y, z] for another jaw")
            travel = np.array(FINGER_TRAVEL[data["finger"]])
        else:
            travel = np.array([float(v) for v in data["travel"]])
        size = float(data.get("size_m", default_size_m))
        tag = cls(int(data["id"]), size, travel, se3.matrix_from_pose7(data["T_gripper_tag"]))
        if travel.shape != (3,) or not np.linalg.norm(travel) > 0 or not size > 0:
            raise FvlaError(f"finger tag {tag.tag_id}: needs a positive size_m and a non-zero travel [x, y, z]")
        return tag

    def to_dict(self) -> dict[str, Any]:
        side = next((k for k, v in FINGER_TRAVEL.items() if np.allclose(self.travel_gripper, v)), None)
        moves = {"finger": side} if side else {"travel": [round(float(v), 9) for v in self.travel_gripper]}
        return {"id": self.tag_id, "size_m": self.size_m, **moves,
                "T_gripper_tag": [round(float(v), 9) for v in se3.pose7_from_matrix(self.T_gripper_tag_shut)]}


@dataclass(frozen=True, eq=False)
class BodyBounds:
    """The gripper's body as a box, axis-aligned in the gripper frame, from corner ``lo_gripper``
    (3,) to ``hi_gripper`` (3,): what can stand between the camera and the fingers."""

    lo_gripper: np.ndarray
    hi_gripper: np.ndarray
    where: str = "body"  # the entry of gripper.json it came from, for errors

    def __post_init__(self) -> None:
        if self.lo_gripper.shape != (3,) or self.hi_gripper.shape != (3,) or not np.all(self.hi_gripper > self.lo_gripper):
            raise FvlaError(f"{self.where}: 'min_m' and 'max_m' must be [x, y, z] with every max above its min")

    @classmethod
    def from_dict(cls, data: Any, where: str = "body") -> BodyBounds:
        return cls(np.array([float(v) for v in data["min_m"]]), np.array([float(v) for v in data["max_m"]]), where)

    def to_dict(self) -> dict[str, Any]:
        return {"min_m": [round(float(v), 9) for v in self.lo_gripper],
                "max_m": [round(float(v), 9) for v in self.hi_gripper]}


@dataclass(frozen=True, eq=False)
class Gripper:
    """A gripper of ``gripper.json``. ``T_gripper_tag[i]`` (4x4) is the pose of body tag
    ``tag_ids[i]``; ``finger_tags`` ride on the fingers and measure the opening; ``body``, when
    declared, is the body's box (see :meth:`body_bounds`), and ``occluders`` the other boxes
    that move with the gripper and can hide its fingers (its handle, the hand holding it)."""

    name: str
    tag_family: str
    tag_size_m: float
    tag_ids: tuple[int, ...]
    T_gripper_tag: tuple[np.ndarray, ...]
    jaw: Jaw
    finger_tags: tuple[FingerTag, ...] = ()
    body: BodyBounds | None = None
    occluders: tuple[BodyBounds, ...] = ()

    def __post_init__(self) -> None:
        if not self.tag_ids:
            raise FvlaError(f"gripper {self.name!r} carries no tags; give at least one in 'tags'")
        ids = self.all_tag_ids()
        if len(set(ids)) != len(ids):
            raise FvlaError(f"gripper {self.name!r} lists a tag id twice (body and finger tags together): {list(ids)}")
        if not self.tag_size_m > 0:
            raise FvlaError(f"gripper {self.name!r}: tag_size_m must be positive, got {self.tag_size_m}")
        if not 0 <= self.jaw.closed_width_m < self.jaw.open_width_m:
            raise FvlaError(f"gripper {self.name!r}: the jaw needs 0 <= closed_width_m < open_width_m")

    def all_tag_ids(self) -> tuple[int, ...]:
        """The body's tags, then the fingers'."""
        return (*self.tag_ids, *(f.tag_id for f in self.finger_tags))

    def body_bounds(self) -> BodyBounds:
        """The declared body box, else the box spanning the body tags' corners: the tags sit on
        the body's faces, so the body fills at least that much (less than all of it where no tag
        reaches an edge)."""
        if self.body is not None:
            return self.body
        corners = np.concatenate(list(self.tag_corners_gripper().values()))
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        thin = hi - lo < 1e-3  # one flat face of tags: a body at least a millimetre deep
        return BodyBounds(np.where(thin, lo - 5e-4, lo), np.where(thin, hi + 5e-4, hi))

    def blocking_boxes(self) -> tuple[BodyBounds, ...]:
        """Everything that can stand between the camera and the fingers: the body, then the
        declared occluders."""
        return (self.body_bounds(), *self.occluders)

    def tag_corners_gripper(self) -> dict[int, np.ndarray]:
        """Each tag's four corners (4, 3) in the gripper frame, pupil-apriltags' order
        (read-only arrays, computed once: the tracker asks for them several times a frame)."""
        corners = self.__dict__.get("_tag_corners")
        if corners is None:
            c = tag_corners_tag(self.tag_size_m)
            corners = {i: c @ T[:3, :3].T + T[:3, 3] for i, T in zip(self.tag_ids, self.T_gripper_tag)}
            for a in corners.values():
                a.setflags(write=False)
            object.__setattr__(self, "_tag_corners", corners)
        return dict(corners)

    @classmethod
    def from_dict(cls, data: Any, source: str = "gripper.json") -> Gripper:
        try:
            jaw = Jaw(**data.get("jaw", {}))
            tags = data["tags"]
            ids = tuple(int(t["id"]) for t in tags)
            poses = tuple(se3.matrix_from_pose7(t["T_gripper_tag"]) for t in tags)
            size = float(data["tag_size_m"])
            fingers = tuple(FingerTag.from_dict(f, size) for f in data.get("finger_tags", []))
            body = BodyBounds.from_dict(data["body"]) if "body" in data else None
            occluders = tuple(BodyBounds.from_dict(o, f"occluders[{k}]") for k, o in enumerate(data.get("occluders", [])))
            return cls(name=str(data["name"]), tag_family=str(data.get("tag_family", "tag36h11")),
                       tag_size_m=size, tag_ids=ids, T_gripper_tag=poses, jaw=jaw, finger_tags=fingers, body=body,
                       occluders=occluders)
        except FvlaError as exc:
            raise FvlaError(f"{source}: {exc}") from None
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise FvlaError(f"{source}: not a valid gripper.json ({type(exc).__name__}: {exc}); "
                            "see DESIGN.md for the format") from None

    def to_dict(self) -> dict[str, Any]:
        out = {
            "name": self.name, "tag_family": self.tag_family, "tag_size_m": self.tag_size_m,
            "tags": [{"id": i, "T_gripper_tag": [round(float(v), 9) for v in se3.pose7_from_matrix(T)]}
                     for i, T in zip(self.tag_ids, self.T_gripper_tag)],
            "jaw": {"open_width_m": self.jaw.open_width_m, "closed_width_m": self.jaw.closed_width_m,
                    "finger_length_m": self.jaw.finger_length_m},
        }
        if self.finger_tags:
            out["finger_tags"] = [f.to_dict() for f in self.finger_tags]
        if self.body is not None:
            out["body"] = self.body.to_dict()
        if self.occluders:
            out["occluders"] = [o.to_dict() for o in self.occluders]
        return out

    def save(self, path: str | Path) -> None:
        write_text_atomic(path, json.dumps(self.to_dict(), indent=1) + "\n")


def load_gripper(path: str | Path) -> Gripper:
    data = read_json(path, f"{path}: no such gripper file")
    return Gripper.from_dict(data, source=str(path))


@dataclass(frozen=True)
class BoxBody:
    """A box-shaped gripper body behind the fingers, in the gripper frame: it spans
    x ∈ ±size_x/2, y ∈ ±size_y/2 and z from -(finger_length + size_z) to -finger_length."""

    size_x_m: float = 0.10
    size_y_m: float = 0.06
    size_z_m: float = 0.07

    def centre_gripper(self, jaw: Jaw) -> np.ndarray:
        return np.array([0.0, 0.0, -(jaw.finger_length_m + self.size_z_m / 2)])

    def half_extents_m(self) -> np.ndarray:
        return np.array([self.size_x_m, self.size_y_m, self.size_z_m]) / 2

    def bounds(self, jaw: Jaw) -> BodyBounds:
        centre, half = self.centre_gripper(jaw), self.half_extents_m()
        return BodyBounds(centre - half, centre + half)


def _face_tag_rotation(normal_gripper: np.ndarray) -> np.ndarray:
    """R_gripper_tag for a tag on a face with outward ``normal``: z into the face, y toward the
    fingertips (+z) where the face allows, else along +x."""
    z_t = -np.asarray(normal_gripper, dtype=np.float64)
    y_t = np.array([0.0, 0.0, 1.0]) if abs(z_t[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    y_t = se3.normalize(y_t - z_t * (y_t @ z_t))
    return np.column_stack((np.cross(y_t, z_t), y_t, z_t))


GN01_FACES = "-z:2,+y:2,+x:1,-x:1"  # two on the back (toward the user), two on top, one on each side


def parse_faces(spec: str) -> list[tuple[np.ndarray, int]]:
    """``"-z:2,+y:2,+x:1,-x:1"``: per face of the box (its outward normal in the gripper frame) the
    number of tags on it."""
    faces = []
    for item in spec.split(","):
        try:
            face, count = item.strip().split(":")
            sign, axis = {"+": 1.0, "-": -1.0}[face[0]], "xyz".index(face[1])
            n = int(count)
        except (ValueError, KeyError, IndexError):
            raise FvlaError(f"faces {spec!r}: give FACE:COUNT items such as -z:2,+y:2,+x:1,-x:1") from None
        if len(face) != 2 or n < 1:
            raise FvlaError(f"faces {spec!r}: {item!r} is not a face (+x .. -z) with at least one tag")
        normal = np.zeros(3)
        normal[axis] = sign
        faces.append((normal, n))
    if any((faces[i][0] == faces[j][0]).all() for i in range(len(faces)) for j in range(i)):
        raise FvlaError(f"faces {spec!r}: a face is listed twice")
    return faces


def box_tag_layout(name: str, first_id: int, tag_size_m: float = 0.03,
                   body: BoxBody = BoxBody(), jaw: Jaw = Jaw(), proud_m: float = 0.0005,
                   faces: str = GN01_FACES, family: str = "tag36h11") -> Gripper:
    """A nominal layout of tags on a box body (by default the GN01-like one, six tags: the body is
    held by a pistol grip under its -y face), glued ``proud_m`` off their faces, ids from
    ``first_id`` in the order of ``faces``. The tags of one face sit side by side along its
    longer edge, each centred in an equal share of it; a tag with its white border (10/8 of its
    size for tag36h11) must fit its share."""
    half = body.half_extents_m()
    centre = body.centre_gripper(jaw)
    quiet = bordered_size_m(family, tag_size_m)
    poses = []
    for normal, count in parse_faces(faces):
        axis = int(np.argmax(np.abs(normal)))
        in_plane = [k for k in range(3) if k != axis]
        along = max(in_plane, key=lambda k: half[k])  # the face's longer edge
        across = next(k for k in in_plane if k != along)
        if quiet > 2 * half[along] / count or quiet > 2 * half[across]:
            raise FvlaError(f"{count} tag(s) of {tag_size_m * 100:.1f} cm (with their white border) do not fit the "
                            f"{'+' if normal[axis] > 0 else '-'}{'xyz'[axis]} face of a {body.size_x_m}x{body.size_y_m}"
                            f"x{body.size_z_m} m body; use smaller tags or fewer on that face")
        for i in range(count):
            offset = np.zeros(3)
            offset[along] = ((i + 0.5) / count - 0.5) * 2 * half[along]
            t = centre + offset + normal * (half[axis] + proud_m)
            poses.append(se3.transform(_face_tag_rotation(normal), t))
    return Gripper(name=name, tag_family=family, tag_size_m=tag_size_m,
                   tag_ids=tuple(range(first_id, first_id + len(poses))), T_gripper_tag=tuple(poses), jaw=jaw,
                   body=body.bounds(jaw))


def finger_tag_layout(gripper: Gripper, first_id: int, size_m: float, face: str = "-z",
                      body: BoxBody = BoxBody(), fin_clearance_m: float = 0.02, finger_height_m: float = 0.02,
                      inset_m: float = 0.004, proud_m: float = 0.0005) -> Gripper:
    """``gripper`` with one tag on each finger of its symmetric jaw, ids ``first_id`` (the +x
    finger) and ``first_id + 1``, each on a plate that reaches outward from the finger's inner face
    (so the two plates never overlap, even shut):

    - ``face="-z"``: a fin rising from the finger's root, its tag ``fin_clearance_m`` above the
      ``body`` and facing back toward the user, where a camera behind the gripper sees it over
      the body (as UMI's wrist camera sees its finger tags);
    - ``face="+y"``: flat on the finger's top face near the fingertip, seen from above and in front.

    ``inset_m`` keeps the plate that far from the finger's root (a fin) or tip (on top).
    """
    quiet = bordered_size_m(gripper.tag_family, size_m)
    jaw = gripper.jaw
    if face == "-z":
        centre = [quiet / 2, body.size_y_m / 2 + fin_clearance_m + quiet / 2, -jaw.finger_length_m + inset_m]
        normal = [0.0, 0.0, -1.0]
    elif face == "+y":
        if quiet + 2 * inset_m > jaw.finger_length_m:
            raise FvlaError(f"a {size_m * 100:.1f} cm finger tag does not fit a {jaw.finger_length_m * 100:.1f} cm finger")
        centre = [quiet / 2, finger_height_m / 2 + proud_m, -(quiet / 2 + inset_m)]
        normal = [0.0, 1.0, 0.0]
    else:
        raise FvlaError(f"finger tags go on the -z (a fin facing back) or +y (the finger's top) face, not {face!r}")
    R = _face_tag_rotation(np.array(normal))
    tags = tuple(FingerTag(first_id + k, size_m, np.array(FINGER_TRAVEL[side]),
                           se3.transform(R, [sign * centre[0], centre[1], centre[2]]))
                 for k, (side, sign) in enumerate((("+x", 1.0), ("-x", -1.0))))
    return replace(gripper, finger_tags=tags)
