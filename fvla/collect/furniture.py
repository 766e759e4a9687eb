"""The static part of the synthetic world: a room, a wooden table under the camera, a shelf,
boxes and posters that fill the 220° field with texture and tag-like false candidates.

Scene frame = camera frame: the camera looks straight down (+z) at the table top
``camera_height_m`` below it; +y points toward the robot (or the demonstrator, who stands where
the robot would), -y forward across the table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fvla.calibrate import se3
from fvla.collect.primitives import Box, Plane, Quad, Shape
from fvla.collect.textures import clutter_image, wood

# The paper's tabletop placement extents (width x depth, metres), centred ahead of the camera.
REGIONS_M = {"R1": (0.80, 0.50), "R2": (1.30, 0.70), "R3": (1.80, 1.00)}


@dataclass(frozen=True)
class Tabletop:
    camera_height_m: float = 0.65  # camera centre above the table top
    table_centre_y_m: float = -0.45
    table_half_m: tuple[float, float] = (1.0, 0.6)
    table_top_to_floor_m: float = 0.75
    region_centre_y_m: float = -0.42  # where the placement regions are centred

    def table_z(self) -> float:
        return self.camera_height_m

    def on_table(self, x: float, y: float, height_m: float = 0.0) -> np.ndarray:
        """A point ``height_m`` above the table top at (x, y), in the camera frame."""
        return np.array([x, y, self.camera_height_m - height_m])


def _soft_tiles(square_m: float, base, contrast: float = 0.12):
    base = np.asarray(base, np.float32)

    def texture(p: np.ndarray) -> np.ndarray:
        s = np.sin(np.pi * p[:, 0] / square_m) * np.sin(np.pi * p[:, 1] / square_m)
        return base * (1.0 - contrast + contrast * np.tanh(3 * s)[:, None]).astype(np.float32)

    return texture


def printed_box(image: np.ndarray, half: np.ndarray):
    """A box texture: ``image`` printed on every face (each face's two in-face coordinates)."""
    h, w = image.shape[:2]

    def texture(p: np.ndarray) -> np.ndarray:
        axis = np.argmax(np.abs(p) / half, axis=1)
        a = np.where(axis == 0, p[:, 1] / half[1], p[:, 0] / half[0])
        b = np.where(axis == 2, p[:, 1] / half[1], p[:, 2] / half[2])
        col = np.clip(((a + 1) / 2 * w).astype(int), 0, w - 1)
        row = np.clip(((b + 1) / 2 * h).astype(int), 0, h - 1)
        return image[row, col]

    return texture


def room(top: Tabletop, rng: np.random.Generator) -> list[Shape]:
    """Floor, ceiling and walls (infinite planes), the table, a shelf, clutter and posters."""
    floor_z = top.camera_height_m + top.table_top_to_floor_m
    shapes: list[Shape] = [
        Plane([0, 0, 1], floor_z, _soft_tiles(0.5, (0.42, 0.40, 0.38))),
        Plane([0, 0, -1], 1.3, _soft_tiles(0.6, (0.88, 0.88, 0.85), 0.05)),
        Plane([0, -1, 0], 2.2, _soft_tiles(1.0, (0.70, 0.72, 0.68), 0.04)),
        Plane([0, 1, 0], 2.6, _soft_tiles(1.0, (0.66, 0.62, 0.58), 0.04)),
        Plane([1, 0, 0], 2.4, _soft_tiles(1.0, (0.60, 0.66, 0.72), 0.04)),
        Plane([-1, 0, 0], 2.4, _soft_tiles(1.0, (0.72, 0.66, 0.60), 0.04)),
    ]
    hx, hy = top.table_half_m
    shapes.append(Box(se3.transform(np.eye(3), top.on_table(0.0, top.table_centre_y_m, -0.02)),
                      (hx, hy, 0.02), texture=lambda p: wood(p, seed=1)))
    # a shelf at the far edge of the table: two uprights and two boards
    sx, sy = 0.45, top.table_centre_y_m - hy + 0.12
    shelf_rgb = (0.55, 0.42, 0.30)
    for dx in (-0.24, 0.24):
        shapes.append(Box(se3.transform(np.eye(3), top.on_table(sx + dx, sy, 0.2)), (0.01, 0.1, 0.2), shelf_rgb))
    for height in (0.2, 0.39):
        shapes.append(Box(se3.transform(np.eye(3), top.on_table(sx, sy, height)), (0.25, 0.1, 0.01), shelf_rgb))
    # printed boxes on the table's edges and on the floor
    for _ in range(10):
        half = rng.uniform([0.04, 0.04, 0.03], [0.14, 0.12, 0.15])
        on_floor = rng.random() < 0.4
        if on_floor:
            x, y = rng.uniform(-1.8, 1.8), rng.uniform(-1.8, 2.0)
            centre = np.array([x, y, floor_z - half[2]])
        else:
            x = rng.choice([-1, 1]) * rng.uniform(0.75, hx - 0.1)
            y = rng.uniform(top.table_centre_y_m - hy + 0.1, top.table_centre_y_m + hy - 0.1)
            centre = top.on_table(x, y, half[2])
        R = se3.rotation_about_z(rng.uniform(0, np.pi))
        shapes.append(Box(se3.transform(R, centre), half,
                          texture=printed_box(clutter_image(rng, 48), half)))
    # posters on the walls, facing into the room
    walls = [(np.array([0, -1.0, 0]), 2.2), (np.array([1.0, 0, 0]), 2.4), (np.array([-1.0, 0, 0]), 2.4)]
    for _ in range(6):
        normal, dist = walls[rng.integers(len(walls))]
        along = np.cross(normal, [0, 0, 1.0])
        centre = normal * (dist - 0.005) + along * rng.uniform(-1.2, 1.2) + np.array([0, 0, rng.uniform(-0.6, 0.8)])
        R = np.column_stack((-along, [0, 0, 1.0], normal))  # z into the wall, y down
        size = rng.uniform(0.25, 0.6)
        shapes.append(Quad(se3.transform(R, centre), size / 2, size / 2, clutter_image(rng, 64)))
    return shapes
