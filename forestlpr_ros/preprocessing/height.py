"""Height-offset removal: h(p) = z_p - inverse-square-weighted elevation of the ground nearby.

Paper Sec. 3.1: for a non-ground point p, the neighbour ground points are those with an xy
distance d(p, p_g) < R; when there are none, R grows by dR until some are found or R reaches
R_max (the point is dropped when even R_max finds none); then

    h(p) = z_p - sum_g d^-2 z_g / sum_g d^-2          (R = 3 m, dR = 1 m, R_max = 10 m).

Two methods, both returning ``(h, valid)`` with h (M,) float64 metres and valid (M,) bool:

- ``'exact'``: the formula above for every point, with a KD-tree over the ground's xy. A
  ground point straight below p (d = 0) would get an infinite weight; distances are clamped
  to ``MIN_DISTANCE`` (1 mm), which gives such a point a weight of 1e6 m^-2, i.e. h is then
  the height above it to within a micrometre-scale share of the others, the formula's limit.
- ``'terrain'`` (default, fast): the same formula (same radius growth and d = 0 guard)
  evaluated once at the centres of a ``terrain_cell`` grid, only the centres some point
  needs, then interpolated bilinearly between the four centres around each point. For
  speed the ground points are first merged into bins of terrain_cell / 2 (0.25 m): a bin
  counts as its points at the bin's centre with their mean height, so the sums over the
  disc d < R are two FFT correlations with one fixed kernel. Centres without ground within
  R_max are left out of the interpolation (the others' weights renormalised); a point none
  of whose four centres has ground is dropped. Against ``'exact'``, on the 1-6 m band of a
  forest-like cloud: median error ~4 cm, 95th percentile ~14 cm (the exact formula spikes
  towards single ground points right below a point, which a 0.5 m grid smooths out; the
  binning itself adds ~0 to that); test/test_preprocessing.py holds the bounds. Cost for
  300k points: ~6 ms for the grid (:func:`terrain_grid`) and ~2.5 ms for the per-point
  pass that also selects the band (:func:`band_rows`), instead of minutes (the exact
  formula touches ~10^3 ground points per point near the sensor).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numba
import numpy as np

from forestlpr_ros.config import HeightConfig

#: Distances below this (metres) are clamped in the inverse-square weights (the d = 0 guard).
MIN_DISTANCE = 1e-3
#: The terrain method merges ground points into bins of terrain_cell / this (_fine_ground_grid).
GROUND_BINS_PER_CELL = 2  # even: a terrain centre sits on a bin corner
#: Upper bound on (query, ground) pairs held in memory at once by the exact formula.
_MAX_PAIRS = 2_000_000


def _search_radius(nearest: np.ndarray, config: HeightConfig) -> np.ndarray:
    """Radius (M,) each query needs: R + k dR for the smallest k with nearest < radius.

    NaN where even R_max finds no ground (nearest >= R_max, or no ground at all).
    """
    steps = np.where(
        nearest < config.radius,
        0.0,
        np.floor((nearest - config.radius) / config.radius_step) + 1.0,
    )
    radius = config.radius + steps * config.radius_step
    return np.where(radius <= config.radius_max + 1e-9, radius, np.nan)


def ground_elevation(
    query_xy: np.ndarray,
    ground: np.ndarray,
    config: HeightConfig,
    multiplicity: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's inverse-square-weighted ground elevation at ``query_xy`` (M,2), metres.

    ``ground`` (G,3) ground points, each counted ``multiplicity`` (G,) times (default once).
    Returns (elevation (M,) float64, valid (M,) bool); elevation is NaN where ``valid`` is
    False (no ground within R_max).
    """
    from scipy.spatial import cKDTree

    query_xy = np.asarray(query_xy, dtype=np.float64).reshape(-1, 2)
    ground = np.asarray(ground, dtype=np.float64).reshape(-1, 3)
    elevation = np.full(len(query_xy), np.nan)
    if len(query_xy) == 0 or len(ground) == 0:
        return elevation, np.zeros(len(query_xy), dtype=bool)
    tree = cKDTree(ground[:, :2])
    nearest, _ = tree.query(query_xy, k=1, distance_upper_bound=config.radius_max + 1e-6)
    radius = _search_radius(nearest, config)
    for value in np.unique(radius[np.isfinite(radius)]):
        members = np.flatnonzero(radius == value)
        counts = tree.query_ball_point(query_xy[members], r=value, return_length=True)
        # Chunks of queries whose neighbour lists together stay below _MAX_PAIRS.
        limits = np.arange(1, counts.sum() // _MAX_PAIRS + 1) * _MAX_PAIRS
        cuts = np.unique(np.searchsorted(np.cumsum(counts), limits))
        for chunk in np.split(members, cuts):
            if len(chunk) == 0:
                continue
            elevation[chunk] = _weighted_elevation(
                query_xy[chunk], tree, ground[:, 2], value, multiplicity
            )
    valid = np.isfinite(elevation)
    return elevation, valid


def _weighted_elevation(
    query_xy: np.ndarray,
    tree,
    ground_z: np.ndarray,
    radius: float,
    multiplicity: np.ndarray | None,
) -> np.ndarray:
    from scipy.spatial import cKDTree

    pairs = cKDTree(query_xy).sparse_distance_matrix(tree, radius, output_type='ndarray')
    inside = pairs['v'] < radius  # the paper's neighbourhood is open: d < R
    query = pairs['i'][inside]
    neighbour = pairs['j'][inside]
    weight = 1.0 / np.maximum(pairs['v'][inside], MIN_DISTANCE) ** 2
    if multiplicity is not None:
        weight *= multiplicity[neighbour]
    numerator = np.bincount(query, weight * ground_z[neighbour], len(query_xy))
    denominator = np.bincount(query, weight, len(query_xy))
    with np.errstate(invalid='ignore', divide='ignore'):
        return numerator / denominator  # NaN where a boundary case left no pair


def heights_exact(
    points: np.ndarray, ground: np.ndarray, config: HeightConfig
) -> tuple[np.ndarray, np.ndarray]:
    """h (M,) float64 and valid (M,) bool for ``points`` (M,3) by the exact formula."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    elevation, valid = ground_elevation(points[:, :2], ground, config)
    return points[:, 2] - elevation, valid


@dataclass(frozen=True)
class TerrainGrid:
    """The terrain method's elevations at the grid centres some point needs.

    Centre (i, j) sits at ((i + 0.5) cell, (j + 0.5) cell); ``elevation`` is the flat
    float32 grid (0 where invalid) with (i0, j0) its first centre and ``cols`` per row;
    ``weight`` 1.0 where a centre has ground, 0.0 where not; ``full`` True for cells all
    four of whose centres have ground (only those need no renormalisation).
    """

    elevation: np.ndarray
    weight: np.ndarray
    full: np.ndarray
    origin: tuple[int, int]
    cols: int
    scale: np.float32


def terrain_grid(
    points: np.ndarray,
    ground: np.ndarray,
    config: HeightConfig,
    skip: np.ndarray | None = None,
) -> TerrainGrid | None:
    """The grid for ``points`` (N, >=3), leaving out the rows where ``skip`` (N,) is True
    (the ground itself); None when no point is left or there is no ground."""
    points = _point_rows(points)
    skip = _skip_rows(skip, len(points))
    ground = np.asarray(ground, dtype=np.float64).reshape(-1, 3)
    cell = config.terrain_cell
    scale = np.float32(1.0 / cell)
    count, low_i, low_j, high_i, high_j = _cell_bounds(points, skip, scale)
    if count == 0 or len(ground) == 0:
        return None
    reach = int(np.ceil(config.radius / cell)) + 1
    gi = np.floor(ground[:, 0] / cell - 0.5).astype(np.int64)
    gj = np.floor(ground[:, 1] / cell - 0.5).astype(np.int64)
    i0 = min(int(low_i), int(gi.min()) - reach)
    j0 = min(int(low_j), int(gj.min()) - reach)
    shape = (
        max(int(high_j) + 2, int(gj.max()) + reach + 1) - j0,
        max(int(high_i) + 2, int(gi.max()) + reach + 1) - i0,
    )
    cols = shape[1]
    # Centres some point's stencil (its cell's lower-left centre and the three beyond) uses.
    needed = np.zeros(shape, dtype=bool)
    _mark_cells(points, skip, scale, i0, j0, cols, needed.ravel())
    needed[:, 1:] |= needed[:, :-1]
    needed[1:, :] |= needed[:-1, :]
    elevation, valid = _grid_elevation(ground, (i0, j0), shape, needed, config)
    full = np.zeros(shape, dtype=bool)
    full[:-1, :-1] = (
        (valid[:-1, :-1] > 0) & (valid[1:, :-1] > 0) & (valid[:-1, 1:] > 0) & (valid[1:, 1:] > 0)
    )
    return TerrainGrid(
        elevation=elevation.astype(np.float32).ravel(),
        weight=valid.astype(np.float32).ravel(),
        full=full.ravel(),
        origin=(i0, j0),
        cols=cols,
        scale=scale,
    )


def heights_terrain(
    points: np.ndarray, ground: np.ndarray, config: HeightConfig
) -> tuple[np.ndarray, np.ndarray]:
    """h (M,) float32 and valid (M,) bool for ``points`` (M,3) via the terrain grid.

    The per-point work (cell index, bilinear weights, interpolation) is float32: positions
    to ~4 um at 30 m, far below the grid's own approximation error.
    """
    points = _point_rows(points)
    grid = terrain_grid(points, ground, config)
    if grid is None:
        return np.full(len(points), np.nan, dtype=np.float32), np.zeros(len(points), dtype=bool)
    return _heights(points, grid.elevation, grid.weight, grid.full, *grid.origin, grid.cols,
                    grid.scale)  # fmt: skip


def band_rows(
    points: np.ndarray,
    skip: np.ndarray,
    grid: TerrainGrid,
    h_min: float,
    h_max: float,
) -> tuple[np.ndarray, np.ndarray, int, float]:
    """The rows of ``points`` (N, >=3) not in ``skip`` whose terrain height h lies in
    (h_min, h_max), in order, with z replaced by h, their raw z, the number of those rows
    that had a valid h and the largest such h (NaN if none): :func:`heights_terrain` and the
    band's selection in one pass, without copying the non-ground rows first."""
    points = _point_rows(points)
    skip = _skip_rows(skip, len(points))
    if not len(skip):
        skip = np.zeros(len(points), dtype=bool)
    out, raw_z, valid, highest = _band(
        points, skip, grid.elevation, grid.weight, grid.full,
        *grid.origin, grid.cols, grid.scale, np.float32(h_min), np.float32(h_max),
    )  # fmt: skip
    return out, raw_z, int(valid), float(highest)


def _point_rows(points: np.ndarray) -> np.ndarray:
    points = np.ascontiguousarray(points)
    points = points.reshape(-1, points.shape[-1] if points.ndim == 2 else 3)
    if points.dtype not in (np.float32, np.float64):
        points = points.astype(np.float64)
    return points


def _skip_rows(skip: np.ndarray | None, count: int) -> np.ndarray:
    """The skip mask as the kernels take it: an empty array for none."""
    if skip is None:
        return np.zeros(0, dtype=bool)
    skip = np.ascontiguousarray(skip, dtype=bool)
    if skip.shape != (count,):
        raise ValueError(f'skip mask of shape {skip.shape!r} for {count} points')
    return skip


@numba.njit(cache=True, nogil=True, inline='always')
def _cell_of(x, y, scale):
    """A point's terrain cell (i, j) (the centre at its lower left) and its place in it
    (tx, ty) in [0, 1), float32: positions to ~4 um at 30 m."""
    half = np.float32(0.5)
    u = np.float32(x) * scale - half
    v = np.float32(y) * scale - half
    fu = np.floor(u)
    fv = np.floor(v)
    return np.int64(fu), np.int64(fv), u - fu, v - fv


@numba.njit(cache=True, nogil=True)
def _cell_bounds(points, skip, scale):
    """(rows counted, lowest i, lowest j, highest i, highest j) of the points' cells: the
    cells of the extreme x and y (a cell index never decreases as x or y grows)."""
    x_low = y_low = np.inf
    x_high = y_high = -np.inf
    count = 0
    for p in range(points.shape[0]):
        if skip.shape[0] and skip[p]:
            continue
        x_low, x_high = min(x_low, points[p, 0]), max(x_high, points[p, 0])
        y_low, y_high = min(y_low, points[p, 1]), max(y_high, points[p, 1])
        count += 1
    if count == 0:
        return 0, 0, 0, 0, 0
    low_i, low_j, _, _ = _cell_of(x_low, y_low, scale)
    high_i, high_j, _, _ = _cell_of(x_high, y_high, scale)
    return count, low_i, low_j, high_i, high_j


@numba.njit(cache=True, nogil=True)
def _mark_cells(points, skip, scale, i0, j0, cols, needed):
    for p in range(points.shape[0]):
        if skip.shape[0] and skip[p]:
            continue
        i, j, _, _ = _cell_of(points[p, 0], points[p, 1], scale)
        needed[(j - j0) * cols + (i - i0)] = True


@numba.njit(cache=True, nogil=True, inline='always')
def _interpolate(grid, f, cols, tx, ty):
    """Bilinear interpolation of a flat grid in cell ``f`` (its lower-left centre) at
    (tx, ty): along x on both rows, then along y."""
    bottom = (grid[f + 1] - grid[f]) * tx + grid[f]
    top = (grid[f + cols + 1] - grid[f + cols]) * tx + grid[f + cols]
    return (top - bottom) * ty + bottom


@numba.njit(cache=True, nogil=True, inline='always')
def _height_of(x, y, z, elevation, weight, full, i0, j0, cols, scale):
    """(h float32, valid) of one point: z minus the interpolated elevation; where a stencil
    has centres without ground, the elevation renormalised over those that have it. (The
    coordinates as scalars: a row view per point costs ~5x the arithmetic.)"""
    i, j, tx, ty = _cell_of(x, y, scale)
    f = (j - j0) * cols + (i - i0)
    value = _interpolate(elevation, f, cols, tx, ty)
    if full[f]:
        return np.float32(z) - value, True
    denominator = _interpolate(weight, f, cols, tx, ty)
    if denominator > np.float32(1e-6):
        return np.float32(z - value / denominator), True
    return np.float32(np.nan), False


@numba.njit(cache=True, nogil=True)
def _heights(points, elevation, weight, full, i0, j0, cols, scale):
    h = np.empty(points.shape[0], np.float32)
    valid = np.empty(points.shape[0], np.bool_)
    for p in range(points.shape[0]):
        h[p], valid[p] = _height_of(
            points[p, 0], points[p, 1], points[p, 2], elevation, weight, full, i0, j0, cols, scale
        )
    return h, valid


@numba.njit(cache=True, nogil=True)
def _band(points, skip, elevation, weight, full, i0, j0, cols, scale, h_min, h_max):
    """The selection without branches on the data (a mispredicted branch per point cost
    more than the arithmetic): every row is written at the next free place, which only
    advances for a band row."""
    n = points.shape[0]
    out = np.empty((n + 1, 3), points.dtype)
    raw_z = np.empty(n + 1, points.dtype)
    kept = 0
    valid = 0
    highest = np.float32(-np.inf)
    for p in range(n):
        x, y, z = points[p, 0], points[p, 1], points[p, 2]
        h, ok = _height_of(x, y, z, elevation, weight, full, i0, j0, cols, scale)
        ok = ok & ~skip[p]
        valid += ok
        highest = max(highest, h if ok else np.float32(-np.inf))
        out[kept, 0] = x
        out[kept, 1] = y
        out[kept, 2] = h
        raw_z[kept] = z
        kept += ok & (h > h_min) & (h < h_max)
    if valid == 0:
        highest = np.float32(np.nan)
    return out[:kept], raw_z[:kept], valid, highest


def warm_up() -> None:
    """Compile (or load from numba's cache) the per-point kernels, float32 and float64."""
    config = HeightConfig()
    for dtype in (np.float32, np.float64):
        points = np.array([[0.0, 0.0, 2.0], [1.0, 1.0, 0.0]], dtype)
        skip = np.array([False, True])
        heights_terrain(points[:1], points[1:], config)
        band_rows(points, skip, terrain_grid(points, points[1:], config, skip), 1.0, 6.0)


def _grid_elevation(
    ground: np.ndarray,
    origin: tuple[int, int],
    shape: tuple[int, int],
    needed: np.ndarray,
    config: HeightConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """The inverse-square formula at the ``needed`` centres of the terrain grid.

    Returns (elevation (H,W) float64, 0 where invalid; valid (H,W) float64 0/1). The ground
    points are merged into bins of terrain_cell / ``GROUND_BINS_PER_CELL`` (count and summed
    z at the bin's centre, see :func:`_fine_ground_grid`); on that regular grid the sums
    ``sum_g w(d) z_g`` and ``sum_g w(d)`` over the open disc d < R are one correlation each
    with a fixed kernel, done by FFT for all centres at once (a few ms instead of ~110
    bincount passes). The few centres with no bin within R go through
    :func:`_far_elevation` (radius growth) with the bins as weighted ground points.
    """
    cell = config.terrain_cell
    per_cell = GROUND_BINS_PER_CELL
    step = cell / per_cell
    rows, cols = shape
    mass, z_sum = _fine_ground_grid(ground, origin, shape, step)
    # Terrain centre (i, j) sits on the corner between fine bins per_cell * i + per_cell / 2
    # - 1 and + per_cell / 2; a fine bin t bins past that corner lies (t + 1/2) step away.
    half = int(np.ceil(config.radius / step)) + 1
    numerator, denominator = _disc_sums(z_sum, mass, half, step, config.radius)[:, :rows, :cols]
    # FFT round-off is ~1e-12 of the largest sum; the smallest real weight is 1 / R^2.
    near = needed & (denominator > 1e-3 / config.radius**2)
    elevation = np.zeros(shape)
    valid = np.zeros(shape)
    elevation[near] = numerator[near] / denominator[near]
    valid[near] = 1.0
    far = needed & ~near
    if far.any():
        node_j, node_i = np.nonzero(far)
        far_elevation, far_valid = _far_elevation(mass, z_sum, node_j, node_i, config)
        elevation[node_j, node_i] = np.where(far_valid, far_elevation, 0.0)
        valid[node_j, node_i] = far_valid
    return elevation, valid


def _disc_sums(
    z_sum: np.ndarray, mass: np.ndarray, half: int, step: float, radius: float
) -> np.ndarray:
    """The disc correlations at the terrain centres: (2, >= H, >= W) float64.

    [0] = sum over fine bins b with d < radius of z_sum[b] / d^2, [1] the same of mass[b],
    at terrain centre (i, j), which sits on the fine-bin corner (per_cell i + per_cell / 2,
    per_cell j + per_cell / 2); a bin t bins past that corner lies (t + 1/2) step away.
    Only every per_cell-th correlation value is wanted (per_cell = 2), so the product of
    spectra is folded to the spectrum of those samples before the inverse transform (a
    quarter of its work), and the transform is circular: its size only has to keep the
    wrapped-around reads of each wanted centre off the occupied bins, not to hold the
    whole linear correlation.
    """
    from scipy import fft

    per_cell = GROUND_BINS_PER_CELL
    if per_cell != 2:
        raise NotImplementedError('the spectrum fold below keeps every second sample')
    shift = per_cell // 2
    size = []
    for axis, count in enumerate(mass.shape):
        occupied = np.flatnonzero(mass.any(axis=1 - axis))
        centres = count // per_cell
        # Centre a reads bins per_cell a + shift + [-half, half); reads beyond the end
        # wrap to the start and must land below the first occupied bin, and vice versa.
        needed = max(
            count,
            int(occupied[-1]) - shift + half + 1,
            per_cell * (centres - 1) + shift + half - int(occupied[0]),
        )
        size.append(per_cell * fft.next_fast_len(-(-needed // per_cell), real=True))
    size = tuple(size)
    grids = np.zeros((2, *size))
    grids[0, : mass.shape[0], : mass.shape[1]] = z_sum
    grids[1, : mass.shape[0], : mass.shape[1]] = mass
    product = fft.rfft2(grids, workers=1)
    product *= _kernel_spectrum(size, half, step, radius, shift)
    # Keep the samples 0, 2, 4, ... of each axis: fold the spectrum in two. Column k of the
    # result adds column cols_half + k, which only the Hermitian symmetry of a real signal
    # stores: conj of row -k0 (mod rows_half), column cols_half - k.
    rows_half, cols_half = size[0] // 2, size[1] // 2
    folded = product[:, :rows_half] + product[:, rows_half:]
    kept = cols_half // 2 + 1
    mirror = np.conj(folded[:, :, cols_half : cols_half - kept : -1])
    result = folded[:, :, :kept].copy()
    result[:, 0] += mirror[:, 0]
    result[:, 1:] += mirror[:, :0:-1]
    result *= 0.25
    return fft.irfft2(result, (rows_half, cols_half), workers=1)


@functools.lru_cache(maxsize=8)
def _kernel_spectrum(
    size: tuple[int, int], half: int, step: float, radius: float, shift: int
) -> np.ndarray:
    """rfft2 of the disc kernel ``1 / d^2`` (d < radius), laid out for :func:`_disc_sums`.

    Circular convolution with it gives at sample p the correlation at fine position
    p + shift: offset t of the kernel (the bin t past the corner) sits at index
    (-t - shift) mod size. Cached: it depends on the configuration and the transform size
    only, and successive submaps of one sensor mostly share the size.
    """
    from scipy import fft

    offset = (np.arange(-half, half) + 0.5) * step
    d2 = offset[:, None] ** 2 + offset[None, :] ** 2
    kernel = np.where(d2 < radius**2, 1.0 / np.maximum(d2, MIN_DISTANCE**2), 0.0)
    placed = np.zeros(size)
    where = [(-np.arange(-half, half) - shift) % n for n in size]
    placed[np.ix_(*where)] = kernel
    spectrum = fft.rfft2(placed)
    spectrum.flags.writeable = False
    return spectrum


def _far_elevation(
    mass: np.ndarray,
    z_sum: np.ndarray,
    node_j: np.ndarray,
    node_i: np.ndarray,
    config: HeightConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """The formula with radius growth at terrain centres that have no ground bin within R.

    The same sums as :func:`ground_elevation` with each occupied bin as a ground point of
    multiplicity ``mass`` at its centre, but read from the bin grid through fixed offsets
    instead of KD-tree pair lists (~2 ms instead of ~15 ms for the few hundred such centres
    of a submap). A centre takes the smallest radius R + k dR <= R_max that holds some bin
    (d < radius, the formula's open disc). Since nothing lies within the previous radius,
    each step only reads the ring between the two: the disc's sums are the ring's.
    Returns (elevation (P,) float64, NaN where invalid; valid (P,) bool).
    """
    per_cell = GROUND_BINS_PER_CELL
    step = config.terrain_cell / per_cell
    reach = int(np.ceil(config.radius_max / step)) + 1
    padded_mass, padded_z = np.zeros((2, mass.shape[0] + 2 * reach, mass.shape[1] + 2 * reach))
    padded_mass[reach:-reach, reach:-reach] = mass
    padded_z[reach:-reach, reach:-reach] = z_sum
    padded_cols = padded_mass.shape[1]
    # Fine-bin corner of each centre (the bin at offset t lies (t + 1/2) step away).
    corner = (node_j * per_cell + per_cell // 2 + reach) * padded_cols + (
        node_i * per_cell + per_cell // 2 + reach
    )
    t = np.arange(-reach, reach)
    d = np.sqrt(((t[:, None] + 0.5) * step) ** 2 + ((t[None, :] + 0.5) * step) ** 2).ravel()
    offsets = (t[:, None] * padded_cols + t[None, :]).ravel()
    elevation = np.full(len(corner), np.nan)
    pending = np.arange(len(corner))
    inner = config.radius
    steps = 1
    while len(pending):
        radius = config.radius + steps * config.radius_step
        if radius > config.radius_max + 1e-9:
            break
        steps += 1
        ring = np.flatnonzero((d >= inner) & (d < radius))
        inner = radius
        weight = 1.0 / np.maximum(d[ring], MIN_DISTANCE) ** 2
        cells = corner[pending, None] + offsets[ring]
        denominator = padded_mass.take(cells) @ weight
        found = denominator > 0
        numerator = padded_z.take(cells[found]) @ weight
        elevation[pending[found]] = numerator / denominator[found]
        pending = pending[~found]
    return elevation, np.isfinite(elevation)


def _fine_ground_grid(
    ground: np.ndarray, origin: tuple[int, int], shape: tuple[int, int], step: float
) -> tuple[np.ndarray, np.ndarray]:
    """Ground points per fine bin of ``step`` m: (count, summed z), each (H*k, W*k) float64.

    Fine bin (r, c) spans [(c0 + c) step, (c0 + c + 1) step) in x (rows in y), with
    c0 = k * i0 the terrain grid's origin in fine bins (k = ``GROUND_BINS_PER_CELL``). In the
    inverse-square sums a bin stands for its points at its centre with their mean height:
    the positions move by at most step / sqrt(2) (9 cm at 0.5 m cells).
    """
    per_cell = GROUND_BINS_PER_CELL
    i0, j0 = origin
    rows, cols = shape[0] * per_cell, shape[1] * per_cell
    fine_i = np.floor(ground[:, 0] / step).astype(np.int64) - i0 * per_cell
    fine_j = np.floor(ground[:, 1] / step).astype(np.int64) - j0 * per_cell
    flat = np.clip(fine_j, 0, rows - 1) * cols + np.clip(fine_i, 0, cols - 1)
    mass = np.bincount(flat, minlength=rows * cols).astype(np.float64).reshape(rows, cols)
    z_sum = np.bincount(flat, ground[:, 2], rows * cols).reshape(rows, cols)
    return mass, z_sum


def normalise_heights(
    points: np.ndarray, ground: np.ndarray, config: HeightConfig
) -> tuple[np.ndarray, np.ndarray]:
    """h (M,) above the ground (float32 for 'terrain', float64 for 'exact') and valid (M,)."""
    if config.method == 'exact':
        return heights_exact(points, ground, config)
    return heights_terrain(points, ground, config)
