"""Outlier removal before ground segmentation ("minimal denoising", paper Sec. 3.1).

Isolated returns (dust, multipath, a bird) matter most below the terrain: CSF's cloth rises
from below and would snag on them. Both methods are statistical outlier removal (SOR) with
``neighbors`` = k and ``std_ratio``, and return a keep mask (N,) bool:

- ``'statistical'`` (exact, as PCL): d(p) = the mean distance from p to its k nearest other
  points; p is dropped when d(p) > mean(d) + std_ratio * std(d) over the cloud. A KD-tree
  k-NN over 300k dense points costs ~0.7 s here, so this is an option, not the default.
- ``'voxel'`` (default, ~10 ms for 300k points): the same rule on a k-NN distance estimated
  from a voxel grid instead of a KD-tree. With n(p) the number of other points in the
  3 x 3 x 3 block of cubic cells of side ``voxel_size`` around p's cell (a block of side
  s = 3 voxel_size), d(p) is estimated as ``s * ((k + 1) / (n(p) + 1)) ** (1/3)``: the side of
  a cube holding k + 1 points at the density the block shows. One ``bincount`` and a
  separable box sum on a dense grid compute all n(p).

Like SOR, the voxel rule adapts to the cloud's density (a sparse cloud is not thinned out
just for being sparse). On forest-like clouds of 30k-300k points it keeps or drops the same
points as exact SOR for >98.5% of them and catches ~90% of the planted isolated outliers
(test/test_preprocessing.py holds the bounds).
"""

from __future__ import annotations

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
    """Points (N,) in the 3x3x3 cell block around each point, itself included.

    uint16 where no block can exceed it, else int32: the counting passes move half the
    bytes, and :func:`voxel_outlier_mask` uses these directly.
    """
    if len(points) == 0:
        return np.zeros(0, dtype=np.int32)
    ijk = [_voxel_index(points[:, axis], voxel_size) for axis in range(3)]
    # +2: an empty border on both sides, so the box sum needs no bounds checks.
    dims = [int(index.max()) + 3 for index in ijk]
    cells = dims[0] * dims[1] * dims[2]
    # The flat index of (i + 1, j + 1, k + 1), computed in place in the first column.
    flat = ijk[0].astype(np.int32 if cells < 2**31 else np.int64, copy=False)
    flat *= dims[1]
    flat += ijk[1]
    flat *= dims[2]
    flat += ijk[2]
    flat += (dims[1] + 1) * dims[2] + 1
    if cells > _MAX_CELLS:
        return _sparse_block_counts(flat.astype(np.int64), np.array(dims, dtype=np.int64))
    occupancy = np.bincount(flat, minlength=cells)
    # A block holds at most 27 times the fullest cell (a 0.5 m cell of a 300k-point
    # submap holds ~1-2k points).
    small = 27 * int(occupancy.max()) <= np.iinfo(np.uint16).max
    grid = occupancy.astype(np.uint16 if small else np.int32).reshape(dims)
    return _block_sums(grid).ravel().take(flat)


def _voxel_index(column: np.ndarray, voxel_size: float) -> np.ndarray:
    """Cell index (N,) along one axis, ``int((c - min(c)) / voxel_size)`` in float64.

    In place on one float64 copy of the column (no further point-sized temporaries);
    int32 unless the index could exceed it.
    """
    values = column.astype(np.float64)
    values -= values.min()
    values *= 1.0 / voxel_size
    return values.astype(np.int32 if values.max() < 2**30 else np.int64)


def _block_sums(grid: np.ndarray) -> np.ndarray:
    """Sum of each interior cell's 3 x 3 x 3 block of an int (D0, D1, D2) grid.

    Separable: three passes of three-cell sums, each only over the cells the next pass or
    the result reads (the border of the output is left unset). The input is overwritten.
    """
    other = np.empty_like(grid)
    inner = slice(1, -1)
    np.add(grid[:-2], grid[inner], out=other[inner])
    other[inner] += grid[2:]
    np.add(other[inner, :-2], other[inner, inner], out=grid[inner, inner])
    grid[inner, inner] += other[inner, 2:]
    np.add(grid[inner, inner, :-2], grid[inner, inner, inner], out=other[inner, inner, inner])
    other[inner, inner, inner] += grid[inner, inner, 2:]
    return other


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
