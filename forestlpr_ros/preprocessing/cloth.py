"""A cloth settled on the lowest points of a grid, as array operations over all nodes at once.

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
   Every update is a handful of whole-array operations (Jacobi iterations).
3. **Coarse to fine.** The fixed point is found on a pyramid: each coarser level holds the
   lowest value of 2 x 2 nodes (so its membrane lies below the finer obstacle), the
   coarsest level is solved first, and every finer level starts from the coarser solution,
   needing only a few iterations (``lift`` scales with the squared spacing so every level
   models the same membrane). Empty nodes take the coarser level's cloth as their obstacle,
   so the cloth stays near the ground where there are no points at all (the corners outside
   the crop circle, shadows behind trunks), as CSF's copying of heights does.

A point is ground when ``|z - C| < class_threshold`` (CSF's rule) with C at the point's node
(:func:`forestlpr_ros.preprocessing.ground.segment_ground`). Cost for the 196 x 198 nodes
of a 60 m submap: ~15 ms on a 2 GHz Xeon, about half of it numpy's per-call overhead at
the coarse levels. What it gives against the library is measured by
``forestlpr bench preprocess`` (``ground_error_m``) and held by test/test_ground_grid.py.
"""

from __future__ import annotations

import numpy as np

#: Jacobi iterations at the finest level, and at every coarser one (cheap: 1/4 the nodes).
FINE_ITERATIONS = 48
COARSE_ITERATIONS = 48
#: The coarsest level has at most this many nodes along its shorter side.
COARSEST_SIDE = 6
#: Iterations stop early at a level once no node moves more than this (metres).
TOLERANCE = 0.002


def lowest_raster(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    x0: float,
    y0: float,
    shape: tuple[int, int],
    resolution: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Lowest z (rows, cols) float32 per node (``inf`` where empty), each point's node (N,) int32.

    A point belongs to the node ``int((x - x0) / r + 0.5)`` (CSF's rasterisation).
    """
    rows, cols = shape
    inverse = 1.0 / resolution
    col = _node_index(x, x0, inverse, cols)
    node = _node_index(y, y0, inverse, rows)
    node *= cols
    node += col
    lowest = np.full(rows * cols, np.inf, dtype=np.float32)
    np.minimum.at(lowest, node, z.astype(np.float32, copy=False))
    return lowest.reshape(rows, cols), node


def _node_index(values: np.ndarray, origin: float, inverse: float, count: int) -> np.ndarray:
    """``int((v - origin) * inverse + 0.5)`` clipped to [0, count), as int32.

    The same arithmetic as the expression (in the dtype of ``values``), done in place on
    one temporary; int32 (a cloth has at most MAX_CLOTH_NODES nodes) converts, clips and
    combines ~2x faster than int64 here.
    """
    scaled = np.subtract(values, origin)
    scaled *= inverse
    scaled += 0.5
    index = scaled.astype(np.int32)
    np.clip(index, 0, count - 1, out=index)
    return index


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
            cloth = _upsample(cloth, obstacle.shape)
            obstacle = np.where(np.isfinite(obstacle), obstacle, cloth)
        else:
            obstacle = cloth.copy()
        iterations = FINE_ITERATIONS if level == 0 else COARSE_ITERATIONS
        cloth = _relax(np.minimum(cloth, obstacle), obstacle, lift * 4.0**level, iterations)
    return cloth


def _min_pool(grid: np.ndarray) -> np.ndarray:
    rows, cols = grid.shape
    padded = np.full((rows + rows % 2, cols + cols % 2), np.inf, dtype=np.float32)
    padded[:rows, :cols] = grid
    return padded.reshape(padded.shape[0] // 2, 2, padded.shape[1] // 2, 2).min(axis=(1, 3))


def _upsample(coarse: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Each coarse node copied to its 2 x 2 finer nodes, cut to ``shape``."""
    fine = np.repeat(np.repeat(coarse, 2, axis=0), 2, axis=1)
    return np.ascontiguousarray(fine[: shape[0], : shape[1]])


def _relax(cloth: np.ndarray, obstacle: np.ndarray, lift: float, iterations: int) -> np.ndarray:
    """Jacobi iterations of C = min(obstacle, mean4(C) + lift).

    Beyond the edges the cloth is extended linearly, so that a plane is a fixed point right
    up to the border (a mirrored edge would be a ridge the membrane could not climb).

    The update runs on the flattened padded grid: rows 1 .. H of a (H + 2, W + 2) buffer
    are one contiguous run, and its four neighbours are the same run shifted by one row or
    one element, so every operation is on contiguous 1-D arrays (~2x faster than 2-D
    views). The two border columns inside that run get meaningless values, overwritten by
    the edge extension before they are read; two buffers take turns, so nothing is copied.
    Every node gets the same float32 operations in the same order as a 2-D formulation.
    """
    rows, cols = cloth.shape
    if rows < 2 or cols < 2:
        return cloth
    width = cols + 2
    run = rows * width
    # Zeros: the corners are never written and stay finite in the meaningless columns.
    current = np.zeros((rows + 2, width), dtype=np.float32)
    following = np.zeros_like(current)
    current[1:-1, 1:-1] = cloth
    bound = np.full((rows, width), np.inf, dtype=np.float32)
    bound[:, 1:-1] = obstacle
    bound = bound.ravel()
    lift32 = np.float32(lift)
    quarter = np.float32(0.25)
    edges = _edge_extensions(rows, cols)
    doubled = [np.empty(current[edge].shape, dtype=np.float32) for _, edge, _ in edges]
    # Every view an iteration touches, made once per direction (buffer a -> b, b -> a):
    # at the coarse levels the per-call overhead, not the arithmetic, is the cost.
    passes = []
    for source, target in ((current, following), (following, current)):
        flat = source.ravel()
        passes.append(
            (
                [
                    (source[border], source[edge], source[inside], twice)
                    for (border, edge, inside), twice in zip(edges, doubled)
                ],
                target.ravel()[width : width + run],
                flat[:run],
                flat[2 * width : 2 * width + run],
                flat[width - 1 : width - 1 + run],
                flat[width + 1 : width + 1 + run],
                target[1:-1, 1:-1],
                source[1:-1, 1:-1],
            )
        )
    result = current
    for iteration in range(iterations):
        extensions, neighbours, up, down, left, right, new, old = passes[iteration % 2]
        for border, edge, inside, twice in extensions:
            np.add(edge, edge, out=twice)  # 2 x, exactly
            np.subtract(twice, inside, out=border)
        np.add(up, down, out=neighbours)
        neighbours += left
        neighbours += right
        neighbours *= quarter
        neighbours += lift32
        np.minimum(neighbours, bound, out=neighbours)
        result = new
        if iteration % 8 == 7 and float(np.abs(new - old).max()) < TOLERANCE:
            break
    return result.copy()


def _edge_extensions(rows: int, cols: int) -> list[tuple[tuple, tuple, tuple]]:
    """(border, edge, inside) indices of a (rows + 2, cols + 2) buffer: border = 2 edge - inside.

    The first and last rows together as one strided view (rows 0 and rows + 1 from 1 and
    rows, and 2 and rows - 1) where there are at least four rows; the columns one at a time
    (a view two columns wide would make every operation's inner loop two elements long).
    """
    inner_rows = slice(1, rows + 1)
    inner_cols = slice(1, cols + 1)
    if rows >= 4:
        row_triples = [
            (slice(0, rows + 2, rows + 1), slice(1, rows + 1, rows - 1), slice(2, rows, rows - 3))
        ]
    else:
        row_triples = [(0, 1, 2), (rows + 1, rows, rows - 1)]
    extensions = [
        ((border, inner_cols), (edge, inner_cols), (inside, inner_cols))
        for border, edge, inside in row_triples
    ]
    for border, edge, inside in ((0, 1, 2), (cols + 1, cols, cols - 1)):
        extensions.append(((inner_rows, border), (inner_rows, edge), (inner_rows, inside)))
    return extensions
