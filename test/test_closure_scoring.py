"""Scoring published closures against ground truth: a hand-made sequence with known revisits,
a planted false closure, pose errors, and a closure into an earlier session."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from forestlpr_ros.evaluation.closures import (
    EarlierSession,
    evaluate_closures,
    pose_error,
    revisit_mask,
)

S = 1_000_000_000


def pose(x: float, y: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    out = np.eye(4)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    out[:2, :2] = [[c, -s], [s, c]]
    out[:2, 3] = (x, y)
    return out


def closure(query_stamp, match_stamp, transform=None, match_id=-1):
    return SimpleNamespace(
        query_stamp_ns=query_stamp,
        match_stamp_ns=match_stamp,
        match_id=match_id,
        transform=np.eye(4) if transform is None else transform,
    )


# t (s):        0     10    20    30      40      50       60
# x (m):        0     30    60    1.0     29.5    100      2.9 (+ 90 deg)
STAMPS = np.array([0, 10, 20, 30, 40, 50, 60], dtype=np.int64) * S
POSES = np.stack([pose(0), pose(30), pose(60), pose(1), pose(29.5), pose(100), pose(2.9, 0, 90)])


def test_revisits_are_older_than_the_window_and_strictly_closer():
    # window 25 s: 3 (t=30) may match 0 (1 m); 4 matches 1 (0.5 m); 5 has nothing near;
    # 6 (t=60) may match 0..3: 0 is 2.9 m away, 3 is 1.9 m
    assert revisit_mask(STAMPS, POSES, exclude_recent_s=25).tolist() == [
        False, False, False, True, True, False, True,
    ]  # fmt: skip
    # 3 m exactly is not a revisit (strictly closer, as Wild-Places)
    moved = POSES.copy()
    moved[3, 0, 3] = 3.0
    assert not revisit_mask(STAMPS, moved, exclude_recent_s=25)[3]
    # the window hides the revisit: 4 (t=40) and 1 (t=10) are 30 s apart
    assert not revisit_mask(STAMPS, POSES, exclude_recent_s=31)[4]
    # a submap-count exclusion on top: 6 needs >= 4 submaps back -> 0..2: 0 at 2.9 m
    assert revisit_mask(STAMPS, POSES, exclude_recent_s=0, exclude_recent_n=4).tolist() == [
        False, False, False, False, False, False, True,
    ]  # fmt: skip


def test_a_planted_false_closure_costs_precision_and_pose_errors_are_measured():
    truth_3_0 = np.linalg.inv(POSES[0]) @ POSES[3]
    off = truth_3_0.copy()
    off[0, 3] += 0.2  # 20 cm wrong
    truth_6_3 = np.linalg.inv(POSES[3]) @ POSES[6]
    turned = truth_6_3 @ pose(0, 0, 2.0)  # 2 degrees wrong
    closures = [
        closure(30 * S, 0, off),  # true (1 m), 0.2 m pose error
        closure(40 * S, 10 * S, np.linalg.inv(POSES[1]) @ POSES[4]),  # true, exact pose
        closure(50 * S, 20 * S),  # planted: 40 m apart, false
        closure(60 * S, 30 * S, turned),  # true (1.9 m), 2 deg error
    ]
    result = evaluate_closures(STAMPS, POSES, closures, exclude_recent_s=25)
    assert result.closure_true.tolist() == [True, True, False, True]
    assert (result.num_closures, result.true_closures, result.false_closures) == (4, 3, 1)
    assert (result.num_revisits, result.found_revisits) == (3, 3)
    assert result.precision == 0.75 and result.recall == 1.0
    np.testing.assert_allclose(result.closure_distance_m, [1.0, 0.5, 40.0, 1.9])
    np.testing.assert_allclose(result.translation_error_m[[0, 1]], [0.2, 0.0], atol=1e-9)
    assert math.isnan(result.translation_error_m[2])  # no pose error for a false closure
    np.testing.assert_allclose(result.rotation_error_deg[[0, 1, 3]], [0, 0, 2.0], atol=1e-6)
    assert result.median_translation_error_m == pytest.approx(0.0, abs=1e-9)
    summary = result.summary()
    assert summary['false_closures'] == 1 and summary['recall'] == 1.0
    assert summary['false_distances_m'] == [40.0]  # how far off the false one is
    assert summary['median_rotation_error_deg'] == 0.0

    # a closure for a submap that is no revisit (5) is false and finds nothing; dropping the
    # closure of 4 leaves one revisit unfound
    result = evaluate_closures(STAMPS, POSES, [closures[0], closures[2]], exclude_recent_s=25)
    assert (result.precision, result.recall) == (0.5, pytest.approx(1 / 3))
    assert result.found.tolist() == [False, False, False, True, False, False, False]
    empty = evaluate_closures(STAMPS, POSES, [], exclude_recent_s=25)
    assert math.isnan(empty.precision) and empty.recall == 0.0
    assert empty.summary()['false_distances_m'] == []


def test_pose_error_of_a_known_offset():
    truth = pose(5, 1, 30)
    assert pose_error(truth, truth) == pytest.approx((0.0, 0.0), abs=1e-6)
    translation, rotation = pose_error(truth @ pose(0.3, 0.4, -5), truth)
    assert translation == pytest.approx(0.5) and rotation == pytest.approx(5.0)


def test_closures_into_an_earlier_session_are_scored_by_entry_id():
    earlier = EarlierSession(np.array([0, 10], dtype=np.int64) * S, np.stack([pose(60), pose(0)]))
    stamps = np.array([0, 5], dtype=np.int64) * S  # the same stamps as the earlier run
    poses = np.stack([pose(0.5), pose(200)])
    closures = [
        closure(0, 10 * S, np.linalg.inv(earlier.poses[1]) @ poses[0], match_id=1),  # true
        closure(5 * S, 0, match_id=0),  # 140 m from earlier entry 0: false
    ]
    result = evaluate_closures(stamps, poses, closures, exclude_recent_s=600, earlier=earlier)
    # submap 0 is a revisit of the earlier run at once (no time exclusion across runs)
    assert result.revisit.tolist() == [True, False]
    assert result.closure_true.tolist() == [True, False]
    assert (result.precision, result.recall) == (0.5, 1.0)
    assert result.translation_error_m[0] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize('window_s, last_n', [(0.0, 0), (25.0, 0), (0.0, 3), (15.0, 2)])
def test_the_scoring_window_is_the_databases(window_s, last_n):
    """The revisit rule of the scoring and the entries the node's database lets a query
    match are the same prefix, for the time and the submap-count exclusion alike."""
    from forestlpr_ros.config import DatabaseConfig
    from forestlpr_ros.database.place_db import PlaceDatabase
    from forestlpr_ros.evaluation.metrics import database_sizes

    stamps = np.array([0, 10, 20, 20, 30, 45, 60, 61], dtype=np.int64) * S
    config = DatabaseConfig(exclude_recent_s=window_s, exclude_recent_n=last_n)
    database = PlaceDatabase(4, 'test', config)
    expected = []
    for stamp in stamps:
        expected.append(database.eligible_count(int(stamp)))
        database.add(np.ones(4, np.float32), int(stamp))
    sizes = database_sizes(stamps / S, window_s, exclude_recent_n=last_n)
    assert sizes.tolist() == expected
