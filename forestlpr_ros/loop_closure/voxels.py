"""Voxel-grid kernels of the verification geometry, compiled (numba): the per-voxel mean
that downsamples a submap, and exact bounded nearest-neighbour searches.

Verification pairs a few thousand moved points with their nearest neighbour in a query
submap of up to ``verification.max_points`` points, a dozen times per candidate (every ICP
iteration, the quality, the fitness-peak probes). Every search is bounded (1 m by default),
so the answer of a point lies in the grid cells its bound reaches: bucketing the cloud once
by cell and scanning those cells outwards from the query's own is exact, and compiled it
costs about half of scipy's KD-tree here (clouds of trunks: most answers are centimetres
away, a tenth are tens of centimetres away where the two submaps were sampled differently).

:class:`NeighbourGrid` answers as ``scipy.spatial.cKDTree.query`` does with
``distance_upper_bound``: distance ``inf`` and index ``len(points)`` where nothing lies
strictly within the bound, the k nearest in ascending order of distance (ties: lower index).
:func:`voxel_downsample` returns what its numpy formulation did, to the bit (same sums in
the same order), in about three quarters of the time (26 against 34 ms for a 150k-point
band at 0.3 m here).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from forestlpr_ros.threads import run_in_parts

#: A neighbour grid's dense cell table (4 bytes a cell) above this many cells gets coarser
#: cells (still exact).
MAX_CELLS = 4_000_000
#: A search splits over the cores in parts of at least this many queries (fewer gain less
#: than a thread's hand-over costs).
SPLIT_QUERIES = 1000


@numba.njit(cache=True, nogil=True)
def _voxel_keys(points, voxel):
    """(N,3) int64 voxel indices from 0 per axis, and the span of each axis."""
    n = points.shape[0]
    keys = np.empty((n, 3), np.int64)
    low = np.full(3, np.iinfo(np.int64).max, np.int64)
    high = np.full(3, np.iinfo(np.int64).min, np.int64)
    for i in range(n):
        for a in range(3):
            key = np.int64(math.floor(points[i, a] / voxel))
            keys[i, a] = key
            low[a] = min(low[a], key)
            high[a] = max(high[a], key)
    for i in range(n):
        for a in range(3):
            keys[i, a] -= low[a]
    return keys, high - low + 1


@numba.njit(cache=True, nogil=True)
def _voxel_means(points, keys, span):
    """Per occupied voxel, in ascending flat-key order, the mean of its points' columns.

    The voxels are found with an open-addressing hash table of 2-4x the points: megabytes,
    where a dense table over the submap's box takes tens (measured no faster).
    """
    n, columns = points.shape
    bits = 1
    while (1 << bits) < 2 * n:
        bits += 1
    size = 1 << bits
    shift = np.uint64(64 - bits)
    golden = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing: the product's high bits
    table_keys = np.full(size, -1, np.int64)
    table_slot = np.empty(size, np.int64)
    slot_of = np.empty(n, np.int64)
    first = np.empty(n, np.int64)
    occupied = 0
    for i in range(n):
        key = (keys[i, 0] * span[1] + keys[i, 1]) * span[2] + keys[i, 2]
        h = np.int64((np.uint64(key) * golden) >> shift)
        while table_keys[h] != -1 and table_keys[h] != key:
            h = (h + 1) & (size - 1)
        if table_keys[h] == -1:
            table_keys[h] = key
            table_slot[h] = occupied
            first[occupied] = key
            occupied += 1
        slot_of[i] = table_slot[h]
    order = np.argsort(first[:occupied])
    rank = np.empty(occupied, np.int64)
    for r in range(occupied):
        rank[order[r]] = r
    sums = np.zeros((occupied, columns))
    counts = np.zeros(occupied)
    for i in range(n):
        r = rank[slot_of[i]]
        counts[r] += 1.0
        for c in range(columns):
            sums[r, c] += points[i, c]
    out = np.empty((occupied, columns), np.float32)
    for r in range(occupied):
        for c in range(columns):
            out[r, c] = sums[r, c] / counts[r]
    return out


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """The mean of the points in each ``voxel``-sized cube: (N,C) float -> (M,C) float32,
    voxels in ascending order of their (x, y, z) index.

    Columns beyond the first three are averaged too (so h follows its points).
    """
    points = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
    if len(points) == 0 or voxel <= 0:
        return points.astype(np.float32)
    keys, span = _voxel_keys(points, float(voxel))
    return _voxel_means(points, keys, span)


@numba.njit(cache=True, nogil=True)
def _bucket(points, origin, cell, shape):
    """Cell start offsets (cells + 1,) and the point order sorted by cell (counting sort)."""
    n = points.shape[0]
    nx, ny, nz = shape[0], shape[1], shape[2]
    keys = np.empty(n, np.int64)
    counts = np.zeros(nx * ny * nz + 1, np.int32)
    for i in range(n):
        ix = min(max(int(math.floor((points[i, 0] - origin[0]) / cell)), 0), nx - 1)
        iy = min(max(int(math.floor((points[i, 1] - origin[1]) / cell)), 0), ny - 1)
        iz = min(max(int(math.floor((points[i, 2] - origin[2]) / cell)), 0), nz - 1)
        key = (ix * ny + iy) * nz + iz
        keys[i] = key
        counts[key + 1] += 1
    for c in range(1, counts.shape[0]):
        counts[c] += counts[c - 1]
    fill = counts[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[keys[i]]] = i
        fill[keys[i]] += 1
    ordered = np.empty((n, 3))
    for s in range(n):
        ordered[s, 0] = points[order[s], 0]
        ordered[s, 1] = points[order[s], 1]
        ordered[s, 2] = points[order[s], 2]
    return counts, order, ordered


@numba.njit(cache=True, nogil=True, inline='always')
def _scan_cell(points, starts, order, key, qx, qy, qz, bound2, k, found, distance, index, q):
    """Offer the points of one cell to query q's sorted k best; returns the new count."""
    for s in range(starts[key], starts[key + 1]):
        j = order[s]
        dx = points[s, 0] - qx
        dy = points[s, 1] - qy
        dz = points[s, 2] - qz
        d2 = dx * dx + dy * dy + dz * dz
        if d2 >= bound2:
            continue  # strictly within the bound, as cKDTree
        if found == k and (
            d2 > distance[q, k - 1] or (d2 == distance[q, k - 1] and j > index[q, k - 1])
        ):
            continue
        slot = found if found < k else k - 1
        while slot > 0 and (
            distance[q, slot - 1] > d2 or (distance[q, slot - 1] == d2 and index[q, slot - 1] > j)
        ):
            if slot < k:
                distance[q, slot] = distance[q, slot - 1]
                index[q, slot] = index[q, slot - 1]
            slot -= 1
        distance[q, slot] = d2
        index[q, slot] = j
        if found < k:
            found += 1
    return found


@numba.njit(cache=True, nogil=True, inline='always')
def _search_box(qx, qy, qz, origin, cell, shape, bound):
    """A query's position in cells (fx, fy, fz) and the cells its bound reaches, clipped to
    the grid: x0..x1, y0..y1, z0..z1 (empty where x0 > x1 etc.)."""
    fx = (qx - origin[0]) / cell
    fy = (qy - origin[1]) / cell
    fz = (qz - origin[2]) / cell
    x0 = max(int(math.floor(fx - bound / cell)), 0)
    x1 = min(int(math.floor(fx + bound / cell)), shape[0] - 1)
    y0 = max(int(math.floor(fy - bound / cell)), 0)
    y1 = min(int(math.floor(fy + bound / cell)), shape[1] - 1)
    z0 = max(int(math.floor(fz - bound / cell)), 0)
    z1 = min(int(math.floor(fz + bound / cell)), shape[2] - 1)
    return fx, fy, fz, x0, x1, y0, y1, z0, z1


@numba.njit(cache=True, nogil=True)
def _knn(points, starts, order, origin, cell, shape, queries, k, bound):
    """(M,k) distances and indices of the k nearest points within ``bound`` (see module).

    The cells around a query are visited in shells of growing Chebyshev radius (clipped to
    the bound's box); once the k-th best is nearer than anything outside the shells seen,
    the search stops: most answers lie in the query's own cell or the next ones.
    """
    m = queries.shape[0]
    n = points.shape[0]
    ny, nz = shape[1], shape[2]
    distance = np.full((m, k), np.inf)
    index = np.full((m, k), n, np.int64)
    bound2 = bound * bound
    for q in range(m):
        qx, qy, qz = queries[q, 0], queries[q, 1], queries[q, 2]
        if not (math.isfinite(qx) and math.isfinite(qy) and math.isfinite(qz)):
            continue
        fx, fy, fz, x0, x1, y0, y1, z0, z1 = _search_box(qx, qy, qz, origin, cell, shape, bound)
        if x0 > x1 or y0 > y1 or z0 > z1:
            continue
        cx, cy, cz = int(math.floor(fx)), int(math.floor(fy)), int(math.floor(fz))
        # distance from the query to the faces of its own cell: shells beyond radius r are
        # at least r * cell + gap away (outside the grid the gap is 0, still a lower bound)
        gap = min(fx - cx, cx + 1 - fx, fy - cy, cy + 1 - fy, fz - cz, cz + 1 - fz) * cell
        gap = max(gap, 0.0)
        reach = max(cx - x0, x1 - cx, cy - y0, y1 - cy, cz - z0, z1 - cz)
        found = 0
        for r in range(reach + 1):
            for ix in range(max(cx - r, x0), min(cx + r, x1) + 1):
                edge_x = abs(ix - cx) == r
                for iy in range(max(cy - r, y0), min(cy + r, y1) + 1):
                    base = (ix * ny + iy) * nz
                    if edge_x or abs(iy - cy) == r:  # a face of the shell: all its z
                        first, last, step = max(cz - r, z0), min(cz + r, z1), 1
                    else:  # inside the shell in x and y: only its two z ends (r > 0)
                        first, last, step = cz - r, cz + r, 2 * r
                    for iz in range(first, last + 1, step):
                        if z0 <= iz <= z1:
                            found = _scan_cell(
                                points, starts, order, base + iz, qx, qy, qz,
                                bound2, k, found, distance, index, q,
                            )  # fmt: skip
            if found == k:
                reach_out = r * cell + gap
                if distance[q, k - 1] <= reach_out * reach_out:
                    break
        for r in range(found):
            distance[q, r] = math.sqrt(distance[q, r])
    return distance, index


@numba.njit(cache=True, nogil=True)
def _any_within(points, starts, origin, cell, shape, queries, bound, distance):
    """(M,) bool: whether some point lies strictly within ``bound`` of each query and at
    most ``distance`` from it (the test :meth:`NeighbourGrid.query` answers with the
    nearest's distance), stopping at the first such point (shells as :func:`_knn`)."""
    m = queries.shape[0]
    ny, nz = shape[1], shape[2]
    hit = np.zeros(m, np.bool_)
    bound2 = bound * bound
    for q in range(m):
        qx, qy, qz = queries[q, 0], queries[q, 1], queries[q, 2]
        if not (math.isfinite(qx) and math.isfinite(qy) and math.isfinite(qz)):
            continue
        fx, fy, fz, x0, x1, y0, y1, z0, z1 = _search_box(qx, qy, qz, origin, cell, shape, bound)
        if x0 > x1 or y0 > y1 or z0 > z1:
            continue
        cx, cy, cz = int(math.floor(fx)), int(math.floor(fy)), int(math.floor(fz))
        reach = max(cx - x0, x1 - cx, cy - y0, y1 - cy, cz - z0, z1 - cz)
        found = False
        for r in range(reach + 1):
            for ix in range(max(cx - r, x0), min(cx + r, x1) + 1):
                edge_x = abs(ix - cx) == r
                for iy in range(max(cy - r, y0), min(cy + r, y1) + 1):
                    base = (ix * ny + iy) * nz
                    if edge_x or abs(iy - cy) == r:
                        first, last, step = max(cz - r, z0), min(cz + r, z1), 1
                    else:
                        first, last, step = cz - r, cz + r, 2 * r
                    for iz in range(first, last + 1, step):
                        if not z0 <= iz <= z1:
                            continue
                        key = base + iz
                        for s in range(starts[key], starts[key + 1]):
                            dx = points[s, 0] - qx
                            dy = points[s, 1] - qy
                            dz = points[s, 2] - qz
                            d2 = dx * dx + dy * dy + dz * dz
                            if d2 < bound2 and math.sqrt(d2) <= distance:
                                found = True
                                break
                        if found:
                            break
                    if found:
                        break
                if found:
                    break
            if found:
                break
        hit[q] = found
    return hit


@numba.njit(cache=True, nogil=True)
def least_variance_directions(points, nearest, valid):
    """(U,3) unit direction of least variance of each neighbourhood: the rows
    ``points[nearest[u]]`` where ``valid[u]`` (a surface normal, up to sign).

    The smallest eigenvalue of the 3x3 scatter in closed form (the trigonometric solution
    of its characteristic cubic), its eigenvector as the longest cross product of two rows
    of scatter - lambda I: 0.6 ms for 2,000 neighbourhoods of 12 against 6.2 ms for numpy's
    ``einsum`` and batched ``eigh`` (AMD EPYC).
    A neighbourhood with no spread in two directions has no unique normal: z then.
    """
    count = nearest.shape[0]
    out = np.zeros((count, 3))
    for u in range(count):
        n = 0
        mean = np.zeros(3)
        for j in range(nearest.shape[1]):
            if valid[u, j]:
                for a in range(3):
                    mean[a] += points[nearest[u, j], a]
                n += 1
        if n == 0:
            out[u, 2] = 1.0
            continue
        mean /= n
        c = np.zeros((3, 3))
        for j in range(nearest.shape[1]):
            if valid[u, j]:
                d0 = points[nearest[u, j], 0] - mean[0]
                d1 = points[nearest[u, j], 1] - mean[1]
                d2 = points[nearest[u, j], 2] - mean[2]
                c[0, 0] += d0 * d0
                c[0, 1] += d0 * d1
                c[0, 2] += d0 * d2
                c[1, 1] += d1 * d1
                c[1, 2] += d1 * d2
                c[2, 2] += d2 * d2
        c[1, 0], c[2, 0], c[2, 1] = c[0, 1], c[0, 2], c[1, 2]
        q = (c[0, 0] + c[1, 1] + c[2, 2]) / 3.0
        off = c[0, 1] ** 2 + c[0, 2] ** 2 + c[1, 2] ** 2
        p = math.sqrt(((c[0, 0] - q) ** 2 + (c[1, 1] - q) ** 2 + (c[2, 2] - q) ** 2 + 2 * off) / 6)
        if p <= 1e-12 * max(q, 1e-300):
            out[u, 2] = 1.0  # isotropic or a single point: no preferred direction
            continue
        b = (c - q * np.eye(3)) / p
        det = (
            b[0, 0] * (b[1, 1] * b[2, 2] - b[1, 2] * b[2, 1])
            - b[0, 1] * (b[1, 0] * b[2, 2] - b[1, 2] * b[2, 0])
            + b[0, 2] * (b[1, 0] * b[2, 1] - b[1, 1] * b[2, 0])
        )
        phi = math.acos(min(1.0, max(-1.0, det / 2.0))) / 3.0
        smallest = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
        m = c - smallest * np.eye(3)
        best = 0.0
        for i, j in ((0, 1), (0, 2), (1, 2)):
            x = m[i, 1] * m[j, 2] - m[i, 2] * m[j, 1]
            y = m[i, 2] * m[j, 0] - m[i, 0] * m[j, 2]
            z = m[i, 0] * m[j, 1] - m[i, 1] * m[j, 0]
            norm = x * x + y * y + z * z
            if norm > best:
                best = norm
                out[u, 0], out[u, 1], out[u, 2] = x, y, z
        if best <= 0.0:
            out[u, 2] = 1.0
        else:
            out[u] /= math.sqrt(best)
    return out


class NeighbourGrid:
    """Exact bounded nearest-neighbour searches over (N,3) points (see the module docstring).

    ``cell``: the bucket size in metres; searches cost least with ``cell`` near their bound.
    """

    def __init__(self, points: np.ndarray, cell: float = 1.0):
        points = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        if not np.isfinite(points).all():
            raise ValueError('NeighbourGrid: points must be finite')
        if not cell > 0:
            raise ValueError(f'NeighbourGrid: cell must be > 0, got {cell}')
        # Only the cell-ordered copy is kept (a cached query geometry holds one grid).
        low = points.min(axis=0) if len(points) else np.zeros(3)
        extent = (points.max(axis=0) - low) if len(points) else np.zeros(3)
        volume = float(np.prod(extent / cell + 1.0))
        if volume > MAX_CELLS:
            cell *= (volume / MAX_CELLS) ** (1.0 / 3.0) * 1.01
        self.cell = float(cell)
        self.origin = low.astype(np.float64)
        self.shape = (np.floor(extent / self.cell).astype(np.int64) + 1).astype(np.int64)
        # the points sorted by cell (what a search scans, contiguous), their original indices
        self._starts, self._order, self._ordered = _bucket(
            points, self.origin, self.cell, self.shape
        )

    def query(
        self, queries: np.ndarray, k: int = 1, distance_upper_bound: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Distances and indices of the ``k`` nearest points within the bound, as cKDTree:
        (M,) each for k = 1, (M,k) otherwise."""
        if not (0 < distance_upper_bound < np.inf):
            raise ValueError('NeighbourGrid.query: distance_upper_bound must be finite, > 0')
        queries = np.ascontiguousarray(np.asarray(queries, dtype=np.float64).reshape(-1, 3))

        def search(start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
            return _knn(
                self._ordered,
                self._starts,
                self._order,
                self.origin,
                self.cell,
                self.shape,
                queries[start:stop],
                int(k),
                float(distance_upper_bound),
            )

        found = run_in_parts(search, len(queries), len(queries) // SPLIT_QUERIES)
        distance = np.concatenate([part[0] for part in found])
        index = np.concatenate([part[1] for part in found])
        if k == 1:
            return distance[:, 0], index[:, 0]
        return distance, index

    def any_within(
        self, queries: np.ndarray, distance: float, distance_upper_bound: float
    ) -> np.ndarray:
        """(M,) bool: ``query(queries, 1, distance_upper_bound)[0] <= distance``, answered
        without finding the nearest (the search of a query stops at its first such
        point: 2-3x faster where most queries have one)."""
        if not (0 < distance_upper_bound < np.inf):
            raise ValueError('NeighbourGrid.any_within: distance_upper_bound must be finite, > 0')
        queries = np.ascontiguousarray(np.asarray(queries, dtype=np.float64).reshape(-1, 3))

        def search(start: int, stop: int) -> np.ndarray:
            return _any_within(
                self._ordered,
                self._starts,
                self.origin,
                self.cell,
                self.shape,
                queries[start:stop],
                float(distance_upper_bound),
                float(distance),
            )

        parts = run_in_parts(search, len(queries), len(queries) // SPLIT_QUERIES)
        return np.concatenate(parts) if parts else np.zeros(0, dtype=bool)


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel now, on tiny inputs: a node does
    this while starting, so its first submap does not pay seconds of compilation."""
    grid = NeighbourGrid(np.zeros((2, 3)), 0.5)
    grid.query(np.zeros((1, 3)), k=1, distance_upper_bound=1.0)
    grid.any_within(np.zeros((1, 3)), 0.5, 1.0)
    voxel_downsample(np.zeros((2, 4)), 0.3)
    least_variance_directions(np.eye(3), np.zeros((1, 3), np.int64), np.ones((1, 3), np.bool_))
