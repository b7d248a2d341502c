"""The preprocessing benchmark command, the forest-like cloud it uses, and the stage-1 demo."""

import json

import numpy as np
import pytest

from forestlpr_ros.bench.clouds import forest_like_cloud, forest_scene
from forestlpr_ros.cli.main import main


def test_forest_like_cloud_looks_like_a_real_submap():
    scene = forest_scene(300_000, seed=0)
    points = scene.points
    assert points.shape == (300_000, 3) and points.dtype == np.float32
    np.testing.assert_array_equal(points, forest_like_cloud(300_000, seed=0))
    assert not np.array_equal(points[:100], forest_like_cloud(300_000, seed=1)[:100])
    # 60 m across, most points near the sensor (real: median 6.3 m, 90th pct 15.3 m).
    assert np.abs(points[:, :2]).max() <= 30.0
    distance = np.hypot(points[:, 0], points[:, 1])
    assert 4.0 < np.median(distance) < 9.0 and np.percentile(distance, 90) < 20.0
    # z from about -2 m to 20 m in the sensor frame.
    low, high = np.percentile(points[:, 2], [0.5, 99.9])
    assert -4.0 < low < -1.0 and 12.0 < high < 21.0
    height = points[:, 2] - scene.terrain.height(points[:, 0], points[:, 1])
    in_band = (height > 1) & (height < 6)
    assert 0.5 < in_band.mean() < 0.8  # real: 74%


def test_bench_preprocess_prints_medians_as_json(capsys):
    args = ['bench', 'preprocess', '--points', '40000', '--runs', '2', '--reference-runs', '1']
    assert main([*args, '--json']) == 0
    result = json.loads(capsys.readouterr().out)
    assert result['points'] == 40_000 and result['runs'] == 2
    stages = result['stages_ms']
    assert {'validate', 'crop', 'denoise', 'csf', 'classify', 'height', 'band'} <= set(stages)
    assert result['total_ms'] >= max(stages.values()) > 0
    assert result['csf_reference_ms'] > 0 and result['ground_speedup'] > 0
    assert result['ratio_to_csf_reference'] == pytest.approx(
        result['total_ms'] / result['csf_reference_ms'], rel=0.01
    )
    for method in ('ours', 'reference'):
        error = result['ground_error_m'][method]
        assert 0 < error['median'] <= error['p90'] < 1.0
    assert 0.8 < result['bev_cosine_to_reference'] <= 1.0
    assert result['counts']['band'] > 10_000
    assert main(args[:-2] + ['--reference-runs', '0']) == 0
    text = capsys.readouterr().out
    assert 'ground error' not in text
    assert 'median of 2 runs' in text and 'csf' in text and 'total' in text


def test_stage_one_demo_writes_the_bev_picture(tmp_path, capsys):
    assert main(['demo', '--out', str(tmp_path / 'demo'), '--bev-only', '--points', '40000']) == 0
    picture = tmp_path / 'demo' / 'bev_slices.png'
    assert f'wrote {picture}' in capsys.readouterr().out
    assert picture.read_bytes()[:4] == b'\x89PNG'
    assert (tmp_path / 'demo' / 'config.yaml').exists()
