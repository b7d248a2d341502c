"""Ground segmentation with a cloth: the grid cloth (default) or the CSF library (reference).

``method='grid'`` (the default) settles the cloth on CSF's grid as a membrane, all nodes at
once per iteration (:mod:`.cloth`), and classifies every point by CSF's rule at its node;
what follows describes the library, ``method='library'``, which stays the reference the
grid cloth is measured against (``forestlpr bench preprocess``, test/test_ground_grid.py).

The paper uses CSF's standard settings except ``cloth_resolution = 0.3`` (official code:
bSloopSmooth=True, rigidness=3, time_step=0.65, class_threshold=0.5, 500 iterations; the
PyPI binding spells the last field ``interations``). What CSF does, and what this module
keeps of it:

1. a cloth grid of spacing ``r`` is laid over the xy bounding box of the cloud, with a
   two-node border: node (i, j) sits at (xmin - 2r + i r, ymin - 2r + j r);
2. every node takes the height of the *nearest* point (in xy) among the points whose
   rounded cell index ``int((x - x0) / r + 0.5)`` is that node ("rasterisation"); empty nodes
   copy a height along their row or column;
3. the cloth rises from below the lowest point and is simulated (gravity, rigidness,
   collisions against the node heights) until it settles or ``iterations`` are spent;
4. a point is ground when ``|z - cloth(x, y)| < class_threshold``, the cloth bilinearly
   interpolated between the four nodes around the point.

Where the time goes (300k-point forest submap, 60 m across, one thread): the cloth has
~41k nodes whatever the number of points, and each simulation iteration costs ~3-4 ms over
all of them; on the benchmark clouds CSF stops (its 5 mm criterion) after 55-80 iterations,
so the simulation is ~150-300 ms and the points themselves (rasterisation, classification)
only ~20-30 ms. Fewer points therefore buy little, fewer iterations change the result (30
iterations: a handful of the 300k points classified differently), and a coarser cloth is
not the paper's. What this module does:

- ``candidates='lowest'`` (the library's default here): CSF runs on the *lowest* point of
  each cloth cell (the cells of step 2, so every node gets exactly one candidate, ~4% of the
  points) plus the four points that fix the bounding box, so the grid is exactly the one CSF
  builds for the whole cloud. The only difference to CSF on all points is step 2: a node
  takes the height of its cell's lowest point instead of its nearest point, i.e. a point
  more likely to be ground (a trunk or shrub return next to the node no longer lifts the
  cloth). Step 4 is then done here, vectorised, for every point, with CSF's own formula
  against the exported cloth (identical to CSF's classification; tested). A test bounds the
  cloth height difference to CSF on all points under the true ground (median < 4 cm: the
  litter).
- ``threads=1`` (default): the PyPI wheel runs its constraint loop with OpenMP, which races
  (two runs on the same cloud differ by up to ~0.6 m at a node) and spin-waits: on a loaded
  2-core machine a 2-thread CSF call was measured at 0.1-2.6 s. One thread is deterministic
  and steady. CSF's OpenMP calls bind to whichever libgomp was loaded first (torch's, if
  torch came first), so every loaded libgomp is limited for the call and restored after.
- A quirk left alone: CSF only stops early while some node is still movable; if every node
  collides (clean flat ground with nothing on it), all ``iterations`` run (~1.5 s at 60 m).
  Forest clouds always keep a few nodes held up by trunks, so this does not happen there.

Robustness: the C++ code is only called on validated input (finite, at least a few points,
a cloth of at most ``MAX_CLOTH_NODES`` nodes); its progress chatter on stdout is silenced at
the file-descriptor level, under a lock, and fd 1 is always restored.
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import logging
import os
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numba
import numpy as np

from forestlpr_ros.config import CSFConfig
from forestlpr_ros.errors import BadPointCloud

logger = logging.getLogger(__name__)

#: Largest cloth CSF is asked to simulate (each node costs ~250 bytes in the C++ code).
MAX_CLOTH_NODES = 4_000_000
#: CSF's border of cloth nodes around the bounding box (``clothbuffer_d`` in CSF.cpp).
_BORDER = 2

_csf_lock = threading.Lock()


@dataclass(frozen=True)
class Cloth:
    """The settled CSF cloth: node (row j, column i) at (x0 + i r, y0 + j r), height z.

    ``heights`` (H, W) float64, metres, rows along +y, columns along +x (CSF's order).
    """

    x0: float
    y0: float
    resolution: float
    heights: np.ndarray

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Cloth height (float64) at points x, y: CSF's bilinear formula (c2cdist.cpp).

        Points beyond the last node are clamped to the border cell, as nothing of the cloud
        the cloth was built from lies there.
        """
        rows, cols = self.heights.shape
        step = self.resolution
        dx = np.asarray(x, dtype=np.float64) - self.x0
        dy = np.asarray(y, dtype=np.float64) - self.y0
        col = np.clip((dx / step).astype(np.intp), 0, cols - 2)  # int(): truncation, as C++
        row = np.clip((dy / step).astype(np.intp), 0, rows - 2)
        tx = (dx - col * step) / step
        ty = (dy - row * step) / step
        h = self.heights.ravel()
        flat = row * cols + col
        return (
            h[flat] * (1 - tx) * (1 - ty)
            + h[flat + cols] * (1 - tx) * ty
            + h[flat + cols + 1] * tx * ty
            + h[flat + 1] * tx * (1 - ty)
        )


@dataclass
class GroundSegmentation:
    """Result of :func:`segment_ground`: ground mask (N,) bool, the cloth, timings in ms."""

    mask: np.ndarray
    cloth: Cloth
    num_candidates: int
    timings_ms: dict[str, float] = field(default_factory=dict)


def cloth_shape(points: np.ndarray, resolution: float) -> tuple[int, int]:
    """(rows, columns) of the cloth CSF builds for ``points`` (N,3), as in CSF.cpp."""
    x = np.ascontiguousarray(points[:, 0], dtype=np.float64)
    y = np.ascontiguousarray(points[:, 1], dtype=np.float64)
    return _cloth_shape(x.min(), x.max(), y.min(), y.max(), resolution)


def _cloth_shape(
    x_min: float, x_max: float, y_min: float, y_max: float, resolution: float
) -> tuple[int, int]:
    cols = int(np.floor((x_max - x_min) / resolution)) + 2 * _BORDER
    rows = int(np.floor((y_max - y_min) / resolution)) + 2 * _BORDER
    return rows, cols


def ground_candidates(points: np.ndarray, resolution: float) -> np.ndarray:
    """Indices (K,) int64, ascending, of the lowest point of each CSF cloth cell.

    ``points`` (N,3) float. The cells are CSF's rasterisation cells (a point belongs to
    the node ``int((x - x0) / r + 0.5)``, ``x0 = xmin - 2 r``); ties keep the first point.
    The points with the smallest and largest x and y are added so that the candidates'
    bounding box, and with it CSF's grid, is that of the whole cloud.
    """
    # Contiguous float64 columns: CSF's arithmetic, and ufunc.at's fast path.
    x, y, z = _columns(points)
    return _lowest_per_cell(x, y, z, resolution)


def _columns(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z of ``points`` (N,3) as contiguous float64 arrays (N,)."""
    return tuple(np.ascontiguousarray(points[:, axis], dtype=np.float64) for axis in range(3))


def _lowest_per_cell(x: np.ndarray, y: np.ndarray, z: np.ndarray, resolution: float) -> np.ndarray:
    """:func:`ground_candidates` on float64 columns (N,)."""
    x0 = x.min() - _BORDER * resolution
    y0 = y.min() - _BORDER * resolution
    rows, cols = _cloth_shape(x.min(), x.max(), y.min(), y.max(), resolution)
    col = ((x - x0) / resolution + 0.5).astype(np.int64)
    row = ((y - y0) / resolution + 0.5).astype(np.int64)
    cell = row * (cols + 1) + col
    lowest = np.full((rows + 1) * (cols + 1), np.inf)
    np.minimum.at(lowest, cell, z)
    at_min = np.flatnonzero(z == lowest[cell])
    _, first = np.unique(cell[at_min], return_index=True)
    extremes = np.array([x.argmin(), x.argmax(), y.argmin(), y.argmax()], dtype=np.int64)
    return np.union1d(at_min[first], extremes)


class _OpenMPThreads:
    """Set the OpenMP thread count CSF runs with, for the calling thread, and restore it.

    CSF's ``GOMP_parallel`` binds to whichever libgomp the dynamic linker found first: its
    own bundled copy, or another one already loaded into the global scope (torch's, when
    torch was imported first). Every loaded libgomp is therefore set, and each one's previous
    value is restored afterwards so that torch's threads in this thread stay as they were.
    """

    def __init__(self) -> None:
        self._libraries: dict[str, tuple] = {}
        self._modules_seen = -1

    def _refresh(self) -> None:
        if len(sys.modules) == self._modules_seen:
            return
        self._modules_seen = len(sys.modules)
        import CSF

        libs = os.path.join(os.path.dirname(CSF.__file__), 'cloth_simulation_filter.libs')
        paths = set(glob.glob(os.path.join(libs, 'libgomp*.so*'))) | set(
            _loaded_libraries('libgomp')
        )
        for path in sorted(paths - set(self._libraries)):
            try:
                library = ctypes.CDLL(path)
                setter, getter = library.omp_set_num_threads, library.omp_get_max_threads
            except (OSError, AttributeError):
                continue
            setter.argtypes = [ctypes.c_int]
            getter.restype = ctypes.c_int
            self._libraries[path] = (setter, getter)

    @contextlib.contextmanager
    def limit(self, threads: int) -> Iterator[None]:
        self._refresh()
        previous = [(setter, getter()) for setter, getter in self._libraries.values()]
        for setter, _ in previous:
            setter(int(threads))
        try:
            yield
        finally:
            for setter, value in previous:
                setter(value)


_openmp_threads = _OpenMPThreads()


def _loaded_libraries(name: str) -> list[str]:
    """Paths of the shared libraries mapped into this process whose path contains ``name``."""
    try:
        with open('/proc/self/maps') as maps:
            paths = {line.split()[-1] for line in maps if name in line and '/' in line}
    except OSError:
        return []
    return sorted(paths)


@contextlib.contextmanager
def silenced_stdout() -> Iterator[None]:
    """Send file descriptor 1 to /dev/null for the duration (C/C++ code printing to stdout).

    Python's own buffered output is flushed first so nothing of it is lost or reordered;
    fd 1 is restored even when the body raises. Not re-entrant; callers hold ``_csf_lock``.
    """
    try:
        sys.stdout.flush()
    except (AttributeError, ValueError, OSError):
        pass
    try:
        saved = os.dup(1)
    except OSError:  # no fd 1 at all: nothing to silence
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _library_csf(config: CSFConfig):
    """A CSF library instance with ``config``'s settings (the binding spells ``interations``)."""
    import CSF

    csf = CSF.CSF()
    params = csf.params
    params.bSloopSmooth = bool(config.slope_smooth)
    params.cloth_resolution = float(config.cloth_resolution)
    params.rigidness = int(config.rigidness)
    params.time_step = float(config.time_step)
    params.class_threshold = float(config.class_threshold)
    params.interations = int(config.iterations)
    return csf


def simulate_cloth(points: np.ndarray, config: CSFConfig) -> Cloth:
    """Run CSF's cloth simulation on ``points`` (N,3) and return the settled cloth.

    Raises :class:`BadPointCloud` for input the C++ code must not see: fewer than 3 points,
    non-finite values, or a cloth of more than ``MAX_CLOTH_NODES`` nodes.
    """
    xyz = np.ascontiguousarray(points, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) < 3:
        raise BadPointCloud(f'CSF needs at least 3 points (N,3), got shape {xyz.shape!r}')
    if not np.isfinite(xyz).all():
        raise BadPointCloud('CSF input contains NaN or inf coordinates')
    rows, cols = cloth_shape(xyz, config.cloth_resolution)
    if rows * cols > MAX_CLOTH_NODES:
        raise BadPointCloud(
            f'cloud too wide for CSF: a {cols} x {rows} node cloth at '
            f'cloth_resolution={config.cloth_resolution!r} m exceeds {MAX_CLOTH_NODES} nodes '
            '(reduce preprocess.crop_radius)'
        )
    csf = _library_csf(config)
    with _csf_lock, _openmp_threads.limit(config.threads), silenced_stdout():
        csf.setPointCloud(xyz)
        nodes = csf.do_cloth_export()
    nodes = np.fromiter(nodes, dtype=np.float64, count=len(nodes)).reshape(-1, 3)
    if len(nodes) != rows * cols:  # a CSF build with another layout
        raise RuntimeError(f'CSF returned {len(nodes)} cloth nodes, expected {rows} x {cols}')
    heights = nodes[:, 2].reshape(rows, cols)
    return Cloth(
        x0=float(nodes[0, 0]),
        y0=float(nodes[0, 1]),
        resolution=float(config.cloth_resolution),
        heights=heights,
    )


def segment_ground(points: np.ndarray, config: CSFConfig) -> GroundSegmentation:
    """Ground mask (N,) bool for ``points`` (N,3) float, metres, z up (see module doc).

    ``config.method`` chooses the cloth: ``'grid'`` (:mod:`.cloth`) or ``'library'``.
    Timings: ``ground_candidates`` (the lowest points per node), ``csf`` (the cloth),
    ``classify`` (every point against it).
    """
    if config.method == 'grid':
        return _segment_with_grid_cloth(np.asarray(points), config)
    xyz = np.asarray(points)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    x, y, z = _columns(xyz)  # shared by the candidates and the classification
    if config.candidates == 'lowest':
        candidates = _lowest_per_cell(x, y, z, config.cloth_resolution)
        subset = xyz[candidates]
    else:
        subset = xyz
    timings['ground_candidates'] = (time.perf_counter() - start) * 1000
    start = time.perf_counter()
    cloth = simulate_cloth(subset, config)
    timings['csf'] = (time.perf_counter() - start) * 1000
    start = time.perf_counter()
    mask = np.abs(z - cloth.height_at(x, y)) < config.class_threshold
    timings['classify'] = (time.perf_counter() - start) * 1000
    return GroundSegmentation(mask, cloth, len(subset), timings)


def _segment_with_grid_cloth(xyz: np.ndarray, config: CSFConfig) -> GroundSegmentation:
    """The grid cloth on CSF's grid; a point is ground by CSF's rule at its nearest node.

    The nearest node instead of CSF's bilinear blend: one gather per point, and at 0.3 m
    spacing the two differ by at most slope x 0.15 m, far inside the 0.5 m threshold.
    """
    from forestlpr_ros.preprocessing.cloth import lowest_raster, settle

    if xyz.ndim != 2 or xyz.shape[1] < 3 or len(xyz) < 3:
        raise BadPointCloud(
            f'ground segmentation needs at least 3 points (N,3), got {xyz.shape!r}'
        )
    timings: dict[str, float] = {}
    start = time.perf_counter()
    points = np.ascontiguousarray(xyz[:, :3])
    if points.dtype not in (np.float32, np.float64):
        points = points.astype(np.float64)
    x_min, x_max, y_min, y_max = (float(v) for v in _xy_bounds(points))
    step = config.cloth_resolution
    rows, cols = _cloth_shape(x_min, x_max, y_min, y_max, step)
    if rows * cols > MAX_CLOTH_NODES:
        raise BadPointCloud(
            f'cloud too wide for the cloth: a {cols} x {rows} node cloth at '
            f'cloth_resolution={step!r} m exceeds {MAX_CLOTH_NODES} nodes '
            '(reduce preprocess.crop_radius)'
        )
    x0 = x_min - _BORDER * step
    y0 = y_min - _BORDER * step
    lowest, node = lowest_raster(points, x0, y0, (rows, cols), step)
    timings['ground_candidates'] = (time.perf_counter() - start) * 1000
    start = time.perf_counter()
    heights = settle(lowest, config.grid_lift)
    timings['csf'] = (time.perf_counter() - start) * 1000
    start = time.perf_counter()
    mask = _near_cloth(points, heights.ravel(), node, np.float32(config.class_threshold))
    timings['classify'] = (time.perf_counter() - start) * 1000
    cloth = Cloth(x0=x0, y0=y0, resolution=step, heights=heights.astype(np.float64))
    return GroundSegmentation(mask, cloth, int(np.isfinite(lowest).sum()), timings)


@numba.njit(cache=True, nogil=True)
def _xy_bounds(points):
    """x min, x max, y min, y max of (N, >=3) points, in their dtype."""
    x_min = x_max = points[0, 0]
    y_min = y_max = points[0, 1]
    for p in range(1, points.shape[0]):
        x_min = min(x_min, points[p, 0])
        x_max = max(x_max, points[p, 0])
        y_min = min(y_min, points[p, 1])
        y_max = max(y_max, points[p, 1])
    return x_min, x_max, y_min, y_max


@numba.njit(cache=True, nogil=True)
def _near_cloth(points, heights, node, threshold):
    """CSF's rule at each point's node: |z - C| < threshold (in the points' dtype)."""
    mask = np.empty(points.shape[0], np.bool_)
    for p in range(points.shape[0]):
        mask[p] = abs(points[p, 2] - heights[node[p]]) < threshold
    return mask


def warm_up() -> None:
    """Compile (or load from numba's cache) the grid cloth's kernels, float32 and float64."""
    from forestlpr_ros.preprocessing import cloth

    cloth.warm_up()
    for dtype in (np.float32, np.float64):
        points = np.zeros((3, 3), dtype)
        _near_cloth(points, np.zeros(1, np.float32), np.zeros(3, np.int32), np.float32(0.5))
        _xy_bounds(points)
        cloth.lowest_raster(points, -1.0, -1.0, (2, 2), 1.0)


def library_ground_mask(points: np.ndarray, config: CSFConfig) -> np.ndarray:
    """Ground mask (N,) bool of the CSF library's own filtering of every point (reference).

    CSF's settings from ``config`` (``method`` and ``candidates`` ignored), one OpenMP
    thread per ``config.threads``; the library classifies the points itself.
    """
    xyz = np.ascontiguousarray(points, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) < 3 or not np.isfinite(xyz).all():
        raise BadPointCloud(f'CSF needs at least 3 finite points (N,3), got shape {xyz.shape!r}')
    import CSF

    csf = _library_csf(config)
    ground, off_ground = CSF.VecInt(), CSF.VecInt()
    with _csf_lock, _openmp_threads.limit(config.threads), silenced_stdout():
        csf.setPointCloud(xyz)
        csf.do_filtering(ground, off_ground, exportCloth=False)
    mask = np.zeros(len(xyz), dtype=bool)
    mask[np.fromiter(ground, dtype=np.int64, count=len(ground))] = True
    return mask
