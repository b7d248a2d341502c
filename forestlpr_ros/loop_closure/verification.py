"""Geometric verification of a loop-closure candidate: relative pose, fitness, covariance.

Descriptors say "these two submaps look alike"; a SLAM back end needs "and the query sits
here in the match's frame, this sure". Three steps, coarse to fine:

1. yaw and translation from the BEV images of the 1-6 m band: the query image is rotated by
   ``yaw_steps`` angles over the full circle and each rotation is cross-correlated with the
   match image by FFT (every shift at once); the best (yaw, shift) at a coarse cell size is
   refined at the BEV resolution with finer angles and a sub-cell peak fit. The BEV slices
   are summed into one band image first: trunks are vertical, so the slices agree on where
   they are, and one channel costs a fifth of five. Every image correlated is high-passed
   first (``highpass_m``, in the FFT): the density blob around the sensor that all
   submaps share would otherwise line any place up with any other.
2. 3D registration: point-to-point ICP of a sample of the match's voxel-downsampled points
   onto the query's, started from step 1 (two passes, the second with half the
   correspondence distance). Band points fix x, y and yaw; ground points (when given) fix z
   (and roll and pitch with ``registration='full'``; the default ``'yaw'`` keeps the level
   submaps level). The query's side (its rotated coarse images, its KD-tree) is built once
   and serves every candidate of that query; a candidate costs its own images and ICP
   iterations only, and no surface normals are estimated for the whole cloud.
3. quality: fitness (fraction of the match's band points with a query point within
   ``fitness_distance``), inlier RMSE (band pairs within ``icp_max_distance``), the BEV
   correlation peak, and a 6x6 covariance ``sigma^2 (J^T J)^-1`` from the point-to-plane
   Jacobians at the solution (normals of the paired query points only). Candidates below
   ``min_fitness`` or above ``max_rmse`` are rejected, and so are poses that are no peak
   of the fitness (``min_contrast``, :meth:`GeometricVerifier.fitness_contrast`: in a
   thicket any pose pairs points); so are, before any registration,
   candidates whose best BEV correlation is below ``min_correlation``. Measured on
   simulated forests: right alignments pair ~0.7-0.9 of the band points within 0.3 m at
   an RMSE ~0.2 m with correlations >= 0.6 (revisits months apart); wrong ones, however
   ICP twists them, ~0.05-0.2 at ~0.55-0.63 m, correlation ~0.13 (other worlds; dense
   synthetic blob scenes reach 0.5).

Frames: each submap's own frame (sensor at the origin, z up, metres). The result is
``T_match_query`` (4,4): p_match = T_match_query @ p_query. Covariance order is ROS's
(x, y, z, roll, pitch, yaw), translation in metres and rotation in radians, for a small
perturbation applied on the left (in the match frame).

BEV image orientation used here (independent of the model's input images): row index grows
with x, column index with y, cell (i, j) covers x in [i r - L/2, (i+1) r - L/2) and likewise
for y, with r the cell size and L the image width; the sensor sits at the image centre.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.fft
from scipy.spatial import cKDTree

from forestlpr_ros.config import BevConfig, VerificationConfig
from forestlpr_ros.loop_closure import voxels
from forestlpr_ros.loop_closure.voxels import NeighbourGrid, voxel_downsample
from forestlpr_ros.threads import run_in_parts

logger = logging.getLogger(__name__)

#: Column layout of :attr:`SubmapGeometry.points`: x, y, z (submap frame) and normalised
#: height h above the ground (0 for ground points, in (h_min, h_max) for band points).
GEOMETRY_COLUMNS = ('x', 'y', 'z', 'h')
_BAND_MIN_H = 0.5
#: Relative change of ICP fitness and RMSE below which a pass stops.
ICP_TOLERANCE = 1e-4
#: Band points of a match the fitness and RMSE are measured on (at most).
FITNESS_SAMPLE = 5000
#: How far off the solution :meth:`GeometricVerifier.fitness_contrast` looks.
CONTRAST_YAW_DEG = 10.0
CONTRAST_SHIFT_M = 1.0
#: The re-ranking's yaw leads the verification (:meth:`GeometricVerifier.initial_guess`) only
#: above this correlation: below it the peak is hardly above the noise (karawatha's
#: wrong-place pairs correlate at 0.08-0.12, and half of their re-ranking peaks sat at
#: another yaw than the whole search's), so the whole search runs as without a hint.
YAW_HINT_MIN_CORRELATION = 0.2


@dataclass
class SubmapGeometry:
    """What verification keeps of one submap: (P,4) float32 x, y, z, h, voxel-downsampled.

    Build it with :meth:`GeometricVerifier.prepare`; the database stores ``points`` and
    :meth:`from_array` rebuilds the object. Derived data (BEV image, open3d cloud with
    normals) is computed on first use and cached on the object.
    """

    points: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_array(cls, points: np.ndarray) -> SubmapGeometry:
        array = np.ascontiguousarray(points, dtype=np.float32)
        if array.ndim != 2 or array.shape[1] != len(GEOMETRY_COLUMNS):
            raise ValueError(f'geometry must have shape (P, 4), got {array.shape!r}')
        return cls(array)

    @property
    def band(self) -> np.ndarray:
        """(B,3) float32 x, y, h of the band points (for the BEV image)."""
        if 'band' not in self._cache:
            keep = self.points[:, 3] > _BAND_MIN_H
            self._cache['band'] = self.points[keep][:, [0, 1, 3]]
        return self._cache['band']

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class VerificationResult:
    """Outcome of verifying one candidate (see the module docstring for frames and units)."""

    accepted: bool
    reason: str
    transform: np.ndarray  # (4,4) float64 T_match_query
    fitness: float
    rmse: float
    covariance: np.ndarray  # (6,6) float64, order x, y, z, roll, pitch, yaw
    yaw_rad: float
    correlation: float
    timings_ms: dict[str, float]
    contrast: float = float('nan')


def band_cells(band_xyh: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Band points merged per ``cell_m`` x-y cell: (C,2) float32 centroids, (C,) counts.

    Trunks are vertical, so a submap's band points share few x-y cells (a few per trunk):
    rasterising the cells, weighted by their point counts, is the density image of the
    points at a fraction of the cost, and what the rotational search rotates.
    """
    if len(band_xyh) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
    keys = np.floor(band_xyh[:, :2] / cell_m).astype(np.int64)
    keys -= keys.min(axis=0)
    _, inverse, counts = np.unique(
        keys[:, 0] * (keys[:, 1].max() + 1) + keys[:, 1], return_inverse=True, return_counts=True
    )
    centroids = np.column_stack(
        [np.bincount(inverse, weights=band_xyh[:, k]) / counts for k in (0, 1)]
    )
    return centroids.astype(np.float32), counts.astype(np.float32)


def rotated_band_images(
    cells_xy: np.ndarray, weights: np.ndarray, angles: np.ndarray, size_m: float, cell_m: float
) -> np.ndarray:
    """(A,n,n) float32 BEV density images of weighted x-y points rotated by each angle.

    cells_xy (C,2) metres in the submap frame, weights (C,) point counts, angles (A,) radians
    counter-clockwise about z (the sensor). Image = log(count + 1) scaled to max 1, with
    n = round(size_m / cell_m) cells and the orientation of the module docstring. Rotating
    the points and rasterising them (one bincount for all angles) avoids interpolating.
    """
    n = int(round(size_m / cell_m))
    count = len(angles)
    if len(cells_xy) == 0:
        return np.zeros((count, n, n), dtype=np.float32)
    angles = np.asarray(angles, dtype=np.float64)
    cos = np.cos(angles).astype(np.float32)[:, None]
    sin = np.sin(angles).astype(np.float32)[:, None]
    x, y = cells_xy[None, :, 0], cells_xy[None, :, 1]
    half, inverse = np.float32(size_m / 2), np.float32(1.0 / cell_m)
    i = np.floor((cos * x - sin * y + half) * inverse).astype(np.int64)
    j = np.floor((sin * x + cos * y + half) * inverse).astype(np.int64)
    inside = (i >= 0) & (i < n) & (j >= 0) & (j < n)
    slot = np.arange(count, dtype=np.int64)[:, None] * (n * n)
    flat = np.where(inside, slot + i * n + j, count * n * n)  # outside -> one spare bin
    repeated = np.broadcast_to(weights, flat.shape).ravel()
    density = np.bincount(flat.ravel(), weights=repeated, minlength=count * n * n + 1)
    images = np.log1p(density[:-1]).astype(np.float32).reshape(count, n * n)
    images /= np.maximum(images.max(axis=1, keepdims=True), 1e-12)
    return images.reshape(count, n, n)


@functools.lru_cache(maxsize=32)
def _highpass(length: int, sigma_cells: float) -> np.ndarray:
    """(L, L//2+1) float32 rfft2 filter 1 - G: the image minus its Gaussian blur of
    ``sigma_cells`` (all ones for 0)."""
    if sigma_cells <= 0:
        return np.ones((length, length // 2 + 1), np.float32)
    rows = np.fft.fftfreq(length)[:, None]
    cols = np.fft.rfftfreq(length)[None, :]
    return (1.0 - np.exp(-2.0 * (np.pi * sigma_cells) ** 2 * (rows**2 + cols**2))).astype(
        np.float32
    )


def _half_spectrum_weights(length: int) -> np.ndarray:
    """(L//2+1,) how often each column of an rfft half spectrum counts in the full one."""
    weights = np.full(length // 2 + 1, 2.0)
    weights[0] = 1.0
    if length % 2 == 0:
        weights[-1] = 1.0
    return weights


def _spectra(
    images: np.ndarray,
    length: int,
    sigma_cells: float = 0.0,
    *,
    conjugate: bool = True,
    workers: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """(rfft2 spectra (A, L, L//2+1) complex64, norms (A,)) of images (A,n,n) zero-padded
    to L, high-passed by :func:`_highpass` (conjugated: the query side of a correlation).
    Norms are those of the filtered images (Parseval over the half spectrum). Single
    precision: the scores are compared with thresholds of two decimals, and it halves the
    time of every transform and product (measured on a Skylake Xeon)."""
    images = np.asarray(images, dtype=np.float32)
    spectra = scipy.fft.rfft2(images, s=(length, length), workers=workers)
    spectra *= _highpass(length, sigma_cells)
    power = (spectra.real.astype(np.float64) ** 2 + spectra.imag.astype(np.float64) ** 2) * (
        _half_spectrum_weights(length)
    )
    norms = np.sqrt(power.reshape(len(images), -1).sum(axis=1)) / length
    return (np.conj(spectra) if conjugate else spectra), norms


@functools.lru_cache(maxsize=32)
def _shift_bases(length: int, max_shift: int) -> tuple[np.ndarray, np.ndarray]:
    """The inverse real 2-D DFT of an (L, L//2+1) half spectrum, at the shifts
    |s| <= max_shift only, as two factors: rows (W, L) and columns (L//2+1, W) complex64,
    so that ``Re(rows @ spectrum @ columns)`` is ``irfft2(spectrum)`` at those shifts."""
    shifts = np.arange(-max_shift, max_shift + 1)
    rows = np.exp(2j * np.pi * np.outer(shifts, np.arange(length)) / length)
    columns = np.exp(2j * np.pi * np.outer(np.arange(length // 2 + 1), shifts) / length)
    columns *= _half_spectrum_weights(length)[:, None] / length**2
    return rows.astype(np.complex64), columns.astype(np.complex64)


def _correlation_length(n: int, max_shift: int) -> int:
    """FFT size so that no shift |s_i| <= max_shift of n-cell images wraps around."""
    return scipy.fft.next_fast_len(n + max_shift + 1, real=True)


def _correlate(
    rotated: np.ndarray | tuple[np.ndarray, np.ndarray],
    target: np.ndarray,
    max_shift: int,
    sigma_cells: float = 0.0,
    workers: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Best shift of each rotated query image onto ``target`` by FFT cross-correlation.

    rotated (A,n,n), or its :func:`_spectra` at :func:`_correlation_length` (a query's,
    computed once for all its candidates); target (n,n). Both are high-passed by
    ``sigma_cells`` (see :func:`_highpass`). Returns (scores (A,) normalised correlation in
    [-1,1], shifts (A,2) float64 in cells, with a parabolic sub-cell fit).
    score = max_s sum_c target(c + s) q(c) / (|q| |target|), over |s_i| <= max_shift; the
    FFT is zero-padded past n + max_shift so no shift in range wraps around.
    """
    n = target.shape[0]
    length = _correlation_length(n, max_shift)
    if not isinstance(rotated, tuple):
        rotated = _spectra(rotated, length, sigma_cells, workers=workers)
    spectrum_q, q_norms = rotated
    count = len(spectrum_q)
    spectrum_t, t_norm = _spectra(target[None], length, sigma_cells, conjugate=False)
    corr = scipy.fft.irfft2(spectrum_t * spectrum_q, s=(length, length), workers=workers)
    shifts = np.arange(-max_shift, max_shift + 1)
    window = corr[:, shifts % length][:, :, shifts % length]  # (A, W, W), by shift value
    width = len(shifts)
    norms = q_norms * t_norm[0]
    best = window.reshape(count, -1).argmax(axis=1)
    bi, bj = np.divmod(best, width)
    rows = np.arange(count)
    peak = window[rows, bi, bj]
    scores = peak / np.maximum(norms, 1e-12)
    offsets = np.zeros((count, 2))
    for axis, (index, other) in enumerate(((bi, bj), (bj, bi))):
        inner = (index > 0) & (index < width - 1)
        lo_i, hi_i = np.clip(index - 1, 0, width - 1), np.clip(index + 1, 0, width - 1)
        if axis == 0:
            lo, hi = window[rows, lo_i, other], window[rows, hi_i, other]
        else:
            lo, hi = window[rows, other, lo_i], window[rows, other, hi_i]
        denom = lo - 2 * peak + hi
        ok = inner & (denom < 0)
        offsets[ok, axis] = np.clip(0.5 * (lo[ok] - hi[ok]) / denom[ok], -0.5, 0.5)
    return scores, np.stack([shifts[bi], shifts[bj]], axis=1) + offsets


def _best_correlations(
    rotated: np.ndarray | tuple[np.ndarray, np.ndarray],
    targets: np.ndarray | tuple[np.ndarray, np.ndarray],
    max_shift: int,
    sigma_cells: float = 0.0,
    workers: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """max over angles and shifts |s_i| <= max_shift of the normalised correlation of the
    rotated query images (A,n,n) (or their :func:`_spectra` at :func:`_correlation_length`)
    with each target (K,n,n) (or their unconjugated :func:`_spectra`), all high-passed by
    ``sigma_cells``: scores (K,) in [-1, 1], and where each is: the angle's index (K,) int
    and the shift (K,2) int in cells (the convention of :func:`_correlate`). The query
    spectra are computed once for all targets, and only the (2 max_shift + 1)^2 shifts
    wanted are transformed back (two small matrix products, :func:`_shift_bases`, instead
    of a whole inverse FFT per angle and target: 6x less time for the re-ranking's 36
    angles x 25 targets at +-4 cells). The products run in torch, whose BLAS does these
    skinny complex products in half numpy's time (AMD EPYC, 50 targets: 10-12 against
    21 ms), and the targets are shared among ``workers`` threads (-1: every core) when
    torch itself runs on one thread (the node's setting; torch's own threads only slowed
    these small products down)."""
    import torch

    if isinstance(targets, tuple):
        spectrum_t, t_norms = targets
        length = spectrum_t.shape[1]
    else:
        length = _correlation_length(targets.shape[1], max_shift)
        spectrum_t, t_norms = _spectra(
            targets, length, sigma_cells, conjugate=False, workers=workers
        )
    if not isinstance(rotated, tuple):
        rotated = _spectra(rotated, length, sigma_cells, workers=workers)
    spectrum_q, q_norms = rotated
    count = len(spectrum_q)
    rows, columns = (torch.from_numpy(m) for m in _shift_bases(length, max_shift))
    half = length // 2 + 1
    width = rows.shape[0]
    # (L, A, M): the frequency row first, so one product per target covers every angle
    by_row = torch.from_numpy(np.ascontiguousarray(spectrum_q.transpose(1, 0, 2)))
    target_spectra = torch.from_numpy(np.ascontiguousarray(spectrum_t))
    windows = np.empty((len(spectrum_t), width, count, width), np.float32)

    def correlate(start: int, stop: int) -> None:
        # one set of buffers per part: a fresh 0.8 MB product per target costs a page-fault
        # pass and, with other threads running, a TLB shoot-down when it is freed
        product = torch.empty((length, count, half), dtype=by_row.dtype)
        shifted = torch.empty((width, count * half), dtype=by_row.dtype)
        window = torch.empty((width * count, width), dtype=by_row.dtype)
        flat = product.view(length, count * half)
        for k in range(start, stop):
            torch.mul(by_row, target_spectra[k][:, None, :], out=product)
            torch.matmul(rows, flat, out=shifted)
            torch.matmul(shifted.view(-1, half), columns, out=window)
            windows[k] = window.real.reshape(width, count, width).numpy()

    parts = 1 if torch.get_num_threads() > 1 else (workers if workers > 0 else len(spectrum_t))
    run_in_parts(correlate, len(spectrum_t), parts)
    norms = q_norms[None, :] * t_norms[:, None]  # (K, A)
    windows /= np.maximum(norms, 1e-12)[:, None, :, None].astype(np.float32)
    flat = windows.reshape(len(spectrum_t), -1)
    best = flat.argmax(axis=1)
    scores = flat[np.arange(len(spectrum_t)), best].astype(np.float64)
    si, angle_index, sj = np.unravel_index(best, windows.shape[1:])
    shift = np.stack([si - max_shift, sj - max_shift], axis=1).astype(np.int64)
    return scores, angle_index.astype(np.int64), shift


def _elevation(ground: np.ndarray, query_xy: np.ndarray, neighbours: int = 8) -> np.ndarray:
    """Ground elevation (M,) at query_xy (M,2): inverse-square-distance weighted z of the
    ``neighbours`` nearest ground points (G,3) in x-y (the nearest alone when closer than
    1 cm)."""
    k = min(neighbours, len(ground))
    distance, nearest = cKDTree(ground[:, :2]).query(query_xy, k=k)
    distance, nearest = distance.reshape(len(query_xy), k), nearest.reshape(len(query_xy), k)
    weight = 1.0 / np.maximum(distance, 0.01) ** 2
    return (weight * ground[nearest, 2]).sum(axis=1) / weight.sum(axis=1)


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _skew(v: np.ndarray) -> np.ndarray:
    """(N,3) vectors -> (N,3,3) cross-product matrices."""
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2] = -v[:, 2], v[:, 1]
    out[:, 1, 0], out[:, 1, 2] = v[:, 2], -v[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -v[:, 1], v[:, 0]
    return out


class GeometricVerifier:
    """Verify loop-closure candidates between :class:`SubmapGeometry` pairs.

    ``config``: thresholds and search settings; ``bev``: the BEV extent and cell size the
    yaw/translation search rasterises at (the model's BEV settings by default).
    """

    def __init__(self, config: VerificationConfig | None = None, bev: BevConfig | None = None):
        self.config = config if config is not None else VerificationConfig()
        self.bev = bev if bev is not None else BevConfig()
        voxels.warm_up()

    @property
    def workers(self) -> int:
        """Threads of the FFTs (``verification.workers``; 0 -> -1, every
        core, as scipy counts them)."""
        return self.config.workers or -1

    # -- preparing ------------------------------------------------------------------------

    def prepare(
        self,
        band_points: np.ndarray,
        band_heights: np.ndarray | None = None,
        ground_points: np.ndarray | None = None,
    ) -> SubmapGeometry:
        """Downsample one submap for verification and storage.

        band_points (N,3) float: the preprocessed 1-6 m band in the submap frame (m).
        ground_points (G,3) float, raw z: the ground; it fixes z, roll and pitch.
        Three cases:

        - ``band_heights`` (N,) given: band_points' z is the raw z and band_heights is h.
        - no ``band_heights``, ground given: band_points' z is h (``PreprocessResult.points``);
          the raw z of the downsampled band is rebuilt as h + the ground elevation there
          (inverse-square weights of the nearest downsampled ground points, as the paper's
          height normalisation), so registration is still 6-DoF.
        - neither: registration runs in (x, y, h); the z offset, roll and pitch come out ~0.
        """
        band = np.asarray(band_points, dtype=np.float64).reshape(-1, 3)
        heights = band[:, 2] if band_heights is None else np.asarray(band_heights, np.float64)
        if heights.shape != (len(band),):
            raise ValueError(f'band_heights must have shape ({len(band)},), got {heights.shape}')
        band = voxel_downsample(np.column_stack([band, heights]), self.config.voxel_size)
        parts = [band]
        if ground_points is not None and len(ground_points):
            ground = np.asarray(ground_points, dtype=np.float64).reshape(-1, 3)
            ground = voxel_downsample(ground, self.config.ground_voxel_size)
            if band_heights is None:
                band[:, 2] = band[:, 3] + _elevation(ground, band[:, :2])
            parts.append(np.column_stack([ground, np.zeros(len(ground), np.float32)]))
        points = np.concatenate(parts).astype(np.float32)
        if len(points) > self.config.max_points:
            rng = np.random.default_rng(len(points))
            points = points[np.sort(rng.choice(len(points), self.config.max_points, False))]
        return SubmapGeometry(np.ascontiguousarray(points))

    def _cells(self, geometry: SubmapGeometry, image_cell: float) -> tuple[np.ndarray, np.ndarray]:
        """The band cells to rasterise images of ``image_cell`` metres from: merged at half
        that size (finer cells would only cost rotations; cached per size)."""
        key = ('cells', image_cell)
        if key not in geometry._cache:
            geometry._cache[key] = band_cells(geometry.band, image_cell / 2)
        return geometry._cache[key]

    def _image(self, geometry: SubmapGeometry, cell: float) -> np.ndarray:
        """(n,n) unrotated band image of ``geometry`` at ``cell`` metres (cached)."""
        key = ('image', cell)
        if key not in geometry._cache:
            xy, weights = self._cells(geometry, cell)
            geometry._cache[key] = rotated_band_images(xy, weights, [0.0], self.bev.size, cell)[0]
        return geometry._cache[key]

    def _icp_source(self, geometry: SubmapGeometry) -> np.ndarray:
        """(S,3) float64: at most ``icp_source_points`` of the geometry's points (a
        fixed-seed sample), what registration moves onto the query."""
        if 'source' not in geometry._cache:
            xyz = geometry.points[:, :3].astype(np.float64)
            index = np.arange(len(xyz))
            if len(xyz) > self.config.icp_source_points:
                rng = np.random.default_rng(0)
                index = rng.choice(len(xyz), self.config.icp_source_points, replace=False)
                xyz = xyz[index]
            geometry._cache['source'] = xyz
            geometry._cache['source_index'] = index
        return geometry._cache['source']

    def _fitness_sample(self, geometry: SubmapGeometry) -> np.ndarray:
        """(F,3) float64: at most ``FITNESS_SAMPLE`` of the geometry's band points (a
        fixed-seed sample): a share of a few thousand points is as sure as of all of them."""
        if 'fitness_sample' not in geometry._cache:
            band = geometry.points[geometry.points[:, 3] > _BAND_MIN_H, :3].astype(np.float64)
            if len(band) > FITNESS_SAMPLE:
                rng = np.random.default_rng(1)
                band = band[np.sort(rng.choice(len(band), FITNESS_SAMPLE, replace=False))]
            geometry._cache['fitness_sample'] = band
        return geometry._cache['fitness_sample']

    def _source_normals(self, geometry: SubmapGeometry) -> np.ndarray:
        """(S,3) unit surface normals at the :meth:`_icp_source` points, from the
        geometry's own points within ``normal_radius`` (cached): the point-to-plane
        directions of the covariance when the geometry is the match."""
        if 'source_normals' not in geometry._cache:
            self._icp_source(geometry)
            had_tree = 'tree' in geometry._cache
            xyz = geometry.points[:, :3].astype(np.float64)
            geometry._cache['source_normals'] = _surface_normals(
                xyz,
                self._tree(geometry),
                geometry._cache['source_index'],
                self.config.normal_radius,
            )
            if not had_tree:  # a stored match keeps no neighbour grid (megabytes each)
                del geometry._cache['tree']
        return geometry._cache['source_normals']

    def _ground_index(self, geometry: SubmapGeometry) -> tuple[np.ndarray, cKDTree] | None:
        """The geometry's ground points (G,3) and a KD-tree of their x, y (cached; None
        with fewer than 10 ground points): what :meth:`_z_offset` reads of a match."""
        if 'ground_index' not in geometry._cache:
            ground = geometry.points[geometry.points[:, 3] <= _BAND_MIN_H, :3]
            geometry._cache['ground_index'] = (
                (ground, cKDTree(ground[:, :2])) if len(ground) >= 10 else None
            )
        return geometry._cache['ground_index']

    def _tree(self, geometry: SubmapGeometry) -> NeighbourGrid:
        """The nearest-neighbour index of the geometry's points (cached): a query's is
        built once and serves the registration and the quality check of all its
        candidates. Its cells are half of ``icp_max_distance`` (of 0.25, 0.5 and 1 m, 0.5 m
        measured best for the default 1 m: the ICP, quality and fitness-probe searches)."""
        if 'tree' not in geometry._cache:
            cell = self.config.icp_max_distance / 2
            geometry._cache['tree'] = NeighbourGrid(geometry.points[:, :3], cell)
        return geometry._cache['tree']

    def _coarse_spectra(
        self, query: SubmapGeometry, angles: np.ndarray, max_shift: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """The query's rotated coarse band images as :func:`_spectra` (cached: every
        candidate of one query is searched against the same rotations)."""
        cell = self.config.coarse_cell
        key = ('coarse_spectra', len(angles), max_shift, self.config.highpass_m)
        if key not in query._cache:
            rotated = rotated_band_images(*self._cells(query, cell), angles, self.bev.size, cell)
            length = _correlation_length(rotated.shape[1], max_shift)
            query._cache[key] = _spectra(
                rotated, length, self.config.highpass_m / cell, workers=self.workers
            )
        return query._cache[key]

    # -- stage 1: yaw and translation from BEV ------------------------------------------

    def initial_guess(
        self, query: SubmapGeometry, match: SubmapGeometry, yaw_hint: float | None = None
    ) -> tuple[float, np.ndarray, float]:
        """(yaw rad, translation (2,) m, correlation) from the BEV rotational search.

        ``yaw_hint``: the re-ranking's best yaw for this pair (:meth:`rerank`), which has
        already searched every yaw at a coarse cell: only the refinement at the BEV
        resolution runs, around it and over the shifts a verified pose may have (the
        detector gives it only above ``YAW_HINT_MIN_CORRELATION``)."""
        config = self.config
        if yaw_hint is not None:
            # one re-ranking step either side: its best yaw may be the neighbour of the peak
            step = 2 * np.pi / config.rerank_yaw_steps
            local = yaw_hint + step * np.linspace(-1.0, 1.0, 9)
            reach = max(config.rerank_max_shift, config.max_offset) + config.rerank_cell
            return self._refine(query, match, local, min(reach, config.max_translation))
        coarse = config.coarse_cell
        steps = config.yaw_steps
        angles = 2 * np.pi * np.arange(steps) / steps
        max_shift = int(np.ceil(config.max_translation / coarse))
        scores, _ = _correlate(
            self._coarse_spectra(query, angles, max_shift),
            self._image(match, coarse),
            max_shift,
            config.highpass_m / coarse,
            self.workers,
        )
        # Refine the best few coarse peaks at the BEV resolution with finer angles.
        step = 2 * np.pi / steps
        top = np.argsort(-scores)[: config.refine_candidates]
        local = (angles[top, None] + step * np.linspace(-0.5, 0.5, 5)).ravel()
        return self._refine(query, match, local, config.max_translation)

    def _refine(
        self, query: SubmapGeometry, match: SubmapGeometry, local: np.ndarray, reach_m: float
    ) -> tuple[float, np.ndarray, float]:
        """The best of the yaws ``local`` and the shifts up to ``reach_m`` at the BEV
        resolution, with a sub-cell shift: (yaw rad, translation (2,) m, correlation)."""
        config = self.config
        fine = self.bev.resolution
        rotated = rotated_band_images(*self._cells(query, fine), local, self.bev.size, fine)
        fine_shift = int(np.ceil(reach_m / fine))
        f_scores, f_shifts = _correlate(
            rotated, self._image(match, fine), fine_shift, config.highpass_m / fine, self.workers
        )
        b = int(np.argmax(f_scores))
        score, yaw, translation = float(f_scores[b]), float(local[b]), f_shifts[b] * fine
        yaw = float(np.arctan2(np.sin(yaw), np.cos(yaw)))
        return yaw, translation, score

    # -- re-ranking ----------------------------------------------------------------------

    def rerank_target(self, geometry: SubmapGeometry) -> tuple[np.ndarray, float]:
        """What :meth:`rerank` compares a query with: the high-passed spectrum (L, L//2+1)
        complex64 of the unrotated band image at ``rerank_cell`` metres, at the
        re-ranking's correlation length, and its norm. Small (~21 kB): callers keep it
        beside the stored geometry, so that each entry is transformed once, not once per
        query it is a candidate of."""
        config = self.config
        cell = config.rerank_cell
        key = ('rerank_target', cell, config.rerank_max_shift, config.highpass_m)
        if key not in geometry._cache:
            image = self._image(geometry, cell)
            max_shift = int(np.ceil(config.rerank_max_shift / cell))
            length = _correlation_length(image.shape[0], max_shift)
            spectra, norms = _spectra(
                image[None], length, config.highpass_m / cell, conjugate=False
            )
            geometry._cache[key] = (spectra[0], float(norms[0]))
        return geometry._cache[key]

    def rerank(
        self, query: SubmapGeometry, targets: Sequence[tuple[np.ndarray, float]]
    ) -> tuple[np.ndarray, np.ndarray]:
        """(K,) best normalised correlation of ``query``'s band image, rotated through
        ``rerank_yaw_steps`` angles and shifted up to ``rerank_max_shift`` m, with each of
        the candidates' :meth:`rerank_target` s, and (K,) the yaw (rad) of each best: the
        verification's first stage at a coarse cell, a revisit's offset and without
        refinement, cheap enough for the top K; the yaw is :meth:`verify`'s ``yaw_hint``."""
        if not len(targets):
            return np.zeros(0), np.zeros(0)
        config = self.config
        angles, max_shift, spectra = self._rerank_spectra(query)
        stacked = (np.stack([t[0] for t in targets]), np.array([t[1] for t in targets]))
        scores, angle_index, _ = _best_correlations(
            spectra, stacked, max_shift, config.highpass_m / config.rerank_cell, self.workers
        )
        return scores, angles[angle_index]

    def _rerank_spectra(
        self, query: SubmapGeometry
    ) -> tuple[np.ndarray, int, tuple[np.ndarray, np.ndarray]]:
        """(angles, max shift in cells, the :func:`_spectra` of the query's band image
        rotated through them) of the re-ranking (cached on the query)."""
        config = self.config
        cell = config.rerank_cell
        key = ('rerank_spectra', config.rerank_yaw_steps, config.rerank_max_shift, cell,
               config.highpass_m)  # fmt: skip
        if key not in query._cache:
            angles = 2 * np.pi * np.arange(config.rerank_yaw_steps) / config.rerank_yaw_steps
            rotated = rotated_band_images(*self._cells(query, cell), angles, self.bev.size, cell)
            max_shift = int(np.ceil(config.rerank_max_shift / cell))
            length = _correlation_length(rotated.shape[1], max_shift)
            spectra = _spectra(rotated, length, config.highpass_m / cell, workers=self.workers)
            query._cache[key] = (angles, max_shift, spectra)
        return query._cache[key]

    def prepare_query(self, query: SubmapGeometry) -> None:
        """Build now what verifying ``query`` needs whichever its candidates turn out to be
        (its neighbour grid, its rotated re-ranking spectra, its band cells at the BEV
        resolution for the refinement): the detector does it beside the descriptor, before
        the database search tells it the candidates."""
        self._tree(query)
        self._rerank_spectra(query)
        self._cells(query, self.bev.resolution)

    def prepare_candidate(self, geometry: SubmapGeometry) -> None:
        """Build what ``geometry`` needs as a later query's candidate (its re-ranking
        target, images, ICP and fitness samples, the normals at its ICP sample and its
        ground's index), then drop what only a query uses (:meth:`release_query`). The
        detector runs it after the submap's own result, off the next result's path; a
        candidate without it builds the same on first use."""
        if len(geometry.band) < self.config.min_points:  # never verified (too_few_points)
            self.release_query(geometry)
            return
        self.rerank_target(geometry)
        self._image(geometry, self.config.coarse_cell)
        self._image(geometry, self.bev.resolution)
        self._icp_source(geometry)
        self._fitness_sample(geometry)
        self._source_normals(geometry)
        self._ground_index(geometry)
        self.release_query(geometry)

    @staticmethod
    def release_query(query: SubmapGeometry) -> None:
        """Drop what only a query uses (neighbour grid, rotated spectra): a stored submap
        is only ever a match again, and the detector keeps dozens of them."""
        for key in [k for k in query._cache if k == 'tree' or 'spectra' in str(k)]:
            del query._cache[key]

    # -- stage 2 and 3 ------------------------------------------------------------------

    def verify(
        self, query: SubmapGeometry, match: SubmapGeometry, *, yaw_hint: float | None = None
    ) -> VerificationResult:
        """Relative pose T_match_query of ``query`` in ``match``'s frame, with quality.
        ``yaw_hint``: the pair's re-ranking yaw (see :meth:`initial_guess`)."""
        config = self.config
        timings: dict[str, float] = {}
        start = time.perf_counter()
        if len(query.band) < config.min_points or len(match.band) < config.min_points:
            return _rejected('too_few_points', timings)
        yaw, translation, correlation = self.initial_guess(query, match, yaw_hint)
        timings['bev_ms'] = (time.perf_counter() - start) * 1e3
        if correlation < config.min_correlation:
            # The band images do not line up under any rotation and shift: another place.
            # Registration would only burn time (ICP runs to its iteration limit then).
            rejected = _rejected('low_correlation', timings)
            guess = np.eye(4)
            guess[:3, :3] = _yaw_matrix(yaw)
            guess[:2, 3] = translation
            timings['total_ms'] = (time.perf_counter() - start) * 1e3
            return dataclasses.replace(
                rejected, transform=guess, yaw_rad=yaw, correlation=float(correlation)
            )

        tick = time.perf_counter()
        initial = np.eye(4)
        initial[:3, :3] = _yaw_matrix(yaw)
        initial[:2, 3] = translation
        initial[2, 3] = self._z_offset(query, match, initial)
        transform = self._register(query, match, initial)
        timings['icp_ms'] = (time.perf_counter() - tick) * 1e3

        tick = time.perf_counter()
        fitness, rmse, covariance = self._quality(query, match, transform)
        timings['quality_ms'] = (time.perf_counter() - tick) * 1e3
        final_yaw = float(np.arctan2(transform[1, 0], transform[0, 0]))
        reason = 'ok'
        if fitness < config.min_fitness:
            reason = 'low_fitness'
        elif rmse > config.max_rmse:
            reason = 'high_rmse'
        elif float(np.hypot(transform[0, 3], transform[1, 3])) > config.max_offset:
            reason = 'too_far'
        contrast = float('nan')
        if reason == 'ok':
            contrast = self.fitness_contrast(query, match, transform, fitness)
            if contrast < config.min_contrast:
                reason = 'low_contrast'
        timings['total_ms'] = (time.perf_counter() - start) * 1e3
        return VerificationResult(
            accepted=reason == 'ok',
            reason=reason,
            transform=transform,
            fitness=fitness,
            rmse=rmse,
            covariance=covariance,
            yaw_rad=final_yaw,
            correlation=float(correlation),
            timings_ms=timings,
            contrast=contrast,
        )

    def _z_offset(
        self, query: SubmapGeometry, match: SubmapGeometry, initial: np.ndarray
    ) -> float:
        """Median z difference of ground points under the x-y-yaw guess (0 without ground)."""
        q_ground = query.points[query.points[:, 3] <= _BAND_MIN_H, :3]
        index = self._ground_index(match)
        if len(q_ground) < 10 or index is None:
            return 0.0
        m_ground, m_tree = index
        moved = q_ground @ initial[:3, :3].T + initial[:3, 3]
        distance, nearest = m_tree.query(moved[:, :2], k=1)
        close = distance < 2 * self.config.ground_voxel_size
        if close.sum() < 10:
            return 0.0
        return float(np.median(m_ground[nearest[close], 2] - moved[close, 2]))

    def _register(
        self, query: SubmapGeometry, match: SubmapGeometry, initial: np.ndarray
    ) -> np.ndarray:
        """T_match_query refined from ``initial`` by point-to-point ICP of a sample of the
        match's points onto the query's KD-tree (built once per query, so a query's later
        candidates cost only their iterations), in two passes: ``icp_max_distance`` and
        half of it. Stops early once too few pairs are left (a wrong place)."""
        config = self.config
        tree, target = self._tree(query), query.points[:, :3].astype(np.float64)
        source = self._icp_source(match)
        yaw_only = config.registration == 'yaw'
        query_T_match = np.linalg.inv(initial)
        for distance in (config.icp_max_distance, config.icp_max_distance / 2):
            previous = np.inf
            for _ in range(config.icp_iterations):
                moved = source @ query_T_match[:3, :3].T + query_T_match[:3, 3]
                gap, nearest = tree.query(moved, k=1, distance_upper_bound=distance)
                paired = np.isfinite(gap)
                if paired.sum() < 6:
                    return np.linalg.inv(query_T_match)
                step = _rigid_fit(moved[paired], target[nearest[paired]], yaw_only=yaw_only)
                query_T_match = step @ query_T_match
                error = float(np.sqrt(np.mean(gap[paired] ** 2)))
                if abs(previous - error) <= ICP_TOLERANCE * max(error, 1e-9):
                    break
                previous = error
            if paired.mean() < config.min_fitness:
                # Not even min_fitness of the points within the wide distance: a wrong
                # place; the tighter pass and the band-only fitness can only be lower.
                break
        return np.linalg.inv(query_T_match)

    def _band_gaps(
        self,
        query: SubmapGeometry,
        match: SubmapGeometry,
        transforms: Sequence[np.ndarray],
        bound: float,
    ) -> np.ndarray:
        """(T, F) distance of each point of the match's band sample, moved into the query
        frame by inv(each transform), to the query's nearest point (inf beyond ``bound``):
        one search for all of them, on every worker."""
        moved = self._moved_band(match, transforms)
        gaps = self._tree(query).query(moved, k=1, distance_upper_bound=bound)[0]
        return gaps.reshape(len(transforms), len(self._fitness_sample(match)))

    def _moved_band(self, match: SubmapGeometry, transforms: Sequence[np.ndarray]) -> np.ndarray:
        """(T * F, 3) the match's band sample moved into the query frame by inv(each
        transform), transform after transform."""
        band = self._fitness_sample(match)
        moved = []
        for transform in transforms:
            query_T_match = np.linalg.inv(transform)
            moved.append(band @ query_T_match[:3, :3].T + query_T_match[:3, 3])
        return np.concatenate(moved)

    def _band_fitness(
        self, query: SubmapGeometry, match: SubmapGeometry, transform: np.ndarray
    ) -> tuple[float, float]:
        """(fitness, rmse) of the match's band sample against the query's tree at
        ``transform`` (see :meth:`_quality`)."""
        config = self.config
        gap = self._band_gaps(query, match, [transform], config.icp_max_distance)[0]
        fitness = float(np.mean(gap <= config.fitness_distance)) if len(gap) else 0.0
        close = gap[np.isfinite(gap)]
        rmse = float(np.sqrt(np.mean(close**2))) if len(close) else float('inf')
        return fitness, rmse

    def fitness_contrast(
        self,
        query: SubmapGeometry,
        match: SubmapGeometry,
        transform: np.ndarray,
        fitness: float | None = None,
    ) -> float:
        """Fitness at ``transform`` minus the best fitness a little off it (the query turned
        by +-``CONTRAST_YAW_DEG`` about its sensor, or shifted by +-``CONTRAST_SHIFT_M`` in
        x or y): a right alignment of trunks is a sharp peak, while clutter dense enough to
        pair points under any nearby pose (a thicket around the sensor) is a plateau.
        ``fitness``: the :meth:`_band_fitness` at ``transform`` where the caller has it."""
        if fitness is None:
            fitness = self._band_fitness(query, match, transform)[0]
        nearby = []
        for sign in (-1.0, 1.0):
            turn = np.eye(4)
            turn[:3, :3] = _yaw_matrix(sign * np.radians(CONTRAST_YAW_DEG))
            nearby.append(transform @ turn)
            for axis in (0, 1):
                shift = np.eye(4)
                shift[axis, 3] = sign * CONTRAST_SHIFT_M
                nearby.append(shift @ transform)
        return fitness - float(np.max(self._fitness_only(query, match, nearby)))

    def _fitness_only(
        self, query: SubmapGeometry, match: SubmapGeometry, transforms: Sequence[np.ndarray]
    ) -> np.ndarray:
        """(T,) the fitness of :meth:`_band_fitness` alone at each transform: whether each
        moved point has a query point within ``fitness_distance``, without finding the
        nearest (no RMSE needed), several times faster."""
        distance = self.config.fitness_distance
        size = len(self._fitness_sample(match))
        if not size:
            return np.zeros(len(transforms))
        moved = self._moved_band(match, transforms)
        close = self._tree(query).any_within(moved, distance, distance * (1 + 1e-9))
        return np.mean(close.reshape(len(transforms), size), axis=1)

    def _quality(
        self, query: SubmapGeometry, match: SubmapGeometry, transform: np.ndarray
    ) -> tuple[float, float, np.ndarray]:
        """Fitness, inlier RMSE (m) and covariance (6,6) at ``transform`` (T_match_query).

        Each match point, moved into the query frame, is paired with its nearest query
        point (the query's cached tree). fitness: the fraction of the match's *band* points
        paired within ``fitness_distance``; rmse: the RMS distance of the band pairs within
        ``icp_max_distance``. Ground points are left out of both: any two overlapping
        terrains line up, right place or not. Covariance = sigma^2 (J^T J)^-1 over the
        registration sample's pairs within ``icp_max_distance`` / 2 (ground included, it is
        what fixes z, roll and pitch) for the point-to-plane residuals n . (T p - q) in the
        match frame (p a query point, q its match point, n the match's surface normal at q,
        from its ``normal_radius`` neighbourhood, kept with the match), with
        Jacobian rows J = [n^T, ((T p) x n)^T] (order x, y, z, roll, pitch, yaw) and
        sigma^2 their mean square; a small ridge keeps directions the scene does not
        constrain large rather than infinite.
        """
        config = self.config
        tree = self._tree(query)
        query_T_match = np.linalg.inv(transform)
        fitness, rmse = self._band_fitness(query, match, transform)
        source = self._icp_source(match)
        moved = source @ query_T_match[:3, :3].T + query_T_match[:3, 3]
        gap, nearest = tree.query(moved, k=1, distance_upper_bound=config.icp_max_distance / 2)
        inliers = np.isfinite(gap)
        if inliers.sum() < 6:
            return fitness, rmse, np.eye(6) * 1e6
        query_xyz = query.points[:, :3].astype(np.float64)
        normals = self._source_normals(match)[inliers]
        rotation, shift = transform[:3, :3], transform[:3, 3]
        p = query_xyz[nearest[inliers]] @ rotation.T + shift
        q = source[inliers]
        jacobian = np.concatenate([normals, np.cross(p, normals)], axis=1)
        information = jacobian.T @ jacobian
        ridge = 1e-6 * max(np.trace(information), 1e-9)
        residual = np.sum((p - q) * normals, axis=1)
        sigma2 = max(float(np.mean(residual**2)), 1e-6)
        covariance = sigma2 * np.linalg.inv(information + ridge * np.eye(6))
        return fitness, rmse, 0.5 * (covariance + covariance.T)


def _rigid_fit(source: np.ndarray, target: np.ndarray, *, yaw_only: bool = False) -> np.ndarray:
    """(4,4) rigid transform minimising sum |R s + t - q|^2 over paired rows (Kabsch);
    ``yaw_only``: R a rotation about z (level submaps: roll and pitch stay 0)."""
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    cross = (source - source_mean).T @ (target - target_mean)
    if yaw_only:
        yaw = np.arctan2(cross[0, 1] - cross[1, 0], cross[0, 0] + cross[1, 1])
        out = np.eye(4)
        out[:3, :3] = _yaw_matrix(yaw)
        out[:3, 3] = target_mean - out[:3, :3] @ source_mean
        return out
    u, _, vt = np.linalg.svd(cross)
    flip = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    rotation = vt.T @ flip @ u.T
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = target_mean - rotation @ source_mean
    return out


def _surface_normals(
    points: np.ndarray,
    tree: NeighbourGrid,
    indices: np.ndarray,
    radius: float,
    neighbours: int = 12,
) -> np.ndarray:
    """(M,3) unit normals at ``points[indices]``: the least-variance direction of each
    one's ``neighbours`` nearest points within ``radius`` (fewer when fewer are that near)."""
    unique, inverse = np.unique(indices, return_inverse=True)
    k = min(neighbours, len(points))
    distance, nearest = tree.query(points[unique], k=k, distance_upper_bound=radius)
    valid = np.isfinite(distance.reshape(len(unique), k))
    nearest = np.where(valid, nearest.reshape(len(unique), k), unique[:, None])
    normals = voxels.least_variance_directions(points, nearest, valid)
    return normals[inverse]


def _rejected(reason: str, timings: dict[str, float]) -> VerificationResult:
    return VerificationResult(
        accepted=False,
        reason=reason,
        transform=np.eye(4),
        fitness=0.0,
        rmse=float('inf'),
        covariance=np.eye(6) * 1e6,
        yaw_rad=0.0,
        correlation=0.0,
        timings_ms=timings,
    )
