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
    return blocks.astype(np.int32) - np.int32(1)


def _block_counts(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Points (N,) int32 in the 3x3x3 cell block around each point, itself included."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int32)
    ijk, dims = _cell_indices(np.ascontiguousarray(points), float(voxel_size))
    if int(np.prod(dims)) > _MAX_CELLS:
        # the flat index of (i + 1, j + 1, k + 1): an empty border on both sides
        flat = ((ijk[:, 0] + 1) * dims[1] + ijk[:, 1] + 1) * dims[2] + ijk[:, 2] + 1
        return _sparse_block_counts(flat, dims)
    return _dense_block_counts(ijk, dims)


@numba.njit(cache=True, nogil=True)
def _cell_indices(points, voxel_size):
    """(N,3) int64 cell indices ``int((c - min(c)) / voxel_size)`` per axis (in float64, as
    numpy would compute them) and the grid's dims (largest index + 3: an empty border)."""
    n = points.shape[0]
    low = np.full(3, np.inf)
    for i in range(n):
        for a in range(3):
            low[a] = min(low[a], np.float64(points[i, a]))
    scale = 1.0 / voxel_size
    ijk = np.empty((n, 3), np.int64)
    top = np.zeros(3, np.int64)
    for i in range(n):
        for a in range(3):
            cell = np.int64((np.float64(points[i, a]) - low[a]) * scale)
            ijk[i, a] = cell
            top[a] = max(top[a], cell)
    return ijk, top + 3


@numba.njit(cache=True, nogil=True)
def _dense_block_counts(ijk, dims):
    """Block counts on a dense occupancy grid; each occupied cell's 27-cell sum is computed
    once, by its first point (a 60 m submap at 0.5 m: ~1M cells, a tenth occupied)."""
    n = ijk.shape[0]
    d1, d2 = dims[1], dims[2]
    occupancy = np.zeros(dims[0] * d1 * d2, np.int32)
    flat = np.empty(n, np.int64)
    for i in range(n):
        cell = ((ijk[i, 0] + 1) * d1 + ijk[i, 1] + 1) * d2 + ijk[i, 2] + 1
        flat[i] = cell
        occupancy[cell] += 1
    block = np.full(occupancy.shape[0], -1, np.int32)
    out = np.empty(n, np.int32)
    for i in range(n):
        cell = flat[i]
        total = block[cell]
        if total < 0:
            total = 0
            for di in (-d1 * d2, 0, d1 * d2):
                for dj in (-d2, 0, d2):
                    middle = cell + di + dj
                    total += occupancy[middle - 1] + occupancy[middle] + occupancy[middle + 1]
            block[cell] = total
        out[i] = total
    return out


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels now, for float32 and float64 points."""
    for dtype in (np.float32, np.float64):
        _block_counts(np.zeros((2, 3), dtype), 0.5)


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
    # n(p) + 1: the block's points including p.
    blocks = _block_counts(points, voxel_size)
    # d(n) takes one value per distinct count: mean and std over the histogram of counts
    # (a few hundred values) instead of over every point; d falls with n, so the kept
    # points are those with a count of at least the smallest n whose d(n) is in range.
    histogram = np.bincount(blocks)
    present = np.flatnonzero(histogram)  # n + 1
    frequency = histogram[present].astype(np.float64)
    distance = 3.0 * voxel_size * np.cbrt((neighbors + 1.0) / present)
    mean = np.dot(frequency, distance) / len(blocks)
    std = np.sqrt(max(np.dot(frequency, (distance - mean) ** 2) / len(blocks), 0.0))
    kept = present[distance <= mean + std_ratio * std]
    return blocks >= (kept.min() if len(kept) else histogram.size)


def outlier_mask(points: np.ndarray, config: DenoiseConfig) -> np.ndarray:
    """Keep mask (N,) bool for ``points`` (N,3) under ``config`` (all True when disabled)."""
    if not config.enabled:
        return np.ones(len(points), dtype=bool)
    if config.method == 'statistical':
        return statistical_outlier_mask(points, config.neighbors, config.std_ratio)
    return voxel_outlier_mask(points, config.neighbors, config.std_ratio, config.voxel_size)
