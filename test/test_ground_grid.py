"""The grid cloth against the CSF library on forests over known terrain, and its edge cases."""

import numpy as np
import pytest

from forestlpr_ros.bench.clouds import GROUND, forest_scene
from forestlpr_ros.config import CSFConfig, PreprocessConfig
from forestlpr_ros.errors import BadPointCloud
from forestlpr_ros.preprocessing import Preprocessor
from forestlpr_ros.preprocessing import cloth as cloth_module
from forestlpr_ros.preprocessing.cloth import settle
from forestlpr_ros.preprocessing.ground import library_ground_mask, segment_ground
from forestlpr_ros.preprocessing.height import normalise_heights

SENSOR_HEIGHT = 1.5


class Flat:
    def height(self, x, y):
        return np.full(np.shape(x), -SENSOR_HEIGHT)


class Slope:
    """A plane rising at ``degrees`` along a diagonal direction."""

    def __init__(self, degrees: float):
        self.gradient = np.tan(np.radians(degrees))

    def height(self, x, y):
        return -SENSOR_HEIGHT + self.gradient * (0.8 * np.asarray(x) + 0.6 * np.asarray(y))


class Ditch:
    """A 1 m deep, ~2.5 m wide ditch crossing the submap 4 m from the sensor."""

    def height(self, x, y):
        x, y = np.asarray(x), np.asarray(y)
        across = 0.8 * x - 0.6 * y - 4.0
        return -SENSOR_HEIGHT - np.exp(-((across / 1.2) ** 2)) + 0.03 * x


class Boulders:
    """Sixty dome-shaped boulders, 0.5-1.5 m in radius and 0.4-1 m high, on flat ground."""

    def __init__(self, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.centres = rng.uniform(-28, 28, (60, 2))
        self.radii = rng.uniform(0.5, 1.5, 60)
        self.heights = rng.uniform(0.4, 1.0, 60)

    def height(self, x, y):
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        z = np.full(x.shape, -SENSOR_HEIGHT)
        for (cx, cy), radius, top in zip(self.centres, self.radii, self.heights):
            dome = np.clip(1 - ((x - cx) ** 2 + (y - cy) ** 2) / radius**2, 0, None) ** 0.5
            z = np.maximum(z, -SENSOR_HEIGHT + top * dome)
        return z


def ground_errors(scene, config: PreprocessConfig):
    """|elevation - true terrain| at the band's points: ours, and on the library's ground."""
    result = Preprocessor(config).run(scene.points)
    band = result.points
    truth = scene.terrain.height(band[:, 0], band[:, 1])
    ours = np.abs(result.band_z - band[:, 2] - truth)
    reference_ground = library_ground_mask(scene.points, CSFConfig(method='library'))
    raw = np.column_stack([band[:, :2], result.band_z])
    h, valid = normalise_heights(raw, scene.points[reference_ground], config.height)
    reference = np.abs(result.band_z[valid] - h[valid] - truth[valid])
    return ours, reference


@pytest.mark.parametrize(
    'terrain', [Flat(), Slope(30.0), Ditch(), Boulders(), None], ids=lambda t: type(t).__name__
)
def test_grid_cloth_grounds_heights_as_well_as_the_csf_library(terrain):
    scene = forest_scene(60_000, seed=5, terrain=terrain)
    ours, reference = ground_errors(scene, PreprocessConfig())
    # The quality gate: median at most 2 cm, p90 at most 5 cm above the reference's.
    assert np.median(ours) <= np.median(reference) + 0.02
    assert np.percentile(ours, 90) <= np.percentile(reference, 90) + 0.05


def test_grid_cloth_finds_the_true_ground_points():
    scene = forest_scene(60_000, seed=6)
    segmentation = segment_ground(scene.points, CSFConfig())
    truth = scene.labels == GROUND
    recall = (segmentation.mask & truth).sum() / truth.sum()
    library = library_ground_mask(scene.points, CSFConfig(method='library'))
    library_recall = (library & truth).sum() / truth.sum()
    assert recall > 0.97 and recall >= library_recall - 0.01

    # Few high points count as ground (the far, sparse edge), no more than the library's.
    def high_fraction(mask):
        found = scene.points[mask]
        offset = found[:, 2] - scene.terrain.height(found[:, 0], found[:, 1])
        return (offset > 0.7).mean()

    assert high_fraction(segmentation.mask) < min(0.03, high_fraction(library) + 0.005)
    assert set(segmentation.timings_ms) == {'ground_candidates', 'csf', 'classify'}


def test_membrane_rests_on_the_ground_and_spans_a_trunk():
    lowest = np.zeros((120, 90), dtype=np.float32)
    lowest[40:43, 50:53] = 4.0  # a trunk 0.9 m across whose lowest return is 4 m up
    lowest[80:90, 10:20] = np.inf  # a shadow without points
    cloth = settle(lowest, lift=0.005)
    assert cloth.shape == lowest.shape and cloth.dtype == np.float32
    assert np.abs(cloth[lowest == 0]).max() < 1e-3
    assert 0 <= cloth[40:43, 50:53].max() < 0.05
    assert np.abs(cloth[80:90, 10:20]).max() < 0.5


def test_membrane_follows_a_slope_and_rejects_an_empty_raster():
    rows, cols = np.mgrid[0:100, 0:140]
    plane = (0.3 * 0.5 * cols + 0.3 * 0.2 * rows).astype(np.float32)  # ~27 degrees
    assert np.abs(settle(plane, lift=0.005) - plane).max() < 0.02
    with pytest.raises(ValueError, match='no point'):
        settle(np.full((10, 10), np.inf, dtype=np.float32), lift=0.005)


def test_grid_ground_rejects_too_few_points_and_too_wide_a_cloud():
    with pytest.raises(BadPointCloud, match='at least 3 points'):
        segment_ground(np.zeros((2, 3), dtype=np.float32), CSFConfig())
    wide = np.array([[0, 0, 0], [1500, 1500, 0], [3, 1, 0]], dtype=np.float32)
    with pytest.raises(BadPointCloud, match='too wide'):
        segment_ground(wide, CSFConfig())


def test_library_method_stays_selectable():
    scene = forest_scene(30_000, seed=7)
    grid = Preprocessor(PreprocessConfig()).run(scene.points)
    library = Preprocessor(PreprocessConfig(csf=CSFConfig(method='library'))).run(scene.points)
    assert abs(grid.counts['band'] - library.counts['band']) < 0.03 * library.counts['band']
    with pytest.raises(Exception, match="csf.method must be 'grid' or 'library'"):
        CSFConfig(method='cloth')


def _relax_two_dimensional(cloth, obstacle, lift, iterations):
    """The membrane's Jacobi iterations written on 2-D numpy views (the formulation before
    the compiled one in cloth._relax): the reference the faster code must equal bit for bit."""
    rows, cols = cloth.shape
    if rows < 2 or cols < 2:
        return cloth
    padded = np.empty((rows + 2, cols + 2), dtype=np.float32)
    inner = padded[1:-1, 1:-1]
    inner[...] = cloth
    for iteration in range(iterations):
        padded[0, 1:-1] = 2 * padded[1, 1:-1] - padded[2, 1:-1]
        padded[-1, 1:-1] = 2 * padded[-2, 1:-1] - padded[-3, 1:-1]
        padded[1:-1, 0] = 2 * padded[1:-1, 1] - padded[1:-1, 2]
        padded[1:-1, -1] = 2 * padded[1:-1, -2] - padded[1:-1, -3]
        neighbours = padded[:-2, 1:-1] + padded[2:, 1:-1]
        neighbours += padded[1:-1, :-2]
        neighbours += padded[1:-1, 2:]
        neighbours *= np.float32(0.25)
        neighbours += np.float32(lift)
        np.minimum(neighbours, obstacle, out=neighbours)
        moved = float(np.abs(neighbours - inner).max())
        inner[...] = neighbours
        if iteration % 8 == 7 and moved < cloth_module.TOLERANCE:
            break
    return inner.copy()


@pytest.mark.parametrize('shape', [(2, 2), (2, 7), (3, 3), (4, 9), (5, 4), (37, 23), (120, 97)])
def test_membrane_iterations_equal_the_two_dimensional_formulation(shape):
    rng = np.random.default_rng(sum(shape))
    obstacle = rng.normal(0, 0.5, shape).astype(np.float32)
    start = obstacle - np.float32(1.0)
    for iterations in (1, 7, 8, 48):
        np.testing.assert_array_equal(
            cloth_module._relax(start, obstacle, 0.01, iterations),
            _relax_two_dimensional(start, obstacle, 0.01, iterations),
        )


def test_settled_forest_cloth_equals_the_two_dimensional_formulation(monkeypatch):
    points = forest_scene(60_000, seed=4).points
    x, y, z = (points[:, axis] for axis in range(3))
    step = CSFConfig().cloth_resolution
    x0, y0 = float(x.min()) - 2 * step, float(y.min()) - 2 * step
    shape = (
        int((float(y.max()) - float(y.min())) / step) + 4,
        int((float(x.max()) - float(x.min())) / step) + 4,
    )
    lowest, _ = cloth_module.lowest_raster(points, x0, y0, shape, step)
    fast = settle(lowest, CSFConfig().grid_lift)
    monkeypatch.setattr(cloth_module, '_relax', _relax_two_dimensional)
    np.testing.assert_array_equal(fast, settle(lowest, CSFConfig().grid_lift))


@pytest.mark.parametrize('shape', [(1, 1), (2, 3), (5, 4), (7, 9), (40, 41)])
def test_pyramid_steps_equal_their_array_formulations(shape):
    rng = np.random.default_rng(sum(shape))
    grid = rng.normal(size=shape).astype(np.float32)
    grid[rng.random(shape) < 0.3] = np.inf
    rows, cols = shape
    padded = np.full((rows + rows % 2, cols + cols % 2), np.inf, dtype=np.float32)
    padded[:rows, :cols] = grid
    pooled = padded.reshape(padded.shape[0] // 2, 2, padded.shape[1] // 2, 2).min(axis=(1, 3))
    np.testing.assert_array_equal(cloth_module._min_pool(grid), pooled)
    fine = np.repeat(np.repeat(pooled, 2, axis=0), 2, axis=1)[:rows, :cols]
    np.testing.assert_array_equal(cloth_module._upsample(pooled, rows, cols), fine)


@pytest.mark.parametrize('dtype', [np.float32, np.float64])
def test_raster_and_classification_equal_their_array_formulations(dtype):
    points = forest_scene(60_000, seed=5).points.astype(dtype)
    x, y, z = (np.ascontiguousarray(points[:, axis]) for axis in range(3))
    step = CSFConfig().cloth_resolution
    x0, y0 = float(x.min()) - 2 * step, float(y.min()) - 2 * step
    shape = (int((float(y.max()) - y0) / step) + 2, int((float(x.max()) - x0) / step) + 2)
    lowest, node = cloth_module.lowest_raster(points, x0, y0, shape, step)

    def node_index(values, origin, count):
        scaled = np.subtract(values, origin)
        scaled *= 1.0 / step
        scaled += 0.5
        return np.clip(scaled.astype(np.int32), 0, count - 1)

    expected_node = node_index(y, y0, shape[0]) * shape[1] + node_index(x, x0, shape[1])
    expected = np.full(shape[0] * shape[1], np.inf, dtype=np.float32)
    np.minimum.at(expected, expected_node, z.astype(np.float32))
    np.testing.assert_array_equal(node, expected_node)
    np.testing.assert_array_equal(lowest.ravel(), expected)
    cloth = settle(lowest, CSFConfig().grid_lift)
    threshold = np.float32(CSFConfig().class_threshold)
    mask = np.abs(z - cloth.ravel().take(node)) < threshold
    np.testing.assert_array_equal(segment_ground(points, CSFConfig()).mask, mask)
