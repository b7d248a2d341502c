"""BEV density slices: hand-placed points land where the documented orientation says."""

import json

import numpy as np
import pytest

from forestlpr_ros.bev import bev_counts, bev_slices, density_images
from forestlpr_ros.bev.plot import render_slices_png, slice_labels
from forestlpr_ros.cli.main import main
from forestlpr_ros.config import BevConfig

CONFIG = BevConfig()  # 60 m, 0.5 m cells (G = 120), 5 slices of 1 m from 1 m


def _counts_as_arrays(points, config):
    """The module docstring's formulas as whole-array numpy (the compiled pass's reference)."""
    x, y, h = (np.asarray(points[:, axis], dtype=np.float64) for axis in range(3))
    half, cells = config.size / 2.0, config.grid_cells
    row = np.floor((half - x) / config.resolution)
    col = np.floor((half - y) / config.resolution)
    level = np.floor((h - config.z_min) / config.slice_height)
    inside = (row >= 0) & (row < cells) & (col >= 0) & (col < cells)
    inside &= (level >= 0) & (level < config.num_slices)
    flat = (level[inside].astype(np.int64) * cells + row[inside].astype(np.int64)) * cells
    flat += col[inside].astype(np.int64)
    counts = np.bincount(flat, minlength=config.num_slices * cells * cells)
    return counts.reshape(config.num_slices, cells, cells)


@pytest.mark.parametrize('dtype', [np.float32, np.float64, np.int32])
def test_counts_equal_the_array_formulas_on_edges_and_bad_values(dtype):
    rng = np.random.default_rng(3)
    points = rng.uniform(-31, 31, (20_000, 3))
    points[:, 2] = rng.uniform(0, 7, len(points))
    edges = np.array([[-30, 0, 1], [30, 0, 1], [0, -30, 1], [0, 30, 1], [0, 0, 6], [0, 0, 0.999]])
    points = np.concatenate([points, edges, [[np.nan, 0, 2], [0, np.inf, 2], [0, 0, -np.inf]]])
    points = points.astype(dtype) if dtype != np.int32 else np.round(points[:-3]).astype(dtype)
    np.testing.assert_array_equal(bev_counts(points, CONFIG), _counts_as_arrays(points, CONFIG))


def test_hand_placed_points_land_in_the_documented_cells():
    points = np.array(
        [
            [29.9, 0.1, 1.5],  # far forward, just left of the centre line: row 0, col 59
            [0.25, 0.25, 1.5],  # just forward-left of the sensor: row 59, col 59
            [-0.25, -0.25, 2.5],  # just behind-right, slice 1: row 60, col 60
            [29.75, 29.75, 5.9],  # forward-left corner, top slice: row 0, col 0
            [-29.9, -29.9, 3.0],  # rear-right corner, slice 2: row 119, col 119
            [10.1, -5.2, 1.0],  # h = z_min exactly is slice 0; row 39, col 70
        ]
    )
    counts = bev_counts(points, CONFIG)
    assert counts.shape == (5, 120, 120) and counts.sum() == len(points)
    expected = [(0, 0, 59), (0, 59, 59), (1, 60, 60), (4, 0, 0), (2, 119, 119), (0, 39, 70)]
    for slice_index, row, col in expected:
        assert counts[slice_index, row, col] == 1


def test_points_outside_the_square_or_the_band_are_left_out():
    points = np.array(
        [
            [30.0, 0.0, 2.0],  # x = +size/2 is the first row
            [-30.0, 0.0, 2.0],  # x = -size/2 is outside
            [0.0, -30.0, 2.0],  # y = -size/2 is outside
            [0.0, 31.0, 2.0],
            [0.0, 0.0, 6.0],  # z_max is outside
            [0.0, 0.0, 0.99],
        ]
    )
    counts = bev_counts(points, CONFIG)
    assert counts.sum() == 1 and counts[1, 0, 60] == 1


def test_density_is_min_max_normalised_log_counts_and_an_empty_slice_is_zero():
    points = np.array([[5.2, 5.2, 1.5]] * 3 + [[-5.2, 5.2, 1.5]] + [[0.1, 0.1, 3.5]] * 7)
    slices = bev_slices(points, CONFIG)
    assert slices.dtype == np.float32 and slices.shape == (5, 120, 120)
    row_a, col_a = int((30 - 5.2) // 0.5), int((30 - 5.2) // 0.5)
    row_b = int((30 + 5.2) // 0.5)
    assert slices[0, row_a, col_a] == pytest.approx(1.0)  # the busiest cell
    assert slices[0, row_b, col_a] == pytest.approx(np.log(2) / np.log(4))  # 1 point vs 3
    assert (slices[0] > 0).sum() == 2
    assert slices[2].max() == pytest.approx(1.0) and (slices[2] > 0).sum() == 1
    for empty in (1, 3, 4):
        assert not slices[empty].any()
    assert not bev_slices(np.zeros((0, 3)), CONFIG).any()
    # A slice where every cell holds the same count has no contrast: zeros, not NaN.
    assert not density_images(np.ones((1, 4, 4))).any()


def test_picture_is_a_png_titled_by_height_band():
    assert slice_labels(CONFIG) == ['1-2 m', '2-3 m', '3-4 m', '4-5 m', '5-6 m']
    png = render_slices_png(np.random.default_rng(1).random((5, 120, 120)), CONFIG, title='t')
    assert png[:8] == b'\x89PNG\r\n\x1a\n' and len(png) > 10_000


@pytest.fixture(scope='module')
def cloud_files(tmp_path_factory):
    from forestlpr_ros.bench.clouds import forest_like_cloud
    from forestlpr_ros.io.kitti_bin import write_bin
    from forestlpr_ros.io.pcd import write_pcd

    folder = tmp_path_factory.mktemp('clouds')
    points = forest_like_cloud(40_000, seed=5)
    write_pcd(folder / 'submap.pcd', points)
    write_bin(folder / 'submap.bin', np.column_stack([points, np.zeros(len(points))]))
    return folder, points


@pytest.mark.parametrize('name', ['submap.pcd', 'submap.bin'])
def test_bev_command_writes_picture_and_slices(cloud_files, tmp_path, capsys, name):
    from forestlpr_ros.config import ForestLPRConfig
    from forestlpr_ros.preprocessing import Preprocessor

    folder, points = cloud_files
    png, npy = tmp_path / 'slices.png', tmp_path / 'slices.npy'
    assert main(['bev', str(folder / name), '--out', str(png), '--npy', str(npy)]) == 0
    out = capsys.readouterr().out
    assert f'wrote {png}' in out and f'wrote {npy}' in out
    assert png.read_bytes()[:4] == b'\x89PNG'
    slices = np.load(npy)
    config = ForestLPRConfig()
    expected = bev_slices(Preprocessor(config.preprocess).run(points).points, config.bev)
    np.testing.assert_array_equal(slices, expected)
    assert slices.shape == (5, 120, 120) and slices.dtype == np.float32
    assert 0.02 < (slices > 0).mean() < 0.5


def test_bev_command_errors_are_one_line(cloud_files, tmp_path, capsys):
    folder, _ = cloud_files
    (tmp_path / 'cloud.xyz').write_text('1 2 3\n')
    assert main(['bev', str(tmp_path / 'cloud.xyz'), '--out', str(tmp_path / 'a.png')]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith('forestlpr bev: error:') and "'.xyz'" in err and '\n' not in err
    args = ['bev', str(folder / 'submap.pcd'), '--out', str(tmp_path / 'b.png')]
    assert main([*args, '--set', 'preprocess.h_min=7.5', '--set', 'preprocess.h_max=9']) == 1
    assert 'bev slices must lie inside' in capsys.readouterr().err
    assert json.loads('{}') == {}
