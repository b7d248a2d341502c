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
  300k points: ~20 ms CPU instead of
  minutes (the exact formula touches ~10^3 ground points per point near the sensor).
"""

from __future__ import annotations

import functools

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


def heights_terrain(
    points: np.ndarray, ground: np.ndarray, config: HeightConfig
) -> tuple[np.ndarray, np.ndarray]:
    """h (M,) float32 and valid (M,) bool for ``points`` (M,3) via the terrain grid.

    The per-point work (cell index, bilinear weights, interpolation) is float32: positions
    to ~4 um at 30 m, far below the grid's own approximation error.
    """
    points = np.asarray(points).reshape(-1, 3)
    ground = np.asarray(ground, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0 or len(ground) == 0:
        return np.full(len(points), np.nan, dtype=np.float32), np.zeros(len(points), dtype=bool)
    cell = config.terrain_cell
    # Centre (i, j) of the terrain grid sits at ((i + 0.5) cell, (j + 0.5) cell); the grid
    # spans the points' stencils and everything the ground within R can reach.
    ci, cj, tx, ty, low, high = _point_cells(points, np.float32(1.0 / cell))
    reach = int(np.ceil(config.radius / cell)) + 1
    gi = np.floor(ground[:, 0] / cell - 0.5).astype(np.int64)
    gj = np.floor(ground[:, 1] / cell - 0.5).astype(np.int64)
    i0 = min(int(low[0]), int(gi.min()) - reach)
    j0 = min(int(low[1]), int(gj.min()) - reach)
    shape = (
        max(int(high[1]) + 2, int(gj.max()) + reach + 1) - j0,
        max(int(high[0]) + 2, int(gi.max()) + reach + 1) - i0,
    )
    cols = shape[1]
    # Centres some point's stencil (its cell's lower-left centre and the three beyond) uses.
    needed = np.zeros(shape, dtype=bool)
    flat = _flat_cells(ci, cj, i0, j0, cols, needed.ravel())
    needed[:, 1:] |= needed[:, :-1]
    needed[1:, :] |= needed[:-1, :]
    grid, grid_valid = _grid_elevation(ground, (i0, j0), shape, needed, config)
    grid = grid.astype(np.float32).ravel()
    h = _heights_above(grid, cols, flat, tx, ty, points)
    valid = np.ones(len(points), dtype=bool)
    # Where a stencil has centres without ground, renormalise over the centres that have it.
    if not grid_valid[needed].all():
        full = np.zeros(shape, dtype=bool)
        full[:-1, :-1] = (
            (grid_valid[:-1, :-1] > 0)
            & (grid_valid[1:, :-1] > 0)
            & (grid_valid[:-1, 1:] > 0)
            & (grid_valid[1:, 1:] > 0)
        )
        partial = np.flatnonzero(~full.ravel()[flat])
        sub = flat[partial]
        numerator = _bilinear(_stencils(grid, cols), sub, tx[partial], ty[partial])
        weights = grid_valid.astype(np.float32).ravel()
        denominator = _bilinear(_stencils(weights, cols), sub, tx[partial], ty[partial])
        ok = denominator > 1e-6
        h[partial] = np.where(
            ok, points[partial, 2] - numerator / np.where(ok, denominator, 1), np.nan
        )
        valid[partial] = ok
    return h, valid


@numba.njit(cache=True, nogil=True)
def _point_cells(points, scale):
    """Each point's terrain cell (ci, cj) int64 (the centre at its lower left) and its place
    in it (tx, ty) float32 in [0, 1), plus the (i, j) minima and maxima of the cells. The
    arithmetic is float32, as the interpolation: positions to ~4 um at 30 m."""
    n = points.shape[0]
    ci = np.empty(n, np.int64)
    cj = np.empty(n, np.int64)
    tx = np.empty(n, np.float32)
    ty = np.empty(n, np.float32)
    low = np.array([2**62, 2**62], np.int64)
    high = np.array([-(2**62), -(2**62)], np.int64)
    half = np.float32(0.5)
    for p in range(n):
        u = np.float32(points[p, 0]) * scale - half
        v = np.float32(points[p, 1]) * scale - half
        fu = np.floor(u)
        fv = np.floor(v)
        tx[p] = u - fu
        ty[p] = v - fv
        i = np.int64(fu)
        j = np.int64(fv)
        ci[p] = i
        cj[p] = j
        low[0] = min(low[0], i)
        low[1] = min(low[1], j)
        high[0] = max(high[0], i)
        high[1] = max(high[1], j)
    return ci, cj, tx, ty, low, high


@numba.njit(cache=True, nogil=True)
def _flat_cells(ci, cj, i0, j0, cols, needed):
    """Flat grid index (M,) int64 of each point's cell; marks those cells in ``needed``."""
    flat = np.empty(ci.shape[0], np.int64)
    for p in range(ci.shape[0]):
        f = (cj[p] - j0) * cols + (ci[p] - i0)
        flat[p] = f
        needed[f] = True
    return flat


@numba.njit(cache=True, nogil=True)
def _heights_above(grid, cols, flat, tx, ty, points):
    """z - the bilinear interpolation of the flat float32 ``grid`` at each point (M,)
    float32, in the order of :func:`_bilinear`."""
    h = np.empty(flat.shape[0], np.float32)
    for p in range(flat.shape[0]):
        f = flat[p]
        v00, v10 = grid[f], grid[f + 1]
        v01, v11 = grid[f + cols], grid[f + cols + 1]
        bottom = (v10 - v00) * tx[p] + v00
        top = (v11 - v01) * tx[p] + v01
        h[p] = np.float32(points[p, 2]) - ((top - bottom) * ty[p] + bottom)
    return h


def warm_up() -> None:
    """Compile (or load from numba's cache) the per-point kernels, float32 and float64."""
    for dtype in (np.float32, np.float64):
        ci, cj, tx, ty, _, _ = _point_cells(np.zeros((1, 3), dtype), np.float32(1.0))
        flat = _flat_cells(ci, cj, -1, -1, 3, np.zeros(9, bool))
        _heights_above(np.zeros(9, np.float32), 3, flat, tx, ty, np.zeros((1, 3), dtype))


def _stencils(values: np.ndarray, cols: int) -> np.ndarray:
    """The values at each cell's four centres, (H*W, 4): v00, v10, v01, v11 of a flat grid.

    One gather of a 16-byte row per point instead of four scattered ones (the grid is small,
    the points are many). Rows past the grid's end (never used by a point) hold zeros.
    """
    size = len(values)
    padded = np.zeros(size + cols + 1, dtype=values.dtype)
    padded[:size] = values
    stencils = np.empty((size, 4), dtype=values.dtype)
    stencils[:, 0] = values
    stencils[:, 1] = padded[1 : size + 1]
    stencils[:, 2] = padded[cols : size + cols]
    stencils[:, 3] = padded[cols + 1 : size + cols + 1]
    return stencils


def _bilinear(
    stencils: np.ndarray, flat: np.ndarray, tx: np.ndarray, ty: np.ndarray
) -> np.ndarray:
    """Bilinear interpolation in cell ``flat`` + (tx, ty) of a grid's :func:`_stencils`."""
    corners = stencils.take(flat, axis=0)
    # v00 + tx (v10 - v00), v01 + tx (v11 - v01), then between them along ty; in place.
    bottom = np.subtract(corners[:, 1], corners[:, 0])
    bottom *= tx
    bottom += corners[:, 0]
    top = np.subtract(corners[:, 3], corners[:, 2])
    top *= tx
    top += corners[:, 2]
    top -= bottom
    top *= ty
    top += bottom
    return top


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
