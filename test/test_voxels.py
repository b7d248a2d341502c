"""The compiled voxel kernels against scipy's KD-tree: the same neighbours, the same
distances, the same conventions where nothing lies within the bound."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from forestlpr_ros.loop_closure.voxels import (
    MAX_CELLS,
    NeighbourGrid,
    _knn,
    least_variance_directions,
)


@pytest.fixture(scope='module')
def trunks_and_queries():
    """Clustered points as a submap's (trunks and ground; voxel-thinned density), and
    queries near them, far from them and outside their box."""
    from forestlpr_ros.bench.clouds import forest_scene

    rng = np.random.default_rng(3)
    points = forest_scene(30_000, seed=3).points.astype(np.float64)
    points = points[rng.choice(len(points), 8_000, replace=False)]
    near = points[rng.choice(len(points), 1_500)] + rng.normal(0, 0.05, (1_500, 3))
    spread = points[rng.choice(len(points), 1_500)] + rng.normal(0, 0.6, (1_500, 3))
    outside = points.max(axis=0) + rng.uniform(0.0, 2.0, (200, 3))
    return points, np.concatenate([near, spread, outside])


@pytest.mark.parametrize('cell', [0.25, 0.5, 1.0])
@pytest.mark.parametrize('k, bound', [(1, 1.0), (1, 0.3), (12, 1.0), (5, 0.4), (1, 4.0)])
def test_neighbours_equal_the_kd_tree(trunks_and_queries, cell, k, bound):
    points, queries = trunks_and_queries
    expected_distance, expected_index = cKDTree(points).query(
        queries, k=k, distance_upper_bound=bound
    )
    distance, index = NeighbourGrid(points, cell).query(queries, k=k, distance_upper_bound=bound)
    np.testing.assert_array_equal(index, expected_index)
    np.testing.assert_allclose(distance, expected_distance, rtol=1e-12, atol=0)
    assert np.isinf(distance).any() and np.isfinite(distance).any()  # both cases exercised


@pytest.mark.parametrize('cell', [0.25, 0.5, 1.0])
@pytest.mark.parametrize('distance', [0.05, 0.2, 0.5, 1.0])
def test_any_within_is_the_nearest_distance_test(trunks_and_queries, cell, distance):
    points, queries = trunks_and_queries
    queries = np.concatenate([queries, [[np.nan, 0.0, 0.0]]])
    grid = NeighbourGrid(points, cell)
    for bound in (distance * (1 + 1e-9), 2 * distance):
        nearest = grid.query(queries, k=1, distance_upper_bound=bound)[0]
        close = grid.any_within(queries, distance, bound)
        np.testing.assert_array_equal(close, nearest <= distance)
        assert close.any() and not close.all()
    with pytest.raises(ValueError, match='distance_upper_bound'):
        grid.any_within(queries, distance, np.inf)


def test_nothing_within_the_bound_reads_as_the_kd_tree_does():
    grid = NeighbourGrid(np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]), 0.5)
    distance, index = grid.query(np.array([[5.0, 0.0, 0.0]]), k=1, distance_upper_bound=1.0)
    assert np.isinf(distance[0]) and index[0] == 2
    # strictly within: a point exactly at the bound is not a neighbour (as cKDTree)
    distance, index = grid.query(np.array([[0.5, 0.0, 0.0]]), k=1, distance_upper_bound=0.5)
    assert np.isinf(distance[0]) and index[0] == 2
    distance, index = grid.query(np.array([[0.2, 0.0, 0.0]]), k=3)
    np.testing.assert_allclose(distance[0], [0.2, np.inf, np.inf])
    np.testing.assert_array_equal(index[0], [0, 2, 2])


def test_non_finite_queries_and_an_empty_cloud_find_nothing():
    grid = NeighbourGrid(np.zeros((1, 3)), 0.5)
    distance, index = grid.query(np.array([[np.nan, 0.0, 0.0], [np.inf, 0.0, 0.0]]))
    assert np.isinf(distance).all() and (index == 1).all()
    empty = NeighbourGrid(np.zeros((0, 3)), 0.5)
    distance, index = empty.query(np.zeros((4, 3)), k=2)
    assert distance.shape == (4, 2) and np.isinf(distance).all() and (index == 0).all()


def test_a_wide_cloud_gets_coarser_cells_and_the_same_answers():
    rng = np.random.default_rng(5)
    points = rng.uniform(-5_000, 5_000, (5_000, 3))
    points[:, 2] *= 0.01
    grid = NeighbourGrid(points, 0.1)
    assert int(np.prod(grid.shape)) <= MAX_CELLS * 1.1 and grid.cell > 0.1
    queries = points[:300] + rng.normal(0, 50, (300, 3))
    expected = cKDTree(points).query(queries, k=1, distance_upper_bound=200.0)
    np.testing.assert_array_equal(grid.query(queries, 1, 200.0)[1], expected[1])


@pytest.mark.parametrize(
    'points, cell, bound',
    [
        (np.array([[0.0, np.nan, 0.0]]), 0.5, 1.0),
        (np.zeros((3, 3)), 0.0, 1.0),
        (np.zeros((3, 3)), 0.5, np.inf),
        (np.zeros((3, 3)), 0.5, -1.0),
    ],
    ids=['nan-point', 'zero-cell', 'infinite-bound', 'negative-bound'],
)
def test_bad_arguments_get_clear_errors(points, cell, bound):
    with pytest.raises(ValueError, match='NeighbourGrid'):
        NeighbourGrid(points, cell).query(np.zeros((1, 3)), distance_upper_bound=bound)


def test_least_variance_directions_match_numpy_eigh_up_to_sign():
    """The closed-form normals must be numpy's smallest eigenvector of each neighbourhood's
    scatter, on flat, elongated and round neighbourhoods with some neighbours missing."""
    rng = np.random.default_rng(5)
    count, k = 300, 12
    scales = np.array([[3.0, 2.0, 0.05], [4.0, 0.3, 0.1], [1.0, 1.0, 0.9]])
    points = []
    for u in range(count):
        rotation = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        points.append((rng.normal(size=(k, 3)) * scales[u % 3]) @ rotation.T + rng.normal(size=3))
    points = np.concatenate(points)
    nearest = np.arange(count * k).reshape(count, k)
    valid = rng.random((count, k)) > 0.2
    valid[:, :4] = True
    got = least_variance_directions(points, nearest, valid)
    for u in range(count):
        neighbourhood = points[nearest[u][valid[u]]]
        centred = neighbourhood - neighbourhood.mean(axis=0)
        expected = np.linalg.eigh(centred.T @ centred)[1][:, 0]
        assert abs(float(got[u] @ expected)) > 1 - 1e-6, u
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-9)


def test_neighbour_grid_split_search_equals_one_search():
    """A search split over the cores answers exactly as the same search in one part."""
    rng = np.random.default_rng(6)
    points = rng.random((20_000, 3)) * [40, 40, 5]
    queries = rng.random((5_000, 3)) * [40, 40, 5]
    grid = NeighbourGrid(points, 0.5)
    distance, index = grid.query(queries, k=3, distance_upper_bound=1.0)
    one = _knn(grid._ordered, grid._starts, grid._order, grid.origin, grid.cell, grid.shape,
               queries, 3, 1.0)  # fmt: skip
    np.testing.assert_array_equal(distance, one[0])
    np.testing.assert_array_equal(index, one[1])


def test_split_search_in_a_forked_child_after_the_parent_used_its_threads():
    """A child forked after the parent's split searches makes its own threads (the parent's
    did not survive the fork): its split search must finish, with the same answers."""
    import multiprocessing

    rng = np.random.default_rng(7)
    points = rng.random((5_000, 3)) * 20
    queries = rng.random((4_000, 3)) * 20
    expected = NeighbourGrid(points, 0.5).query(queries, k=1, distance_upper_bound=1.0)
    with multiprocessing.get_context('fork').Pool(1) as pool:
        got = pool.apply_async(_split_search, (points, queries)).get(timeout=60)
    np.testing.assert_array_equal(got[0], expected[0])
    np.testing.assert_array_equal(got[1], expected[1])


def _split_search(points, queries):
    return NeighbourGrid(points, 0.5).query(queries, k=1, distance_upper_bound=1.0)
