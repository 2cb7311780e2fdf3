"""Small numpy rasteriser for the 2-D maps (no GL needed): walls, discs and rings."""

from __future__ import annotations

import numpy as np

WALL = np.array([52, 56, 66], dtype=np.uint8)
FLOOR = np.array([246, 244, 238], dtype=np.uint8)
OUTSIDE = np.array([255, 255, 255], dtype=np.uint8)


def grid_image(walls: np.ndarray, size: int) -> np.ndarray:
    """A (size, size, 3) image of the map, centred, with square characters."""
    height, width = walls.shape
    scale = size / max(height, width)
    off_x = (size - width * scale) / 2
    off_y = (size - height * scale) / 2
    centers = np.arange(size) + 0.5
    cols = np.floor((centers - off_x) / scale).astype(int)
    rows = np.floor((centers - off_y) / scale).astype(int)
    col_ok = (cols >= 0) & (cols < width)
    row_ok = (rows >= 0) & (rows < height)
    image = np.empty((size, size, 3), dtype=np.uint8)
    image[:] = OUTSIDE
    inside = row_ok[:, None] & col_ok[None, :]
    wall = np.zeros((size, size), dtype=bool)
    rr, cc = np.meshgrid(np.clip(rows, 0, height - 1), np.clip(cols, 0, width - 1), indexing="ij")
    wall[inside] = walls[rr[inside], cc[inside]]
    image[inside & ~wall] = FLOOR
    image[inside & wall] = WALL
    return image


def _distance_grid(image: np.ndarray, x: float, y: float) -> np.ndarray:
    ys, xs = np.ogrid[: image.shape[0], : image.shape[1]]
    return np.sqrt((xs + 0.5 - x) ** 2 + (ys + 0.5 - y) ** 2)


def draw_disc(image: np.ndarray, x: float, y: float, radius: float, color) -> None:
    """Anti-aliased filled disc centred at pixel coordinates (x, y), in place."""
    alpha = np.clip(radius + 0.5 - _distance_grid(image, x, y), 0.0, 1.0)[..., None]
    image[:] = (image * (1 - alpha) + np.asarray(color, np.float64) * alpha).astype(np.uint8)


def draw_ring(image: np.ndarray, x: float, y: float, radius: float, width: float, color) -> None:
    alpha = np.clip(width / 2 + 0.5 - np.abs(_distance_grid(image, x, y) - radius), 0.0, 1.0)[..., None]
    image[:] = (image * (1 - alpha) + np.asarray(color, np.float64) * alpha).astype(np.uint8)
