"""A cloth settled on the lowest points of a grid, every node updated at once per iteration.

CSF (see :mod:`.ground`) lets a cloth rise from below the cloud until it rests on the
lowest returns, stiff enough not to climb into trunks and shrubs. The library moves one
node at a time for hundreds of iterations (~250 ms for a 300k-point forest submap). The
same idea, written for a grid:

1. **Raster.** The cloth's nodes are CSF's grid (spacing ``r``, node (row j, column i) at
   (x0 + i r, y0 + j r), two-node border); each node holds the lowest z among the points
   whose rounded cell index is that node (``inf`` where none).
2. **Membrane.** The settled cloth C is the fixed point of

       C = min(lowest, mean of the 4 neighbours of C + lift)

   a membrane pressed up against the lowest points with a constant ``lift`` (the gravity of
   CSF's flipped cloud): it rests on them wherever they are the ground, and spans gaps,
   trunks and shrubs whose lowest return lies higher than the membrane can bend (``lift``
   is the height a free node may stand above its neighbours' mean; at the default 5 mm and
   0.3 m spacing it rises ~2 cm over a 0.9 m trunk and ~0.2 m over a 3 m shrub, and still
   follows the terrain's bumps closely enough for the 0.5 m classification threshold).
   Every iteration updates all nodes from the previous iterate (Jacobi), in one compiled
   pass over the grid.
3. **Coarse to fine.** The fixed point is found on a pyramid: each coarser level holds the
   lowest value of 2 x 2 nodes (so its membrane lies below the finer obstacle), the
   coarsest level is solved first, and every finer level starts from the coarser solution,
   needing only a few iterations (``lift`` scales with the squared spacing so every level
   models the same membrane). Empty nodes take the coarser level's cloth as their obstacle,
   so the cloth stays near the ground where there are no points at all (the corners outside
   the crop circle, shadows behind trunks), as CSF's copying of heights does.

A point is ground when ``|z - C| < class_threshold`` (CSF's rule) with C at the point's node
(:func:`forestlpr_ros.preprocessing.ground.segment_ground`). Cost for the ~200 x 200 nodes
of a 60 m submap: ~1.5 ms on a 2-core Xeon (whole-array numpy calls took ~5 ms, most of it
per-call overhead at the coarse levels). What it gives against the library is measured by
``forestlpr bench preprocess`` (``ground_error_m``) and held by test/test_ground_grid.py.
"""

from __future__ import annotations

import numba
import numpy as np

#: Jacobi iterations at the finest level, and at every coarser one (cheap: 1/4 the nodes).
FINE_ITERATIONS = 48
COARSE_ITERATIONS = 48
#: The coarsest level has at most this many nodes along its shorter side.
COARSEST_SIDE = 6
#: Iterations stop early at a level once no node moves more than this (metres).
TOLERANCE = 0.002


def lowest_raster(
    points: np.ndarray,
    x0: float,
    y0: float,
    shape: tuple[int, int],
    resolution: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Lowest z (rows, cols) float32 per node (``inf`` where empty), each point's node (N,) int32.

    ``points`` (N, >=3) float32 or float64. A point belongs to the node
    ``int((x - x0) / r + 0.5)`` (CSF's rasterisation), computed in the points' dtype and
    clipped to the grid; one compiled pass over the rows.
    """
    points = np.ascontiguousarray(points)
    if points.dtype not in (np.float32, np.float64):
        points = points.astype(np.float64)
    rows, cols = shape
    constants = np.array([x0, y0, 1.0 / resolution, 0.5], dtype=points.dtype)
    lowest, node = _lowest_per_node(points, constants, rows, cols)
    return lowest.reshape(rows, cols), node


@numba.njit(cache=True, nogil=True)
def _lowest_per_node(points, constants, rows, cols):
    x0, y0, inverse, half = constants[0], constants[1], constants[2], constants[3]
    lowest = np.full(rows * cols, np.inf, np.float32)
    node = np.empty(points.shape[0], np.int32)
    for p in range(points.shape[0]):
        col = np.int32((points[p, 0] - x0) * inverse + half)
        row = np.int32((points[p, 1] - y0) * inverse + half)
        col = min(max(col, 0), cols - 1)
        row = min(max(row, 0), rows - 1)
        index = row * cols + col
        node[p] = index
        lowest[index] = min(lowest[index], np.float32(points[p, 2]))
    return lowest, node


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels now, not on the first submap."""
    settle(np.zeros((2 * COARSEST_SIDE + 2, 2 * COARSEST_SIDE + 2), np.float32), 0.005)


def settle(lowest: np.ndarray, lift: float) -> np.ndarray:
    """The membrane C (rows, cols) float32 resting on ``lowest`` (``inf`` = empty node)."""
    pyramid = [np.asarray(lowest, dtype=np.float32)]
    while min(pyramid[-1].shape) > COARSEST_SIDE:
        pyramid.append(_min_pool(pyramid[-1]))
    coarsest = pyramid[-1]
    finite = np.isfinite(coarsest)
    if not finite.any():
        raise ValueError('settle: the raster holds no point')
    cloth = np.where(finite, coarsest, coarsest[finite].min()).astype(np.float32)
    levels = len(pyramid)
    for level in range(levels - 1, -1, -1):
        obstacle = pyramid[level]
        if level < levels - 1:
            cloth = _upsample(cloth, *obstacle.shape)
            obstacle = np.where(np.isfinite(obstacle), obstacle, cloth)
        else:
            obstacle = cloth.copy()
        iterations = FINE_ITERATIONS if level == 0 else COARSE_ITERATIONS
        cloth = _relax(np.minimum(cloth, obstacle), obstacle, lift * 4.0**level, iterations)
    return cloth


@numba.njit(cache=True, nogil=True)
def _min_pool(grid):
    """The lowest of each 2 x 2 block (``inf`` past an odd edge), (ceil(H/2), ceil(W/2))."""
    rows, cols = grid.shape
    pooled = np.full(((rows + 1) // 2, (cols + 1) // 2), np.inf, np.float32)
    for r in range(rows):
        for c in range(cols):
            pooled[r // 2, c // 2] = min(pooled[r // 2, c // 2], grid[r, c])
    return pooled


@numba.njit(cache=True, nogil=True)
def _upsample(coarse, rows, cols):
    """Each coarse node copied to its 2 x 2 finer nodes, cut to (rows, cols)."""
    fine = np.empty((rows, cols), np.float32)
    for r in range(rows):
        for c in range(cols):
            fine[r, c] = coarse[r // 2, c // 2]
    return fine


def _relax(cloth: np.ndarray, obstacle: np.ndarray, lift: float, iterations: int) -> np.ndarray:
    """Jacobi iterations of C = min(obstacle, mean4(C) + lift), stopping early once no node
    moves more than ``TOLERANCE`` over an iteration (checked every eighth).

    Beyond the edges the cloth is extended linearly, so that a plane is a fixed point right
    up to the border (a mirrored edge would be a ridge the membrane could not climb). One
    compiled pass per iteration: the coarse levels are a few dozen nodes, where whole-array
    calls would cost more in overhead than in arithmetic.
    """
    rows, cols = cloth.shape
    if rows < 2 or cols < 2:
        return cloth
    return _jacobi(
        np.ascontiguousarray(cloth, dtype=np.float32),
        np.ascontiguousarray(obstacle, dtype=np.float32),
        np.float32(lift),
        int(iterations),
        float(TOLERANCE),
    )


@numba.njit(cache=True, nogil=True)
def _jacobi(cloth, obstacle, lift, iterations, tolerance):
    """The iterations of :func:`_relax` on a (rows + 2, cols + 2) buffer pair, float32
    throughout: border = 2 edge - inside, then ((up + down) + left + right) / 4 + lift."""
    rows, cols = cloth.shape
    current = np.zeros((rows + 2, cols + 2), np.float32)
    following = np.zeros((rows + 2, cols + 2), np.float32)
    current[1:-1, 1:-1] = cloth
    for iteration in range(iterations):
        for c in range(1, cols + 1):
            current[0, c] = (current[1, c] + current[1, c]) - current[2, c]
            current[rows + 1, c] = (current[rows, c] + current[rows, c]) - current[rows - 1, c]
        for r in range(1, rows + 1):
            current[r, 0] = (current[r, 1] + current[r, 1]) - current[r, 2]
            current[r, cols + 1] = (current[r, cols] + current[r, cols]) - current[r, cols - 1]
        for r in range(1, rows + 1):
            _relax_row(
                current[r - 1], current[r + 1], current[r], obstacle[r - 1], following[r], lift
            )
        current, following = following, current
        if iteration % 8 == 7:
            moved = np.float32(0.0)
            for r in range(1, rows + 1):
                for c in range(1, cols + 1):
                    moved = max(moved, abs(current[r, c] - following[r, c]))
            if np.float64(moved) < tolerance:
                break
    return current[1:-1, 1:-1].copy()


@numba.njit(cache=True, nogil=True, inline='always')
def _relax_row(up, down, row, obstacle, out, lift):
    quarter = np.float32(0.25)
    for c in range(1, row.shape[0] - 1):
        value = (up[c] + down[c]) + row[c - 1]
        value = (value + row[c + 1]) * quarter + lift
        out[c] = min(value, obstacle[c - 1])
