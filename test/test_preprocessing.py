"""Preprocessing: heights above a tilted bumpy terrain, CSF as the paper runs it, bad input."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from forestlpr_ros.bench.clouds import GROUND, OUTLIER, Terrain, forest_scene
from forestlpr_ros.config import CSFConfig, DenoiseConfig, HeightConfig, PreprocessConfig
from forestlpr_ros.errors import BadPointCloud
from forestlpr_ros.preprocessing import Preprocessor
from forestlpr_ros.preprocessing.denoise import outlier_mask, voxel_neighbour_counts
from forestlpr_ros.preprocessing.ground import (
    _openmp_threads,
    ground_candidates,
    segment_ground,
    silenced_stdout,
    simulate_cloth,
)
from forestlpr_ros.preprocessing.height import (
    band_rows,
    ground_elevation,
    heights_exact,
    heights_terrain,
    terrain_grid,
)

TERRAIN = Terrain(
    offset=-1.5,
    gradient=(0.08, -0.05),  # ~5 degrees
    amplitudes=(0.25, 0.1),
    wave_vectors=((2 * np.pi / 16, 2 * np.pi / 24), (-2 * np.pi / 14, 2 * np.pi / 18)),
    phases=(0.3, 1.1),
)
POST_XY = np.array([(x, y) for x in (-8.0, 0.0, 8.0) for y in (-8.0, 0.0, 8.0)]) + (0.37, 0.21)
POST_TOP = 5.0


def posts_scene(seed: int = 0, ground_points: int = 20_000):
    """Dense ground on TERRAIN (24 m square) and nine thin vertical posts 0.6-5 m above it."""
    rng = np.random.default_rng(seed)
    ground_xy = rng.uniform(-12, 12, (ground_points, 2))
    ground_z = TERRAIN.height(ground_xy[:, 0], ground_xy[:, 1]) + rng.normal(
        0, 0.005, len(ground_xy)
    )
    posts = []
    for cx, cy in POST_XY:
        angle = rng.uniform(0, 2 * np.pi, 400)
        above = np.concatenate([[0.6, POST_TOP], rng.uniform(0.6, POST_TOP, 398)])
        px, py = cx + 0.05 * np.cos(angle), cy + 0.05 * np.sin(angle)
        posts.append(np.column_stack([px, py, TERRAIN.height(px, py) + above]))
    posts = np.concatenate(posts)
    points = np.concatenate([np.column_stack([ground_xy, ground_z]), posts]).astype(np.float32)
    return points, posts


@pytest.fixture(scope='module')
def forest():
    """A 60 m forest-like scene (fewer points than a real submap to keep tests quick)."""
    return forest_scene(80_000, seed=3)


@pytest.fixture(scope='module')
def forest_ground(forest):
    """(denoised points, library CSF on the lowest points per cell) of the forest scene."""
    config = PreprocessConfig()
    points = forest.points[outlier_mask(forest.points, config.denoise)]
    return points, segment_ground(points, CSFConfig(method='library'))


@pytest.mark.parametrize('method', ['terrain', 'exact'])
def test_posts_on_tilted_bumpy_terrain_get_their_true_height(method):
    points, posts = posts_scene()
    config = PreprocessConfig(height=HeightConfig(method=method))
    result = Preprocessor(config).run(points)
    out = result.points.astype(np.float64)
    # Every output point is a post point (the ground is flat noise-free terrain samples).
    distance, index = cKDTree(posts[:, :2]).query(out[:, :2])
    assert distance.max() < 1e-4
    true_height = posts[index, 2] - TERRAIN.height(posts[index, 0], posts[index, 1])
    # h - (z - terrain) is where each post's base (z = terrain) lands: at 0 within 5 cm.
    offset = out[:, 2] - true_height
    assert np.abs(offset).max() < 0.05
    assert abs(float(np.median(offset))) < 0.01
    # The raw z of each band point is carried along unchanged, for 6-DoF registration.
    assert result.band_z.shape == (len(out),)
    np.testing.assert_allclose(result.band_z, posts[index, 2], atol=1e-5)
    # Tops at 5 m, all nine posts present in the 1-6 m band with ~(5 - 1) / 4.4 of their points.
    for cx, cy in POST_XY:
        on_post = np.hypot(out[:, 0] - cx, out[:, 1] - cy) < 0.1
        assert abs(out[on_post, 2].max() - POST_TOP) < 0.05
        assert 320 <= on_post.sum() <= 400
    # The ground is terrain samples only (a few sparse edge ones fall to denoising).
    assert 19_500 <= result.counts['ground'] <= 20_000
    ground = result.ground.astype(np.float64)
    assert np.abs(ground[:, 2] - TERRAIN.height(ground[:, 0], ground[:, 1])).max() < 0.05


def test_terrain_method_error_is_bounded_against_the_exact_formula(forest_ground):
    points, segmentation = forest_ground
    ground = points[segmentation.mask]
    above = points[~segmentation.mask]
    sample = above[np.random.default_rng(0).choice(len(above), 2000, replace=False)]
    config = HeightConfig()
    exact, exact_valid = heights_exact(sample, ground, config)
    approx, approx_valid = heights_terrain(sample, ground, config)
    assert exact_valid.mean() > 0.99 and (approx_valid == exact_valid).mean() > 0.99
    both = exact_valid & approx_valid & (exact > 1.0) & (exact < 6.0)
    error = np.abs(approx - exact)[both]
    assert both.sum() > 1000
    assert np.median(error) < 0.06
    assert np.percentile(error, 95) < 0.2
    assert error.max() < 1.0


def test_ground_elevation_radius_grows_and_gives_up_at_radius_max():
    ground = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 3.0]])
    config = HeightConfig()  # R = 3, dR = 1, Rmax = 10
    query = np.array([[0.25, 0.0], [5.0, 0.0], [6.6, 0.0], [10.49, 0.0], [10.6, 0.0], [0, 0]])
    elevation, valid = ground_elevation(query, ground, config)
    assert valid.tolist() == [True, True, True, True, False, True]
    assert elevation[0] == pytest.approx(2.0)  # equidistant: the plain mean
    # 5 m from the first point, 4.5 m from the second: R grows to 5 m, which (d < R) only
    # the second is inside.
    assert elevation[1] == pytest.approx(3.0)
    # 6.6 and 6.1 m away: R = 7 m holds both, weighted by 1 / d^2.
    w0, w1 = 1 / 6.6**2, 1 / 6.1**2
    assert elevation[2] == pytest.approx((w0 * 1 + w1 * 3) / (w0 + w1))
    assert elevation[3] == pytest.approx(3.0)  # 9.99 m: the last radius, R_max = 10 m
    assert np.isnan(elevation[4])
    # d = 0 is guarded: the coincident ground point dominates instead of a division by zero.
    assert elevation[5] == pytest.approx(1.0, abs=1e-5)


def test_lowest_candidates_agree_with_csf_on_all_points(forest, forest_ground):
    points, lowest = forest_ground
    full = segment_ground(points, CSFConfig(method='library', candidates='all'))
    assert lowest.num_candidates < len(points) / 4
    assert lowest.cloth.heights.shape == full.cloth.heights.shape
    assert (lowest.cloth.x0, lowest.cloth.y0) == (full.cloth.x0, full.cloth.y0)
    # Ground height (the cloth) under the true ground points.
    labels = forest.labels[outlier_mask(forest.points, PreprocessConfig().denoise)]
    true_ground = points[labels == GROUND]
    x, y = true_ground[:, 0], true_ground[:, 1]
    difference = np.abs(lowest.cloth.height_at(x, y) - full.cloth.height_at(x, y))
    # The lowest point of a cell is a few cm (the litter) under the one nearest the node.
    assert np.median(difference) < 0.04
    assert np.percentile(difference, 95) < 0.2
    # Both find (nearly) all of the true ground, and agree on >97% of all points.
    assert lowest.mask[labels == GROUND].mean() > 0.97
    assert full.mask[labels == GROUND].mean() > 0.97
    assert (lowest.mask == full.mask).mean() > 0.97


def test_own_classification_is_csfs(forest):
    import CSF

    points = forest.points[:20_000].astype(np.float64)
    config = CSFConfig(method='library', candidates='all')
    ours = segment_ground(points, config).mask
    csf = CSF.CSF()
    csf.params.cloth_resolution = config.cloth_resolution
    csf.params.bSloopSmooth = config.slope_smooth
    csf.params.rigidness = config.rigidness
    csf.params.time_step = config.time_step
    csf.params.class_threshold = config.class_threshold
    csf.params.interations = config.iterations
    ground, off_ground = CSF.VecInt(), CSF.VecInt()
    with _openmp_threads.limit(1), silenced_stdout():
        csf.setPointCloud(points)
        csf.do_filtering(ground, off_ground, False)
    theirs = np.zeros(len(points), dtype=bool)
    theirs[np.asarray(list(ground), dtype=np.int64)] = True
    # With one OpenMP thread the cloth is deterministic, so the masks agree point by point.
    np.testing.assert_array_equal(ours, theirs)


def test_csf_is_deterministic_and_silent(capfd, forest):
    # torch's own libgomp, loaded first, is the one CSF's OpenMP calls bind to: still 1 thread.
    import torch

    threads = torch.get_num_threads()
    points = forest.points[:20_000]
    print('before')
    first = simulate_cloth(points, CSFConfig())
    second = simulate_cloth(points, CSFConfig())
    print('after')
    np.testing.assert_array_equal(first.heights, second.heights)
    assert torch.get_num_threads() == threads  # torch's setting is restored
    captured = capfd.readouterr()
    assert captured.out == 'before\nafter\n'  # no "[0] Configuring terrain..." from C++
    assert 'Configuring' not in captured.err


def test_ground_candidates_are_the_lowest_point_of_each_cloth_cell():
    rng = np.random.default_rng(1)
    points = rng.uniform([-3, -3, 0], [3, 3, 2], (3000, 3))
    chosen = ground_candidates(points, 0.3)
    x0, y0 = points[:, 0].min() - 0.6, points[:, 1].min() - 0.6
    cell = np.stack(
        [
            ((points[:, 0] - x0) / 0.3 + 0.5).astype(int),
            ((points[:, 1] - y0) / 0.3 + 0.5).astype(int),
        ],
        axis=1,
    )
    lowest = {}
    for index, key in enumerate(map(tuple, cell)):
        if key not in lowest or points[index, 2] < points[lowest[key], 2]:
            lowest[key] = index
    extremes = {
        points[:, 0].argmin(),
        points[:, 0].argmax(),
        points[:, 1].argmin(),
        points[:, 1].argmax(),
    }
    assert set(chosen.tolist()) == set(lowest.values()) | extremes


def test_voxel_counts_match_brute_force():
    rng = np.random.default_rng(2)
    points = rng.uniform(0, 4, (1500, 3))
    counts = voxel_neighbour_counts(points, 0.5)
    cells = np.floor((points - points.min(0)) / 0.5).astype(int)
    brute = (np.abs(cells[:, None, :] - cells[None, :, :]).max(axis=2) <= 1).sum(axis=1) - 1
    np.testing.assert_array_equal(counts, brute)


def test_voxel_counts_on_a_forest_equal_a_count_over_sorted_cells():
    """The dense grid and its box sums against 27 look-ups in the sorted occupied cells."""
    points = forest_scene(80_000, seed=5).points  # float32, as the pipeline passes them
    counts = voxel_neighbour_counts(points, 0.5)
    xyz = points.astype(np.float64)
    cells = ((xyz - xyz.min(axis=0)) * 2.0).astype(np.int64)
    keys = (cells[:, 0] * 4096 + cells[:, 1]) * 4096 + cells[:, 2]
    occupied, inverse, per_cell = np.unique(keys, return_inverse=True, return_counts=True)
    block = np.zeros(len(occupied), dtype=np.int64)
    for offset in np.ndindex(3, 3, 3):
        di, dj, dk = np.array(offset) - 1
        wanted = occupied + (di * 4096 + dj) * 4096 + dk
        where = np.minimum(np.searchsorted(occupied, wanted), len(occupied) - 1)
        hit = occupied[where] == wanted
        block[hit] += per_cell[where[hit]]
    np.testing.assert_array_equal(counts, block[inverse] - 1)


def test_voxel_counts_sorted_fallback_equals_the_dense_grid(monkeypatch):
    from forestlpr_ros.preprocessing import denoise

    points = forest_scene(30_000, seed=6).points
    dense = voxel_neighbour_counts(points, 0.5)
    dense_mask = outlier_mask(points, DenoiseConfig())
    monkeypatch.setattr(denoise, '_MAX_CELLS', 0)
    np.testing.assert_array_equal(voxel_neighbour_counts(points, 0.5), dense)
    np.testing.assert_array_equal(outlier_mask(points, DenoiseConfig()), dense_mask)


def test_row_selection_and_validation_fast_paths_keep_the_same_rows():
    from forestlpr_ros.preprocessing.pipeline import _rows, _take_rows, validate_points

    rng = np.random.default_rng(4)
    points = rng.normal(0, 10, (5000, 4)).astype(np.float32)
    mask = rng.random(5000) < 0.6
    for array in (points, points[:, :3], np.ascontiguousarray(points[:, :3]), points[:0]):
        selected = _rows(array, mask[: len(array)])
        np.testing.assert_array_equal(selected, array[mask[: len(array)]])
        assert selected.dtype == array.dtype and selected.flags.c_contiguous
        taken = _take_rows(array, np.flatnonzero(mask[: len(array)]))
        np.testing.assert_array_equal(taken, selected)
        assert taken.dtype == array.dtype and taken.flags.c_contiguous
    config = PreprocessConfig()
    np.testing.assert_array_equal(validate_points(points, config), points[:, :3])
    overflowing = points.copy()
    overflowing[7, :3] = 3e38  # finite values whose row sum overflows: dropped as before
    np.testing.assert_array_equal(
        validate_points(overflowing, config), np.delete(points[:, :3], 7, axis=0)
    )
    overflowing[8, 0] = 2001.0  # beyond max_extent
    with pytest.raises(BadPointCloud, match='absurd extent'):
        validate_points(overflowing, config)


@pytest.mark.parametrize('num_points', [30_000, 80_000])
def test_voxel_denoising_agrees_with_exact_statistical_outlier_removal(num_points):
    scene = forest_scene(num_points, seed=3)
    voxel = outlier_mask(scene.points, DenoiseConfig(method='voxel'))
    exact = outlier_mask(scene.points, DenoiseConfig(method='statistical'))
    assert (voxel == exact).mean() > 0.985
    outliers = scene.labels == OUTLIER
    for keep in (voxel, exact):
        assert (~keep[outliers]).mean() > 0.85  # planted isolated points caught
        assert (~keep[~outliers]).mean() < 0.03  # forest kept, sparse as it is


def test_nan_rows_are_dropped_and_far_points_cropped():
    points, _ = posts_scene(ground_points=8000)
    noisy = np.concatenate([points, np.full((500, 3), np.nan), [[np.inf, 0, 0]], [[40, 0, 3]]])
    result = Preprocessor().run(noisy.astype(np.float32))
    assert result.counts['input'] == len(points) + 1  # NaN/inf rows gone, the far point kept
    assert result.counts['crop'] == len(points)  # x = 40 m is beyond crop_radius = 30 m
    assert np.isfinite(result.points).all() and result.points.dtype == np.float32
    assert (result.points[:, 2] > 1.0).all() and (result.points[:, 2] < 6.0).all()
    assert set(result.timings_ms) >= {'validate', 'crop', 'denoise', 'csf', 'height', 'total'}


def _ground_only(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-10, 10, (n, 2))
    return np.column_stack([xy, TERRAIN.height(xy[:, 0], xy[:, 1])])


def _canopy_over_ground():
    rng = np.random.default_rng(4)
    xy = rng.uniform(-10, 10, (2000, 2))
    canopy = np.column_stack([xy, TERRAIN.height(xy[:, 0], xy[:, 1]) + rng.uniform(8, 15, 2000)])
    return np.concatenate([_ground_only(), canopy])


def _posts_far_from_ground():
    # A ground patch at x > 18 m and posts 40 m away, floating 3 m above the patch level:
    # the cloth stays low under them, so they are non-ground with no ground within 10 m.
    rng = np.random.default_rng(5)
    patch = np.column_stack([rng.uniform([18, -5], [24, 5], (3000, 2)), np.zeros(3000)])
    posts = []
    for y in (-3.0, 0.0, 3.0):
        z = rng.uniform(3.0, 6.0, 300)
        posts.append(np.column_stack([np.full(300, -20.0), np.full(300, y), z]))
    return np.concatenate([patch, *posts])


@pytest.mark.parametrize(
    ('points', 'overrides', 'match'),
    [
        (np.zeros((0, 3)), {}, 'empty'),
        (np.zeros((50, 3)), {}, 'too few points: 50'),
        (np.full((500, 3), np.nan), {}, r'0 finite of 500 \(500 NaN/inf dropped\)'),
        (np.full((500, 3), np.inf), {}, 'NaN/inf'),
        (np.zeros((500, 2)), {}, r'shape \(N, 3\)'),
        (np.array([['a', 'b', 'c']] * 200), {}, 'real numbers'),
        (np.concatenate([_ground_only(), [[0, 0, 1e6]]]), {}, 'absurd extent'),
        (_ground_only() + [100, 0, 0], {}, 'within crop_radius'),
        (
            _ground_only(),
            {'csf': CSFConfig(method='library', class_threshold=1e-9)},
            'no ground found',
        ),
        (_ground_only(), {'min_ground_points': 10**6}, 'no ground found'),
        (_canopy_over_ground(), {}, 'no points between h_min=1.0 m and h_max=6.0 m'),
        (_ground_only(), {}, 'no points between'),
        (_posts_far_from_ground(), {}, 'no ground within radius_max=10.0 m'),
    ],
    ids=[
        'empty',
        'too-few',
        'all-nan',
        'all-inf',
        'bad-shape',
        'strings',
        'absurd-extent',
        'nothing-within-crop',
        'no-ground',
        'too-little-ground',
        'all-above-6m',
        'only-ground',
        'no-ground-within-rmax',
    ],
)
def test_bad_input_raises_bad_point_cloud(points, overrides, match):
    config = PreprocessConfig(**overrides)
    with pytest.raises(BadPointCloud, match=match):
        Preprocessor(config).run(points)


def test_too_wide_cloud_is_refused_before_csf():
    config = CSFConfig()
    points = np.array([[0, 0, 0], [1000, 0, 0], [0, 1000, 0], [5, 5, 1]], dtype=np.float64)
    with pytest.raises(BadPointCloud, match='too wide for CSF'):
        simulate_cloth(points, config)


@pytest.mark.parametrize(
    'low, high', [(-4.0, 4.0), (-9.9, -3.0), (2.0, 9.9)], ids=['middle', 'low-edge', 'high-edge']
)
def test_terrain_grid_fft_sums_equal_the_formula_on_ground_bins(low, high):
    """The folded circular FFT sums, also with ground up to the grid's edges (no margin)."""
    from forestlpr_ros.preprocessing.height import (
        GROUND_BINS_PER_CELL,
        _fine_ground_grid,
        _grid_elevation,
    )

    rng = np.random.default_rng(7)
    ground = np.column_stack([rng.uniform(low, high, (600, 2)), rng.normal(0, 0.3, 600)])
    config = HeightConfig()
    origin, shape = (-20, -20), (40, 40)  # centres at (i + 0.5) 0.5 m, i = -20 .. 19
    needed = np.ones(shape, dtype=bool)
    grid, valid = _grid_elevation(ground, origin, shape, needed, config)
    # The same weighted mean, directly over the occupied bins (at their centres).
    step = config.terrain_cell / GROUND_BINS_PER_CELL
    mass, z_sum = _fine_ground_grid(ground, origin, shape, step)
    bin_j, bin_i = np.nonzero(mass)
    bx = (bin_i + origin[0] * GROUND_BINS_PER_CELL + 0.5) * step
    by = (bin_j + origin[1] * GROUND_BINS_PER_CELL + 0.5) * step
    centre = (np.arange(40) - 20 + 0.5) * 0.5
    cx, cy = np.meshgrid(centre, centre)
    d2 = (cx.ravel()[:, None] - bx) ** 2 + (cy.ravel()[:, None] - by) ** 2
    w = np.where(d2 < 9.0, 1 / d2, 0.0)
    near = w.sum(axis=1) > 0
    expected = (w @ z_sum[bin_j, bin_i]) / np.where(near, w @ mass[bin_j, bin_i], 1)
    got = grid.ravel()
    np.testing.assert_allclose(got[near], expected[near], atol=1e-9)
    # Centres beyond R grow the radius (up to 10 m): the formula with radius growth on the
    # bins (KD-tree); with ground at an edge, the far corners have none within 10 m.
    bins = np.column_stack([bx, by, z_sum[bin_j, bin_i] / mass[bin_j, bin_i]])
    centres = np.column_stack([cx.ravel(), cy.ravel()])[~near]
    far, far_valid = ground_elevation(centres, bins, config, mass[bin_j, bin_i])
    np.testing.assert_array_equal(valid.ravel()[~near] > 0, far_valid)
    np.testing.assert_allclose(got[~near][far_valid], far[far_valid], atol=1e-9)
    assert far_valid.sum() > 100 and far_valid.all() == ((low, high) == (-4.0, 4.0))


def test_terrain_grid_far_centres_equal_the_kd_tree_formula_on_ground_bins():
    """Centres with no ground within R: the ring sums equal the KD-tree radius growth."""
    from forestlpr_ros.preprocessing.height import (
        GROUND_BINS_PER_CELL,
        _fine_ground_grid,
        _grid_elevation,
    )

    rng = np.random.default_rng(11)
    # Two ground patches with a gap between them, and a grid reaching well beyond both.
    ground = np.concatenate(
        [
            np.column_stack([rng.uniform(-6, -2, (400, 2)), rng.normal(0.5, 0.3, 400)]),
            np.column_stack([rng.uniform(5, 7, (150, 2)), rng.normal(-0.4, 0.2, 150)]),
        ]
    )
    config = HeightConfig()
    origin, shape = (-40, -40), (80, 80)  # centres from -19.75 m to 19.75 m
    needed = np.ones(shape, dtype=bool)
    grid, valid = _grid_elevation(ground, origin, shape, needed, config)
    step = config.terrain_cell / GROUND_BINS_PER_CELL
    mass, z_sum = _fine_ground_grid(ground, origin, shape, step)
    bin_j, bin_i = np.nonzero(mass)
    bins = np.column_stack(
        [
            (bin_i + origin[0] * GROUND_BINS_PER_CELL + 0.5) * step,
            (bin_j + origin[1] * GROUND_BINS_PER_CELL + 0.5) * step,
            z_sum[bin_j, bin_i] / mass[bin_j, bin_i],
        ]
    )
    centre = (np.arange(80) - 40 + 0.5) * 0.5
    cx, cy = np.meshgrid(centre, centre)
    centres = np.column_stack([cx.ravel(), cy.ravel()])
    nearest, _ = cKDTree(bins[:, :2]).query(centres)
    far = nearest >= config.radius
    expected, expected_valid = ground_elevation(centres[far], bins, config, mass[bin_j, bin_i])
    assert far.sum() > 1000 and expected_valid.any() and not expected_valid.all()
    np.testing.assert_array_equal(valid.ravel()[far] > 0, expected_valid)
    np.testing.assert_allclose(
        grid.ravel()[far][expected_valid], expected[expected_valid], atol=1e-9
    )


@pytest.mark.parametrize('dtype', [np.float32, np.float64])
def test_band_rows_are_the_terrain_heights_selected(dtype):
    """The pipeline's one-pass band (heights of the non-ground rows and the selection) is
    heights_terrain on those rows, then h_min < h < h_max, on ground with gaps (centres
    without ground, renormalised stencils, dropped points)."""
    rng = np.random.default_rng(7)
    points = rng.uniform(-30, 30, (40_000, 3))
    points[:, 2] = rng.uniform(-0.5, 8, len(points))
    is_ground = rng.random(len(points)) < 0.05
    is_ground &= (points[:, 0] < 5) | (np.abs(points[:, 1]) < 3)  # bare patches beyond
    points[is_ground, 2] = rng.normal(0, 0.2, int(is_ground.sum()))
    points = points.astype(dtype)
    ground, config = points[is_ground], HeightConfig()
    grid = terrain_grid(points, ground, config, skip=is_ground)
    band, raw_z, valid, highest = band_rows(points, is_ground, grid, 1.0, 6.0)
    h, ok = heights_terrain(points[~is_ground], ground, config)
    keep = ok & (h > np.float32(1.0)) & (h < np.float32(6.0))
    assert 0 < keep.sum() < ok.sum() < len(h)  # some dropped, some outside the band
    expected = points[~is_ground][keep]
    np.testing.assert_array_equal(raw_z, expected[:, 2])
    expected[:, 2] = h[keep]
    np.testing.assert_array_equal(band, expected)
    assert band.dtype == dtype and valid == ok.sum() and highest == np.nanmax(h[ok])
