"""Outlier removal before ground segmentation ("minimal denoising", paper Sec. 3.1).

Isolated returns (dust, multipath, a bird) matter most below the terrain: CSF's cloth rises
from below and would snag on them. Both methods are statistical outlier removal (SOR) with
``neighbors`` = k and ``std_ratio``, and return a keep mask (N,) bool:

- ``'statistical'`` (exact, as PCL): d(p) = the mean distance from p to its k nearest other
  points; p is dropped when d(p) > mean(d) + std_ratio * std(d) over the cloud. A KD-tree
  k-NN over 300k dense points costs ~0.7 s here, so this is an option, not the default.
- ``'voxel'`` (default, ~15 ms for 300k points): the same rule on a k-NN distance estimated
  from a voxel grid instead of a KD-tree. With n(p) the number of other points in the
  3 x 3 x 3 block of cubic cells of side ``voxel_size`` around p's cell (a block of side
  s = 3 voxel_size), d(p) is estimated as ``s * ((k + 1) / (n(p) + 1)) ** (1/3)``: the side of
  a cube holding k + 1 points at the density the block shows. One compiled pass (numba)
  counts the points per cell of a dense grid and sums each occupied cell's block once.

Like SOR, the voxel rule adapts to the cloud's density (a sparse cloud is not thinned out
just for being sparse). On forest-like clouds of 30k-300k points it keeps or drops the same
points as exact SOR for >98.5% of them and catches ~90% of the planted isolated outliers
(test/test_preprocessing.py holds the bounds).
"""

from __future__ import annotations

import numba
import numpy as np

from forestlpr_ros.config import DenoiseConfig

# Largest dense grid (cells) the voxel method allocates before it falls back to sorting.
_MAX_CELLS = 16_000_000


def voxel_neighbour_counts(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Number of other points (N,) int32 in the 3x3x3 cell block around each point.

    ``points`` (N,3) float, metres. A dense grid over the bounding box when it has at most
    ``_MAX_CELLS`` cells (the usual case: a 60 m submap at 0.5 m is ~1M cells), otherwise a
    sorted list of occupied cells (slower, same result).
    """
    blocks = _block_counts(points, voxel_size)
    return blocks - np.int32(1)


def _block_counts(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Points (N,) int32 in the 3x3x3 cell block around each point, itself included."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int32)
    return _counts_with_histogram(points, voxel_size)[0]


@numba.njit(cache=True, nogil=True)
def _grid_of(points, voxel_size):
    """The grid's origin (3,) float64, the points' minima, and its dims (3,) int64: the
    largest cell index ``int((c - min(c)) / voxel_size)`` (float64, as numpy would compute
    it) + 3 per axis, an empty border on both sides. The largest index is the index of the
    largest coordinate (it never decreases as a coordinate grows)."""
    x_low = x_high = points[0, 0]
    y_low = y_high = points[0, 1]
    z_low = z_high = points[0, 2]
    for i in range(1, points.shape[0]):
        x_low, x_high = min(x_low, points[i, 0]), max(x_high, points[i, 0])
        y_low, y_high = min(y_low, points[i, 1]), max(y_high, points[i, 1])
        z_low, z_high = min(z_low, points[i, 2]), max(z_high, points[i, 2])
    low = np.array([x_low, y_low, z_low], np.float64)
    high = np.array([x_high, y_high, z_high], np.float64)
    scale = 1.0 / voxel_size
    dims = np.empty(3, np.int64)
    for a in range(3):
        dims[a] = np.int64((high[a] - low[a]) * scale) + 3
    return low, dims


@numba.njit(cache=True, nogil=True)
def _flat_cells(points, low, voxel_size, dims):
    """Each point's flat cell index (N,) int64 in the bordered grid: (i+1, j+1, k+1)."""
    flat = np.empty(points.shape[0], np.int64)
    for p in range(points.shape[0]):
        flat[p] = _flat_cell(points, p, low, 1.0 / voxel_size, dims[1], dims[2])
    return flat


@numba.njit(cache=True, nogil=True, inline='always')
def _flat_cell(points, p, low, scale, d1, d2):
    """Point p's cell (i, j, k) = ``int((c - low) * scale)`` per axis (float64), flat in the
    bordered grid as (i + 1, j + 1, k + 1)."""
    i = np.int64((np.float64(points[p, 0]) - low[0]) * scale)
    j = np.int64((np.float64(points[p, 1]) - low[1]) * scale)
    k = np.int64((np.float64(points[p, 2]) - low[2]) * scale)
    return ((i + 1) * d1 + j + 1) * d2 + k + 1


@numba.njit(cache=True, nogil=True)
def _dense_block_counts(points, low, voxel_size, dims):
    """Block counts (N,) int32 on a dense occupancy grid, and their histogram; each
    occupied cell's 27-cell sum is computed once, by its first point (a 60 m submap at
    0.5 m: ~1M cells, a tenth occupied)."""
    n = points.shape[0]
    scale = 1.0 / voxel_size
    d1, d2 = dims[1], dims[2]
    occupancy = np.zeros(dims[0] * d1 * d2, np.int32)
    flat = np.empty(n, np.int32)
    for p in range(n):
        cell = _flat_cell(points, p, low, scale, d1, d2)
        flat[p] = cell
        occupancy[cell] += 1
    block = np.full(occupancy.shape[0], -1, np.int32)
    out = np.empty(n, np.int32)
    histogram = np.zeros(n + 1, np.int64)
    largest = 0
    for p in range(n):
        cell = np.int64(flat[p])
        total = block[cell]
        if total < 0:
            total = 0
            for di in (-d1 * d2, 0, d1 * d2):
                for dj in (-d2, 0, d2):
                    middle = cell + di + dj
                    total += occupancy[middle - 1] + occupancy[middle] + occupancy[middle + 1]
            block[cell] = total
        out[p] = total
        histogram[total] += 1
        largest = max(largest, total)
    return out, histogram[: largest + 1]


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels now, for float32 and float64 points."""
    config = DenoiseConfig()
    for dtype in (np.float32, np.float64):
        points = np.zeros((3, 3), dtype)
        points[2] = 10.0
        remove_outliers(points, config)
        _rows_counted_at_least(points, np.arange(3, dtype=np.int32), 1)


def _sparse_block_counts(flat: np.ndarray, dims: np.ndarray) -> np.ndarray:
    cells, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    block = np.zeros(len(cells), dtype=np.int64)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            for dk in (-1, 0, 1):
                shifted = cells + (di * dims[1] + dj) * dims[2] + dk
                where = np.minimum(np.searchsorted(cells, shifted), len(cells) - 1)
                found = cells[where] == shifted
                block[found] += counts[where[found]]
    return block[inverse].astype(np.int32)


def statistical_outlier_mask(points: np.ndarray, neighbors: int, std_ratio: float) -> np.ndarray:
    """Keep mask (N,) bool of classic statistical outlier removal (exact, KD-tree k-NN)."""
    from scipy.spatial import cKDTree

    xyz = np.asarray(points, dtype=np.float64)
    k = min(neighbors, len(xyz) - 1)
    if k < 1:
        return np.ones(len(xyz), dtype=bool)
    distances, _ = cKDTree(xyz).query(xyz, k=k + 1, workers=-1)
    mean_distance = distances[:, 1:].mean(axis=1)  # column 0 is the point itself
    threshold = mean_distance.mean() + std_ratio * mean_distance.std()
    return mean_distance <= threshold


def voxel_outlier_mask(
    points: np.ndarray, neighbors: int, std_ratio: float, voxel_size: float
) -> np.ndarray:
    """Keep mask (N,) bool of SOR on the voxel-grid k-NN distance estimate (module doc)."""
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    blocks, histogram = _counts_with_histogram(points, voxel_size)
    return blocks >= _least_kept_count(histogram, len(blocks), neighbors, std_ratio, voxel_size)


def outlier_mask(points: np.ndarray, config: DenoiseConfig) -> np.ndarray:
    """Keep mask (N,) bool for ``points`` (N,3) under ``config`` (all True when disabled)."""
    if not config.enabled:
        return np.ones(len(points), dtype=bool)
    if config.method == 'statistical':
        return statistical_outlier_mask(points, config.neighbors, config.std_ratio)
    return voxel_outlier_mask(points, config.neighbors, config.std_ratio, config.voxel_size)


def remove_outliers(points: np.ndarray, config: DenoiseConfig) -> np.ndarray:
    """The rows of ``points`` (N,3) that :func:`outlier_mask` keeps, in order (``points``
    itself when all are kept). The voxel method selects them in one compiled pass over
    its counts instead of through a mask."""
    if not config.enabled or len(points) == 0:
        return points
    if config.method == 'statistical':
        keep = statistical_outlier_mask(points, config.neighbors, config.std_ratio)
        return points if keep.all() else points[keep]
    blocks, histogram = _counts_with_histogram(points, config.voxel_size)
    least = _least_kept_count(
        histogram, len(blocks), config.neighbors, config.std_ratio, config.voxel_size
    )
    if int(blocks.min()) >= least:
        return points
    return _rows_counted_at_least(np.ascontiguousarray(points), blocks, least)


def _counts_with_histogram(points: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """n(p) + 1 per point (the block's points including p, (N,) int32) and their
    histogram (how many points have each count)."""
    points = np.ascontiguousarray(points)
    low, dims = _grid_of(points, float(voxel_size))
    if int(np.prod(dims)) > _MAX_CELLS:
        blocks = _sparse_block_counts(_flat_cells(points, low, float(voxel_size), dims), dims)
        return blocks, np.bincount(blocks)
    return _dense_block_counts(points, low, float(voxel_size), dims)


def _least_kept_count(
    histogram: np.ndarray, count: int, neighbors: int, std_ratio: float, voxel_size: float
) -> int:
    """The smallest block count a kept point has (the module doc's rule).

    d(n) takes one value per distinct count: mean and std over the histogram of counts
    (a few hundred values) instead of over every point; d falls with n, so the kept points
    are those with a count of at least the smallest n whose d(n) is in range (none kept:
    one more than any count).
    """
    present = np.flatnonzero(histogram)  # n + 1
    frequency = histogram[present].astype(np.float64)
    distance = 3.0 * voxel_size * np.cbrt((neighbors + 1.0) / present)
    mean = np.dot(frequency, distance) / count
    std = np.sqrt(max(np.dot(frequency, (distance - mean) ** 2) / count, 0.0))
    kept = present[distance <= mean + std_ratio * std]
    return int(kept.min()) if len(kept) else int(present[-1]) + 1


@numba.njit(cache=True, nogil=True)
def _rows_counted_at_least(points, blocks, least):
    """The rows whose block count is at least ``least``, in order, without a branch per
    row (each is written at the next free place, which advances only for a kept one)."""
    out = np.empty((points.shape[0] + 1, points.shape[1]), points.dtype)
    kept = 0
    for p in range(points.shape[0]):
        for c in range(points.shape[1]):
            out[kept, c] = points[p, c]
        kept += blocks[p] >= least
    return out[:kept]
