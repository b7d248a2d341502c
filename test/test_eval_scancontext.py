"""Scan Context: binning by hand, rotation invariance with yaw recovery, the reference distance."""

import numpy as np
import pytest
from synthetic_forest import loop_trajectory, make_forest, synthetic_sequence

from forestlpr_ros.bench.clouds import forest_like_cloud
from forestlpr_ros.evaluation.metrics import evaluate_intra, intra_windows
from forestlpr_ros.evaluation.scancontext import (
    DENSITY_CONFIG,
    ScanContextDatabase,
    density_scan_context,
    inter_rankings,
    intra_top1,
    ring_key,
    sc_distance,
    sc_distances,
    scan_context,
    shift_to_yaw,
)


def rotate_z(points, degrees):
    a = np.deg2rad(degrees)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return (points.astype(np.float64) @ rot.T).astype(np.float32)


def test_bins_hold_the_max_height_above_the_sensor_offset():
    points = np.array(
        [
            [5.0, 0.0, 1.0],  # ring 1 (4 m rings), theta = pi -> sector 30
            [5.0, 0.1, 3.0],  # same bin, higher: wins
            [-5.0, -0.01, -1.0],  # sector 0 (theta just above 0), height 0.6
            [0.5, 0.5, -5.0],  # below the sensor offset: clipped to 0
            [81.0, 0.0, 9.0],  # beyond 80 m: dropped
        ],
        np.float32,
    )
    sc = scan_context(points)
    assert sc.shape == (20, 60) and sc.dtype == np.float32
    assert sc[1, 30] == pytest.approx(3.0 + 1.6)
    assert sc[1, 0] == pytest.approx(-1.0 + 1.6)
    assert np.count_nonzero(sc) == 2
    assert ring_key(sc)[1] == pytest.approx((4.6 + 0.6) / 60)


def test_density_variant_counts_points_per_bin():
    points = np.array([[5, 0, 2], [5, 0.1, 3], [-5, -0.01, 4]], np.float32)
    sc = density_scan_context(points)
    # 30 m / 20 rings = 1.5 m rings: r = 5 -> ring 3
    assert sc[3, 30] == 1.0 and sc[3, 0] == 0.5 and np.count_nonzero(sc) == 2
    assert DENSITY_CONFIG.max_range == 30.0


@pytest.mark.parametrize('degrees', [6, 42, 180, 354])
def test_rotation_by_sectors_keeps_distance_zero_and_recovers_yaw(degrees):
    cloud = forest_like_cloud(60_000, seed=3)
    for make in (scan_context, density_scan_context):
        original = make(cloud)
        distance, shift = sc_distance(make(rotate_z(cloud, degrees)), original)
        assert distance < 1e-6
        assert np.rad2deg(shift_to_yaw(shift)) == pytest.approx(degrees)


def reference_distance_sc(sc1, sc2):
    """Literal transcription of Wild-Places' distance_sc (candidate sc1, query sc2)."""
    num_sectors = sc1.shape[1]
    sim = np.zeros(num_sectors)
    for i in range(num_sectors):
        sc1 = np.roll(sc1, 1, axis=1)
        n1, n2 = np.linalg.norm(sc1, axis=0), np.linalg.norm(sc2, axis=0)
        mask = ~np.logical_or(np.isclose(n1, 0.0), np.isclose(n2, 0.0))
        cos = np.sum(sc1[:, mask] * sc2[:, mask], axis=0) / (n1[mask] * n2[mask])
        sim[i] = np.sum(cos) / np.sum(mask)
    return 1.0 - np.max(sim), (np.argmax(sim) + 1) % num_sectors


def test_distance_matches_the_wild_places_reference():
    rng = np.random.default_rng(0)
    grids = rng.uniform(0, 5, (6, 20, 60)) * (rng.random((6, 1, 60)) < 0.7)
    distances, shifts = sc_distances(grids[0], grids[1:])
    for k in range(5):
        ref_d, ref_shift = reference_distance_sc(grids[k + 1].copy(), grids[0])
        assert distances[k] == pytest.approx(ref_d) and shifts[k] == ref_shift
    assert np.all((distances >= 0) & (distances <= 1))
    assert sc_distance(grids[0], np.zeros((20, 60)))[0] == 1.0  # nothing to compare


def test_retrieval_finds_revisits_on_a_loop():
    forest = make_forest(seed=1)
    stamps_ns, poses = loop_trajectory(24, laps=2, seed=1)
    clouds = synthetic_sequence(forest, stamps_ns, poses, seed=1, num_points=20_000)
    contexts = np.stack([scan_context(c) for c in clouds])
    stamps_s = stamps_ns / 1e9 - stamps_ns[0] / 1e9
    _, sizes = intra_windows(stamps_s, 100.0)
    top1, distance, yaw = intra_top1(contexts, sizes)
    metrics = evaluate_intra(poses, stamps_s, top1, distance, time_window_s=100.0)
    assert metrics.num_revisits >= 8
    assert metrics.r1 >= 0.75 and metrics.f1 > 0.5
    # second lap against first lap, whole database: the same place ranks first
    idx, dist = inter_rankings(contexts[12:], contexts[:12])
    assert idx.shape == (12, 25) and np.all(idx[:, 12:] == -1)
    assert np.mean(idx[:, 0] == np.arange(12)) >= 0.75
    assert np.all(np.diff(dist[:, :12], axis=1) >= 0)
    assert len(ScanContextDatabase(contexts[:0]).query(contexts[0]).indices) == 0
