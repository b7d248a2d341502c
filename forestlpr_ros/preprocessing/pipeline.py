"""Points in the submap frame -> height-normalised points of the 1-6 m band (paper Sec. 3.1).

Stages, each timed in :attr:`PreprocessResult.timings_ms` (milliseconds, wall clock):

``validate``  (N,3+) numeric array; NaN/inf rows dropped (a sensor's "no return"); empty,
              fewer than ``min_points`` finite points, or any |coordinate| above
              ``max_extent`` metres raise :class:`BadPointCloud`.
``crop``      keep x^2 + y^2 <= crop_radius^2 (the sensor is at the origin).
``denoise``   outlier removal (:mod:`.denoise`).
``ground_candidates``, ``csf``, ``classify``
              cloth ground segmentation (:mod:`.ground`: the grid cloth, or the CSF
              library); fewer than ``min_ground_points``
              ground points raise :class:`BadPointCloud`.
``height``    the ground elevation for h = z - elevation at the non-ground points
              (:mod:`.height`; for the default ``terrain`` method its grid, for ``exact``
              every point's h).
``band``      h of each non-ground point (``terrain``) and the points with
              h_min < h < h_max; points without ground within R_max are dropped; none
              left raises :class:`BadPointCloud`.
``total``     all of the above.

Every check happens before the C++ code of CSF sees the data, so bad input is a clear error
of the package's bad-input family, never a crash.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from forestlpr_ros.config import PreprocessConfig
from forestlpr_ros.errors import BadPointCloud
from forestlpr_ros.preprocessing import denoise, ground, height
from forestlpr_ros.preprocessing.denoise import remove_outliers
from forestlpr_ros.preprocessing.ground import segment_ground
from forestlpr_ros.preprocessing.height import band_rows, heights_exact, terrain_grid

logger = logging.getLogger(__name__)


@dataclass
class PreprocessResult:
    """Output of :meth:`Preprocessor.run`.

    ``points`` (M,3) float32: x, y in the submap frame (m), column 2 the height above the
    ground h (m), h_min < h < h_max. ``ground`` (G,3) float32: the ground points (x, y, z).
    ``timings_ms``: milliseconds per stage (see the module docstring) and ``total``.
    ``counts``: points left after each stage. ``band_z`` (M,) float32: the raw z of the band
    points in the submap frame (m), for 6-DoF registration.
    """

    points: np.ndarray
    ground: np.ndarray
    band_z: np.ndarray | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)


def validate_points(points: object, config: PreprocessConfig) -> np.ndarray:
    """Finite (N,3) float32 points from ``points`` (N,>=3), or :class:`BadPointCloud`."""
    try:
        array = np.asarray(points)
    except (TypeError, ValueError) as err:
        raise BadPointCloud(f'point cloud is not an array: {err}') from err
    if array.dtype.kind not in 'fiu':
        raise BadPointCloud(f'point cloud must hold real numbers, got dtype {array.dtype!s}')
    if array.ndim != 2 or array.shape[1] < 3:
        raise BadPointCloud(f'point cloud must have shape (N, 3), got {array.shape!r}')
    if len(array) == 0:
        raise BadPointCloud('point cloud is empty (0 points)')
    xyz = np.asarray(array[:, :3], dtype=np.float32)
    # Largest and smallest value first: NaN propagates through both, so finite bounds within
    # max_extent (<= 1e6: no overflow in a row sum) mean every row is finite, and the
    # row-wise check (a pass over the points) is only needed when they are not.
    high, low = float(xyz.max()), float(xyz.min())
    bounded = bool(np.isfinite(high) and np.isfinite(low)) and max(high, -low) <= config.max_extent
    if not bounded:
        # NaN and inf propagate through the sum (a float32 overflow there is absurd anyway).
        with np.errstate(over='ignore', invalid='ignore'):
            finite = np.isfinite(xyz[:, 0] + xyz[:, 1] + xyz[:, 2])
        if not finite.all():
            xyz = xyz[finite]
            logger.debug('dropped %d NaN/inf points', int((~finite).sum()))
    if len(xyz) < config.min_points:
        dropped = len(array) - len(xyz)
        detail = f' ({dropped} NaN/inf dropped)' if dropped else ''
        raise BadPointCloud(
            f'too few points: {len(xyz)} finite of {len(array)}{detail}, '
            f'need min_points={config.min_points!r}'
        )
    if not bounded:
        extent = max(float(xyz.max()), -float(xyz.min()))
        if extent > config.max_extent:
            raise BadPointCloud(
                f'absurd extent: a coordinate of {extent:.6g} m exceeds '
                f'max_extent={config.max_extent!r} m (wrong units or frame?)'
            )
    return xyz


class Preprocessor:
    """The preprocessing stage: ``Preprocessor(config.preprocess).run(points)``."""

    def __init__(self, config: PreprocessConfig | None = None) -> None:
        self.config = config or PreprocessConfig()
        denoise.warm_up()  # the compiled kernels load now, not on the first submap
        height.warm_up()
        ground.warm_up()

    def run(self, points: np.ndarray) -> PreprocessResult:
        """Points (N,3) in the submap frame (sensor at the origin, z up, metres)."""
        config = self.config
        timings: dict[str, float] = {}
        counts: dict[str, int] = {}
        begin = time.perf_counter()

        start = time.perf_counter()
        xyz = validate_points(points, config)
        counts['input'] = len(xyz)
        timings['validate'] = _ms(start)

        start = time.perf_counter()
        x = xyz[:, 0]
        y = xyz[:, 1]
        inside = x * x + y * y <= np.float32(config.crop_radius**2)
        if not inside.all():
            xyz = _rows(xyz, inside)
        counts['crop'] = len(xyz)
        timings['crop'] = _ms(start)
        self._require(len(xyz), f'within crop_radius={config.crop_radius!r} m')

        start = time.perf_counter()
        xyz = remove_outliers(xyz, config.denoise)
        counts['denoise'] = len(xyz)
        timings['denoise'] = _ms(start)
        self._require(len(xyz), 'after denoising')

        segmentation = segment_ground(xyz, config.csf)
        timings.update(segmentation.timings_ms)
        # The ground is ~10% of the points: gathering its indices beats a boolean pass.
        ground = _take_rows(xyz, np.flatnonzero(segmentation.mask))
        counts['csf_candidates'] = segmentation.num_candidates
        counts['ground'] = len(ground)
        if len(ground) < config.min_ground_points:
            raise BadPointCloud(
                f'no ground found: the cloth classified {len(ground)} of {len(xyz)} points as '
                f'ground, need min_ground_points={config.min_ground_points!r}'
            )

        start = time.perf_counter()
        if config.height.method == 'terrain':
            grid = terrain_grid(xyz, ground, config.height, skip=segmentation.mask)
            timings['height'] = _ms(start)
            start = time.perf_counter()
            if grid is None:
                out, band_z, valid, highest = np.zeros((0, 3), xyz.dtype), None, 0, np.nan
            else:
                out, band_z, valid, highest = band_rows(
                    xyz, segmentation.mask, grid, config.h_min, config.h_max
                )
        else:
            above = _rows(xyz, ~segmentation.mask)
            h, valid_rows = heights_exact(above, ground, config.height)
            timings['height'] = _ms(start)
            start = time.perf_counter()
            out, band_z, valid, highest = _band_rows(above, h, valid_rows, config)
        timings['band'] = _ms(start)
        counts['height'] = valid
        counts['band'] = len(out)
        non_ground = len(xyz) - len(ground)
        if non_ground and not valid:
            raise BadPointCloud(
                f'no ground within radius_max={config.height.radius_max!r} m of any of the '
                f'{non_ground} non-ground points'
            )
        if len(out) == 0:
            raise BadPointCloud(
                f'no points between h_min={config.h_min!r} m and h_max={config.h_max!r} m '
                f'above the ground ({valid} non-ground points, highest h = {highest:.3g} m)'
            )
        timings['total'] = _ms(begin)
        return PreprocessResult(
            points=out, ground=ground, band_z=band_z, timings_ms=timings, counts=counts
        )

    def _require(self, count: int, where: str) -> None:
        if count < self.config.min_points:
            raise BadPointCloud(
                f'too few points {where}: {count}, need min_points={self.config.min_points!r}'
            )


def _band_rows(
    above: np.ndarray, h: np.ndarray, valid: np.ndarray, config: PreprocessConfig
) -> tuple[np.ndarray, np.ndarray, int, float]:
    """The band's rows of ``above`` with z replaced by ``h`` (the exact method's selection;
    the terrain method's is :func:`.height.band_rows`), their raw z, the valid count and
    the highest valid h."""
    with np.errstate(invalid='ignore'):
        keep = valid & (h > config.h_min) & (h < config.h_max)
    # Indices once, for the rows and for h (a gather beats a second boolean pass).
    kept = np.flatnonzero(keep)
    out = _take_rows(above, kept)
    band_z = out[:, 2].copy()
    out[:, 2] = h.take(kept)
    highest = float(np.nanmax(h[valid])) if valid.any() else float('nan')
    return out, band_z, int(valid.sum()), highest


def _rows(points: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``points[mask]`` for an (N, C) array.

    A C-contiguous array is viewed as N opaque rows of C values, so the selection copies
    one block per row (~2x faster than ``np.compress`` along axis 0, ~4x faster than 2-D
    boolean indexing); any other layout goes through ``np.compress``.
    """
    if points.ndim == 2 and points.flags.c_contiguous and points.shape[1] > 0:
        row = np.dtype((np.void, points.shape[1] * points.itemsize))
        selected = points.view(row).reshape(-1)[mask]
        return selected.view(points.dtype).reshape(-1, points.shape[1])
    return np.compress(mask, points, axis=0)


def _take_rows(points: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``points[index]`` for an (N, C) array, as opaque rows where C-contiguous."""
    if points.ndim == 2 and points.flags.c_contiguous and points.shape[1] > 0:
        row = np.dtype((np.void, points.shape[1] * points.itemsize))
        selected = points.view(row).reshape(-1).take(index)
        return selected.view(points.dtype).reshape(-1, points.shape[1])
    return points.take(index, axis=0)


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1000.0
