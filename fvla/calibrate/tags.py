"""The AprilTag families' codes, as printed: the modules of a tag in the AprilTag project's
orientation (what the synthetic world paints and the printables print)."""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from fvla.errors import FvlaError

# OpenCV's aruco module carries the AprilTag families' codes with the AprilTag project's ids.
_ARUCO_FAMILIES = {
    "tag16h5": cv2.aruco.DICT_APRILTAG_16h5,
    "tag25h9": cv2.aruco.DICT_APRILTAG_25h9,
    "tag36h10": cv2.aruco.DICT_APRILTAG_36h10,
    "tag36h11": cv2.aruco.DICT_APRILTAG_36h11,
}


def tag_cells(family: str, tag_id: int) -> np.ndarray:
    """The tag as printed, one value per module (1 white, 0 black): the black border, the data
    bits and the one-module white quiet zone around them, e.g. (10, 10) for tag36h11.

    Upright as the AprilTag project publishes it: ``cv2.aruco`` draws these dictionaries rotated
    by 180°, so its image is turned back here (DESIGN.md).
    """
    if family not in _ARUCO_FAMILIES:
        raise FvlaError(f"tag family {family!r} is not one this project can draw; "
                        f"use one of {', '.join(_ARUCO_FAMILIES)}")
    dictionary = cv2.aruco.getPredefinedDictionary(_ARUCO_FAMILIES[family])
    if not 0 <= tag_id < len(dictionary.bytesList):
        raise FvlaError(f"{family} has ids 0..{len(dictionary.bytesList) - 1}, not {tag_id}")
    n = dictionary.markerSize + 2
    cells = cv2.aruco.generateImageMarker(dictionary, int(tag_id), n) > 127
    return np.pad(np.rot90(cells, 2), 1, constant_values=True).astype(np.uint8)


@lru_cache(maxsize=None)
def black_square_modules(family: str) -> int:
    """Modules across the tag's black square, the side ``tag_size_m`` measures (8 for tag36h11,
    7 for tag25h9, 6 for tag16h5): one module is ``tag_size_m`` divided by this."""
    return int(tag_cells(family, 0).shape[0]) - 2


def bordered_size_m(family: str, size_m: float) -> float:
    """The side of a tag of ``size_m`` (its black square) with its one-module white border:
    10/8 of it for tag36h11."""
    modules = black_square_modules(family)
    return size_m * (modules + 2) / modules
