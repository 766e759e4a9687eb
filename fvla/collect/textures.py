"""Surface images of the synthetic world: AprilTags from their real bit patterns, calibration
boards, and the procedural wood and clutter that give detectors false candidates."""

from __future__ import annotations

import numpy as np

from fvla.calibrate.tags import black_square_modules, tag_cells
from fvla.calibrate.target import AprilGrid, Checkerboard

BLACK, WHITE = 0.04, 0.92  # printed ink and paper albedo


def tag_albedo(family: str, tag_id: int) -> np.ndarray:
    return np.where(tag_cells(family, tag_id) > 0, WHITE, BLACK).astype(np.float32)


def aprilgrid_image(grid: AprilGrid, px_per_m: float) -> tuple[np.ndarray, float]:
    """The printed AprilGrid (white margin of one spacing around it) as an albedo image, and
    the margin in metres: the target frame's origin lies ``margin`` in from the top-left."""
    module = grid.tag_size_m / black_square_modules(grid.tag_family)
    margin = max(grid.tag_spacing * grid.tag_size_m, module)
    width, height = grid.size_m()
    px = int(np.ceil(max(px_per_m, 8 / module)))  # at least 8 texels per module
    size = (int(round((height + 2 * margin) * px)), int(round((width + 2 * margin) * px)))
    img = np.full(size, WHITE, np.float32)
    for r in range(grid.rows):
        for c in range(grid.cols):
            cells = tag_cells(grid.tag_family, grid.tag_id(r, c))[1:-1, 1:-1]
            x = margin + c * grid.pitch_m
            y = margin + r * grid.pitch_m
            _paint(img, cells, x, y, grid.tag_size_m, px)
    return img, margin


def checkerboard_image(board: Checkerboard, px_per_m: float) -> tuple[np.ndarray, float]:
    """The printed checkerboard with a white margin of one square, and that margin in metres.
    The top-left square is black."""
    cells = (np.indices((board.rows + 1, board.cols + 1)).sum(axis=0) % 2).astype(np.uint8)
    margin = board.square_m
    width, height = board.size_m()
    px = int(np.ceil(max(px_per_m, 8 / board.square_m)))
    img = np.full((int(round((height + 2 * margin) * px)), int(round((width + 2 * margin) * px))),
                  WHITE, np.float32)
    _paint(img, cells, margin, margin, height, px)
    return img, margin


def _paint(img: np.ndarray, cells: np.ndarray, x_m: float, y_m: float, height_m: float, px: float):
    """Paint binary ``cells`` (1 white) into ``img`` with its top-left at (x_m, y_m) metres and
    ``height_m`` tall, texel-exact (texels are assigned by their centres)."""
    rows, cols = cells.shape
    cell = height_m / rows
    y0, x0 = int(round(y_m * px)), int(round(x_m * px))
    y1, x1 = int(round((y_m + rows * cell) * px)), int(round((x_m + cols * cell) * px))
    ys = ((np.arange(y0, y1) + 0.5) / px - y_m) // cell
    xs = ((np.arange(x0, x1) + 0.5) / px - x_m) // cell
    block = cells[np.clip(ys.astype(int), 0, rows - 1)][:, np.clip(xs.astype(int), 0, cols - 1)]
    img[y0:y1, x0:x1] = np.where(block > 0, WHITE, BLACK)


def wood(p: np.ndarray, seed: int = 0) -> np.ndarray:
    """A wood-like table top: grain along x with slow colour variation (smooth at the pixel
    scale, so it needs no anti-aliasing, but full of weak edges)."""
    rng = np.random.default_rng(seed)
    freqs = rng.uniform(5, 40, size=(6, 2)) * np.array([[0.2, 1.0]])
    phase = rng.uniform(0, 2 * np.pi, size=6)
    g = sum(np.sin(p[:, 0] * f[0] + p[:, 1] * f[1] * 6 + ph) for f, ph in zip(freqs, phase))
    g = 0.5 + 0.5 * np.tanh(g / 3)
    base = np.array([0.62, 0.45, 0.30], np.float32)
    return (base * (0.75 + 0.35 * g[:, None])).astype(np.float32)


def clutter_image(rng: np.random.Generator, size_px: int = 64) -> np.ndarray:
    """A poster or box print: coloured blocks and dark square outlines, some with a grid of
    bits inside (tag-like false candidates that no valid code matches)."""
    img = np.ones((size_px, size_px, 3), np.float32) * rng.uniform(0.3, 0.9, 3).astype(np.float32)
    for _ in range(rng.integers(3, 9)):
        x, y = rng.integers(0, size_px - 8, 2)
        s = int(rng.integers(6, size_px // 2))
        colour = rng.uniform(0.0, 1.0, 3)
        if rng.random() < 0.4:  # a dark square with random bits: looks like a tag, decodes as none
            bits = rng.random((6, 6)) < 0.5
            cell = max(s // 8, 1)
            block = np.zeros((8 * cell, 8 * cell, 3), np.float32) + 0.05
            block[cell:7 * cell, cell:7 * cell] = np.where(
                np.kron(bits, np.ones((cell, cell), bool))[..., None], 0.9, 0.05)
            h = min(block.shape[0], size_px - y)
            w = min(block.shape[1], size_px - x)
            img[y:y + h, x:x + w] = block[:h, :w]
        else:
            img[y:y + s, x:x + s] = colour
    return img
