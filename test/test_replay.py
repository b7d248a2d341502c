"""`forestlpr replay`: the detector over a real rosbag2 written in tmp_path, offline; the
CLI's CSV, JSON and plot (the scoring itself: test_closure_scoring.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from forestlpr_ros.evaluation.closures import evaluate_closures
from forestlpr_ros.loop_closure.replay import read_closures_csv

S = 1_000_000_000


def _pose(x: float, y: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[:2, 3] = (x, y)
    return pose


@pytest.fixture(scope='module')
def checkpoint(tmp_path_factory):
    """A fresh cpu-preset model: identical submaps still give identical descriptors."""
    import torch

    from forestlpr_ros.config import ForestLPRConfig
    from forestlpr_ros.model.checkpoint import save_checkpoint
    from forestlpr_ros.model.network import ForestLPR
    from forestlpr_ros.model.presets import model_preset

    torch.manual_seed(0)
    config = ForestLPRConfig(model=model_preset('cpu'))
    path = tmp_path_factory.mktemp('ckpt') / 'cpu.pt'
    save_checkpoint(path, ForestLPR(config.model, config.bev.num_slices), config, {})
    return path


@pytest.fixture(scope='module')
def revisit_bag(tmp_path_factory):
    """Place A at t=0, place B (50 m away) at t=10 s, A again at t=60 s (0.5 m off)."""
    from forestlpr_ros.bench.clouds import forest_like_cloud
    from forestlpr_ros.io.bag import write_sequence_bag

    a = forest_like_cloud(num_points=40_000, seed=1).astype(np.float32)
    b = forest_like_cloud(num_points=40_000, seed=2).astype(np.float32)
    again = a + np.random.default_rng(5).normal(0, 0.01, a.shape).astype(np.float32)
    stamps = np.array([0, 10, 60], dtype=np.int64) * S + 1_700_000_000 * S
    poses = np.stack([_pose(0), _pose(50), _pose(0.5)])
    path = tmp_path_factory.mktemp('bags') / 'revisit.bag'
    write_sequence_bag(path, stamps, [a, b, again], poses, storage='sqlite3')
    return path, stamps, poses


def test_replay_bag_finds_the_revisit(checkpoint, revisit_bag):
    from forestlpr_ros.loop_closure.detector import LoopClosureDetector
    from forestlpr_ros.loop_closure.replay import replay_bag

    path, stamps, poses = revisit_bag
    detector = LoopClosureDetector.from_checkpoint(
        checkpoint, overrides={'database.exclude_recent_s': 30.0}
    )
    seen = []
    result = replay_bag(detector, path, on_submap=lambda stamp, found: seen.append(stamp))
    assert seen == stamps.tolist()
    assert result.stamps_ns.tolist() == stamps.tolist()
    np.testing.assert_allclose(result.poses, poses)
    (closure,) = result.closures
    assert (closure.query_stamp_ns, closure.match_stamp_ns) == (stamps[2], stamps[0])
    assert (closure.query_id, closure.match_id) == (2, 0)
    assert closure.verified and closure.distance < 0.05
    assert result.median_ms('total') > 0
    evaluation = evaluate_closures(stamps, poses, result.closures, exclude_recent_s=30.0)
    assert evaluation.precision == 1.0 and evaluation.recall == 1.0


def test_replay_cli_writes_csv_json_and_plot(checkpoint, revisit_bag, tmp_path, capsys):
    from forestlpr_ros.cli.main import main

    path, stamps, _ = revisit_bag
    out = tmp_path / 'closures.csv'
    args = ['replay', str(path), '--checkpoint', str(checkpoint), '--out', str(out)]
    args += ['--evaluate', '--plot', '--json', '--set', 'database.exclude_recent_s=30']
    code = main(args)
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary['submaps'] == 3 and summary['closures'] == 1
    assert summary['precision'] == 1.0 and summary['recall'] == 1.0
    assert summary['revisits'] == 1 and summary['false_closures'] == 0
    (row,) = read_closures_csv(out)
    assert int(row['query_stamp_ns']) == stamps[2] and int(row['match_stamp_ns']) == stamps[0]
    assert row['verified'] == '1'
    png = out.with_suffix('.png')
    assert summary['plot'] == str(png)
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_replay_cli_reports_a_missing_topic(revisit_bag, capsys):
    from forestlpr_ros.cli.main import main

    path, _, _ = revisit_bag
    assert main(['replay', str(path), '--topic', '/nope']) == 1
    assert "'/nope'" in capsys.readouterr().err


def test_closures_csv_round_trips_through_the_record_row(tmp_path):
    from scipy.spatial.transform import Rotation

    from forestlpr_ros.loop_closure.replay import read_closures, write_closures_csv
    from forestlpr_ros.loop_closure.types import CSV_COLUMNS, LoopClosure

    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_euler('z', -2.9).as_matrix()  # qw < 0 before the sign rule
    transform[:3, 3] = (3.5, -1.25, 0.125)
    closures = [
        LoopClosure(41, 7, 1_700_000_123_456_789_012, 5, 0.25, True, 0.875, 0.125, transform),
        LoopClosure(42, 8, 1_700_000_200_000_000_000, 6, 1.5),  # unverified: the defaults
    ]
    path = write_closures_csv(tmp_path / 'closures.csv', closures)
    assert path.read_text().splitlines()[0].split(',') == list(CSV_COLUMNS)
    back = read_closures(path)
    for original, row in zip(closures, back):
        assert (row.query_id, row.match_id) == (original.query_id, original.match_id)
        assert (row.query_stamp_ns, row.match_stamp_ns) == (
            original.query_stamp_ns,
            original.match_stamp_ns,
        )
        assert row.verified is original.verified and row.distance == original.distance
        assert row.fitness == original.fitness
        np.testing.assert_allclose(row.transform, original.transform, atol=1e-8)
        assert row.query_session is None and np.isnan(row.covariance).all()  # not in the CSV
    assert np.isinf(back[1].rmse)
