"""``gripper.json``: a rigid gripper carrying AprilTags, and its nominal GN01-like layout.

A tag's frame is AprilTag 3's (DESIGN.md): origin at the tag centre, x right, y down, z into the
tag, so a tag glued on a face has its z along the face's inward normal.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fvla.calibrate import se3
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


@dataclass(frozen=True, eq=False)
class Gripper:
    """A gripper of ``gripper.json``. ``T_gripper_tag[i]`` (4x4) is the pose of ``tag_ids[i]``."""

    name: str
    tag_family: str
    tag_size_m: float
    tag_ids: tuple[int, ...]
    T_gripper_tag: tuple[np.ndarray, ...]
    jaw: Jaw

    def __post_init__(self) -> None:
        if not self.tag_ids:
            raise FvlaError(f"gripper {self.name!r} carries no tags; give at least one in 'tags'")
        if len(set(self.tag_ids)) != len(self.tag_ids):
            raise FvlaError(f"gripper {self.name!r} lists a tag id twice: {list(self.tag_ids)}")
        if not self.tag_size_m > 0:
            raise FvlaError(f"gripper {self.name!r}: tag_size_m must be positive, got {self.tag_size_m}")
        if not 0 <= self.jaw.closed_width_m < self.jaw.open_width_m:
            raise FvlaError(f"gripper {self.name!r}: the jaw needs 0 <= closed_width_m < open_width_m")

    def tag_corners_gripper(self) -> dict[int, np.ndarray]:
        """Each tag's four corners (4, 3) in the gripper frame, pupil-apriltags' order."""
        c = tag_corners_tag(self.tag_size_m)
        return {i: c @ T[:3, :3].T + T[:3, 3] for i, T in zip(self.tag_ids, self.T_gripper_tag)}

    @classmethod
    def from_dict(cls, data: Any, source: str = "gripper.json") -> Gripper:
        try:
            jaw = Jaw(**data.get("jaw", {}))
            tags = data["tags"]
            ids = tuple(int(t["id"]) for t in tags)
            poses = tuple(se3.matrix_from_pose7(t["T_gripper_tag"]) for t in tags)
            return cls(name=str(data["name"]), tag_family=str(data.get("tag_family", "tag36h11")),
                       tag_size_m=float(data["tag_size_m"]), tag_ids=ids, T_gripper_tag=poses,
                       jaw=jaw)
        except FvlaError as exc:
            raise FvlaError(f"{source}: {exc}") from None
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise FvlaError(f"{source}: not a valid gripper.json ({type(exc).__name__}: {exc}); "
                            "see DESIGN.md for the format") from None

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name, "tag_family": self.tag_family, "tag_size_m": self.tag_size_m,
            "tags": [{"id": i, "T_gripper_tag": [round(float(v), 9) for v in se3.pose7_from_matrix(T)]}
                     for i, T in zip(self.tag_ids, self.T_gripper_tag)],
            "jaw": {"open_width_m": self.jaw.open_width_m, "closed_width_m": self.jaw.closed_width_m,
                    "finger_length_m": self.jaw.finger_length_m},
        }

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
                   faces: str = GN01_FACES) -> Gripper:
    """A nominal layout of tags on a box body (by default the GN01-like one, six tags: the body is
    held by a pistol grip under its -y face), glued ``proud_m`` off their faces, ids from
    ``first_id`` in the order of ``faces``. The tags of one face sit side by side along its
    longer edge, each centred in an equal share of it; a tag with its white border (10/8 of its
    size) must fit its share."""
    half = body.half_extents_m()
    centre = body.centre_gripper(jaw)
    quiet = tag_size_m * 10 / 8  # the tag with its one-module white border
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
    return Gripper(name=name, tag_family="tag36h11", tag_size_m=tag_size_m,
                   tag_ids=tuple(range(first_id, first_id + len(poses))), T_gripper_tag=tuple(poses), jaw=jaw)
