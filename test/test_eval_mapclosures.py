"""MapClosures, the real PyPI library, scored under the shared protocol on a small sequence."""

import numpy as np
import pytest
from synthetic_forest import loop_trajectory, make_forest, synthetic_sequence

from forestlpr_ros.evaluation.mapclosures_peer import (
    MapClosuresRun,
    inliers_to_distance,
    inter_rankings,
    intra_top1,
)
from forestlpr_ros.evaluation.metrics import evaluate_inter_pair, evaluate_intra, intra_windows


@pytest.fixture(scope='module')
def loop():
    forest = make_forest(seed=0)
    stamps_ns, poses = loop_trajectory(30, laps=2, seed=0)
    # dense enough for MapClosures' ground alignment and density images
    clouds = synthetic_sequence(forest, stamps_ns, poses, seed=0, num_points=120_000)
    return forest, (stamps_ns - stamps_ns[0]) / 1e9, poses, clouds


def test_inliers_to_distance():
    assert inliers_to_distance([0, 5, 45]).tolist() == pytest.approx([1.0, 0.5, 0.1])


def test_ids_must_increase():
    run = MapClosuresRun()
    run.add_and_match(3, np.zeros((0, 3)))
    with pytest.raises(ValueError, match='must increase'):
        run.add_and_match(3, np.zeros((0, 3)))


@pytest.mark.slow
def test_intra_sequence_on_a_loop(loop):
    _, stamps_s, poses, clouds = loop
    _, sizes = intra_windows(stamps_s, 100.0)
    top1, distance, inliers = intra_top1(clouds, sizes)
    # no candidate may come from inside the time window, and none for non-queries
    assert np.all(top1 < np.maximum(sizes, 0))
    assert np.all(top1[sizes == 0] == -1)
    assert np.all(distance[top1 < 0] == 1.0)
    metrics = evaluate_intra(poses, stamps_s, top1, distance, time_window_s=100.0)
    assert metrics.num_revisits >= 10
    assert metrics.r1 >= 0.8 and metrics.f1 >= 0.8
    assert inliers[metrics.query_index[metrics.correct]].min() > 2


@pytest.mark.slow
def test_inter_sequence_pair(loop):
    forest, _, poses, clouds = loop
    stamps_ns, q_poses = loop_trajectory(10, laps=1, seed=5, radius=20.0)
    queries = synthetic_sequence(forest, stamps_ns, q_poses, seed=5, num_points=120_000)
    db_clouds, db_poses = clouds[:15], poses[:15]
    idx, dist = inter_rankings(db_clouds, 15, queries, 10)
    assert idx.shape == (10, 25) and idx.max() < 15
    assert np.all(dist[idx < 0] == 1.0)
    pair = evaluate_inter_pair(q_poses, db_poses, idx)
    assert pair.num_evaluated >= 3
    assert pair.r1 >= 0.5 and pair.mrr >= pair.r1
