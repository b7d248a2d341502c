"""BEV density slices of height-normalised points (paper Sec. 3.2).

The points (M,3) come from :class:`forestlpr_ros.preprocessing.Preprocessor`: x, y in the
submap frame (sensor at the origin, x forward, y left, metres) and h, the height above the
ground. They are cut into ``num_slices`` slices of ``slice_height`` metres from ``z_min``;
each slice becomes a G x G image (G = size / resolution, 120 by default) of

    V(u, v) = log(count(u, v) + 1),   I = (V - V_min) / (V_max - V_min)   per slice,

natural log, and an image whose V is constant (an empty slice) is all zeros.

Grid orientation -- a map seen from above with the robot facing up:

- row index ``u`` grows towards -x: row 0 is the far *forward* edge (x = +size/2), the last
  row the rear edge (x = -size/2); ``u = floor((size/2 - x) / resolution)``;
- column index ``v`` grows towards -y: column 0 is the *left* edge (y = +size/2), the last
  column the right edge; ``v = floor((size/2 - y) / resolution)``;
- slice ``s = floor((h - z_min) / slice_height)``: slice 0 is the lowest band.

So the sensor sits at the corner shared by cells (G/2 - 1, G/2 - 1) and (G/2, G/2), and a
point at x = +0.25, y = +0.25 lands in row G/2 - 1, column G/2 - 1. Points outside the
square (including x = -size/2 or y = -size/2 exactly) or outside [z_min, z_max) are left out.
An image printed with ``imshow`` (row 0 on top) is therefore the bird's-eye view with
forward up and left on the left.
"""

from __future__ import annotations

import numba
import numpy as np

from forestlpr_ros.config import BevConfig


def bev_counts(points_h: np.ndarray, config: BevConfig) -> np.ndarray:
    """Point counts (S, G, G) int64 per slice and cell (orientation: module docstring)."""
    points = np.asarray(points_h)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f'points must have shape (M, 3), got {points.shape!r}')
    if points.dtype not in (np.float32, np.float64):
        points = points.astype(np.float64)
    counts = _count_cells(
        points,
        config.size / 2.0,
        float(config.resolution),
        float(config.z_min),
        float(config.slice_height),
        config.grid_cells,
        config.num_slices,
    )
    return counts.reshape(config.num_slices, config.grid_cells, config.grid_cells)


@numba.njit(cache=True, nogil=True)
def _count_cells(points, half, resolution, z_min, slice_height, cells, slices):
    """The counts of :func:`bev_counts`, flat, in one pass: each point's row, column and
    slice as ``floor`` of the float64 quotients (the module docstring's formulas)."""
    counts = np.zeros(slices * cells * cells, np.int64)
    for p in range(points.shape[0]):
        row = np.floor((half - np.float64(points[p, 0])) / resolution)
        col = np.floor((half - np.float64(points[p, 1])) / resolution)
        level = np.floor((np.float64(points[p, 2]) - z_min) / slice_height)
        if 0 <= row < cells and 0 <= col < cells and 0 <= level < slices:
            counts[(np.int64(level) * cells + np.int64(row)) * cells + np.int64(col)] += 1
    return counts


def warm_up() -> None:
    """Compile (or load from numba's cache) the counting kernel, float32 and float64."""
    for dtype in (np.float32, np.float64):
        bev_counts(np.zeros((1, 3), dtype), BevConfig())


def density_images(counts: np.ndarray) -> np.ndarray:
    """Counts (S, H, W) -> per-slice min-max normalised log(count + 1), float32 in [0, 1]."""
    values = np.log1p(np.asarray(counts, dtype=np.float64))
    low = values.min(axis=(1, 2), keepdims=True)
    span = values.max(axis=(1, 2), keepdims=True) - low
    with np.errstate(invalid='ignore', divide='ignore'):
        images = np.where(span > 0, (values - low) / np.where(span > 0, span, 1.0), 0.0)
    return images.astype(np.float32)


def bev_slices(points_h: np.ndarray, config: BevConfig) -> np.ndarray:
    """BEV density slices (S, G, G) float32 in [0, 1] of height-normalised points (M,3)."""
    return density_images(bev_counts(points_h, config))
