"""Stem maps: a real inventory's trees scanned where the file puts them; bad files refused."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from forestlpr_ros.cli.main import main
from forestlpr_ros.config import with_overrides
from forestlpr_ros.errors import BadConfig, BadDataset
from forestlpr_ros.sim import meshes
from forestlpr_ros.sim.config import preset
from forestlpr_ros.sim.dataset import build_sequence
from forestlpr_ros.sim.stems import StemMapWorld, read_stem_map
from forestlpr_ros.sim.world import World

EXAMPLE = Path(__file__).resolve().parents[1] / 'docs' / 'stem_map_example.csv'

# a small plot beside a straight 14 m walk along y = 0: (x, y, dbh, height, kind, lean_deg)
PLOT = [
    (2.0, 3.0, 0.30, 18.0, 'conifer', 0.0),
    (5.5, -2.5, 0.55, '', 'broadleaf', 0.0),
    (8.0, 4.5, 0.20, 12.0, '', 6.0),
    (11.0, -4.0, 0.80, 28.0, 'broadleaf', 3.0),
    (13.5, 2.0, 0.40, '', '', ''),
    (4.0, -7.0, 0.35, 22.0, 'conifer', 0.0),
]


def _write_plot(path: Path, rows=PLOT) -> Path:
    lines = ['# test plot', 'tree,x,y,dbh,height,kind,lean_deg,lean_azimuth_deg']
    for number, (x, y, dbh, height, kind, lean) in enumerate(rows, start=1):
        lines.append(f'T{number},{x},{y},{dbh},{height},{kind},{lean},{30 * number}')
    path.write_text('\n'.join(lines) + '\n')
    return path


def _write_walk(path: Path, length_m: float = 14.0) -> Path:
    """Body poses along +x at 1 m/s, 10 Hz ('stamp x y z qx qy qz qw')."""
    times = np.arange(0.0, length_m, 0.1)
    lines = [f'{t:.2f} {t:.3f} 0 0 0 0 0 1' for t in times]
    path.write_text('\n'.join(lines) + '\n')
    return path


def _world_points(submap) -> np.ndarray:
    return submap.points.astype(np.float64) @ submap.pose[:3, :3].T + submap.pose[:3, 3]


@pytest.mark.slow
def test_trunk_returns_stand_where_the_stem_map_puts_them(tmp_path):
    stems = _write_plot(tmp_path / 'plot.csv')
    simulator = build_sequence(
        'botanic', seed=2, submaps=4, trajectory=_write_walk(tmp_path / 'walk.txt'), stems=stems
    )
    stem_map = simulator.state.world.stem_map
    points, labels = [], []
    for submap in simulator:
        points.append(_world_points(submap))
        labels.append(submap.labels)
    points, labels = np.concatenate(points), np.concatenate(labels)
    ground = simulator.state.terrain.height(points[:, 0], points[:, 1])
    above = points[:, 2] - ground
    trunk = (labels == meshes.STEM) & (above > 0.3) & (above < 2.0)
    assert trunk.sum() > 2000

    centres = np.stack([stem_map.x, stem_map.y], 1)
    gap = np.linalg.norm(points[trunk, None, :2] - centres[None], axis=2) - stem_map.dbh / 2.0
    # every trunk return lies on a given trunk's surface (within range noise, the stem's
    # 8 sides and its sweep below breast height): no trunk where none was given
    assert np.all(np.min(np.abs(gap), axis=1) < 0.3)
    # ... and every given trunk returns, at its position with its diameter at breast height
    near_breast = (above[trunk] > 1.0) & (above[trunk] < 1.6)
    for k in range(len(stem_map)):
        mine = (np.argmin(np.abs(gap), axis=1) == k) & near_breast
        assert mine.sum() > 30, f'stem {k} has {mine.sum()} returns near breast height'
        radius = np.linalg.norm(points[trunk][mine, :2] - centres[k], axis=1)
        # an 8-sided stem: between its inscribed (0.924 r) and its outer radius, plus noise
        assert 0.88 * stem_map.dbh[k] / 2 < np.median(radius) < stem_map.dbh[k] / 2 + 0.02

    # the same walk through the procedural forest of the seed meets other trunks
    procedural = build_sequence('botanic', seed=2, submaps=1, trajectory=tmp_path / 'walk.txt')
    other = next(iter(procedural))
    stem_points = _world_points(other)[other.labels == meshes.STEM]
    gap = np.linalg.norm(stem_points[:, None, :2] - centres[None], axis=2) - stem_map.dbh / 2.0
    assert np.mean(np.min(np.abs(gap), axis=1) > 0.3) > 0.5


def test_given_traits_are_kept_and_the_rest_follows_the_preset(tmp_path):
    stem_map = read_stem_map(_write_plot(tmp_path / 'plot.csv'))
    assert len(stem_map) == len(PLOT) and stem_map.lines.tolist() == [3, 4, 5, 6, 7, 8]
    config = preset('venman')
    world = StemMapWorld(config, 0, stem_map)
    trees = [world.trees(i, j) for i in range(-1, 2) for j in range(-1, 2)]
    x = np.concatenate([t.x for t in trees])
    order = [int(np.flatnonzero(x == row[0])[0]) for row in PLOT]
    height = np.concatenate([t.height for t in trees])[order]
    conifer = np.concatenate([t.conifer for t in trees])[order]
    lean = np.degrees(np.concatenate([t.lean for t in trees])[order])
    dbh = np.concatenate([t.dbh for t in trees])[order]
    assert np.array_equal(dbh, [row[2] for row in PLOT])
    assert height[0] == 18.0 and height[2] == 12.0 and height[3] == 28.0
    low, high = config.trees.height_range
    assert low <= height[1] <= high and low <= height[4] <= high
    assert conifer[0] and not conifer[1] and conifer[5] and not conifer[3]
    assert np.allclose(lean[[0, 1, 2, 3, 5]], [0.0, 0.0, 6.0, 3.0, 0.0])
    assert all(np.all(t.at_breast_height) for t in trees)
    # the same file gives the same forest; a procedural world's trees are not anchored so
    again = StemMapWorld(config, 0, read_stem_map(tmp_path / 'plot.csv'))
    assert np.array_equal(again.trees(0, 0).height, world.trees(0, 0).height)
    assert not World(config, 0).trees(0, 0).at_breast_height.any()


def test_understorey_logs_and_rocks_are_kept_clear_of_the_given_trunks(tmp_path):
    # a dense grid of thick trunks: procedural logs and rocks would hit many of them
    gx, gy = np.meshgrid(np.arange(0.0, 64.0, 2.5), np.arange(0.0, 64.0, 2.5))
    lines = ['x,y,dbh'] + [f'{x},{y},0.6' for x, y in zip(gx.ravel(), gy.ravel())]
    (tmp_path / 'dense.csv').write_text('\n'.join(lines) + '\n')
    stem_map = read_stem_map(tmp_path / 'dense.csv')
    config = with_overrides(
        preset('anymal'),
        {'understory.log_density_per_ha': 400.0, 'understory.rock_density_per_ha': 400.0},
    )
    world = StemMapWorld(config, 1, stem_map)
    procedural = World(config, 1)
    centres = np.stack([stem_map.x, stem_map.y], 1)
    radius = 1.3 * stem_map.dbh / 2.0
    counts = {'logs': [0, 0], 'rocks': [0, 0], 'shrubs': [0, 0], 'grass': [0, 0]}
    for i in range(1, 3):
        for j in range(1, 3):
            layout, free = world.layout(i, j), procedural.layout(i, j)
            for name in counts:
                counts[name][0] += len(getattr(layout, name))
                counts[name][1] += len(getattr(free, name))
            for kind, margin in (('shrubs', 0.1), ('saplings', 0.2), ('grass', 0.1)):
                part = getattr(layout, kind)
                xy = np.stack([part.x, part.y], 1)
                distance = np.linalg.norm(xy[:, None] - centres[None], axis=2)
                assert np.all(distance >= radius + margin), kind
            rocks = layout.rocks
            distance = np.linalg.norm(np.stack([rocks.x, rocks.y], 1)[:, None] - centres, axis=2)
            assert np.all(distance >= radius + rocks.size[:, :1])
            logs = layout.logs
            for step in np.linspace(-0.5, 0.5, 41):
                along = np.stack(
                    [logs.x + step * logs.length * np.cos(logs.azimuth),
                     logs.y + step * logs.length * np.sin(logs.azimuth)], 1,
                )  # fmt: skip
                distance = np.linalg.norm(along[:, None] - centres[None], axis=2)
                assert np.all(distance > radius + logs.diameter[:, None] / 2.0)
    assert counts['shrubs'][0] > 0 and counts['grass'][0] > 0.5 * counts['grass'][1]
    # logs and rocks are still there, fewer where they would have crossed a trunk
    assert 0 < counts['logs'][0] < counts['logs'][1]
    assert 0 < counts['rocks'][0] < counts['rocks'][1]


def test_given_trees_change_over_the_months_like_procedural_ones(tmp_path):
    rows = [(3.0 * (k % 10), 3.0 * (k // 10), 0.3, '', '', '') for k in range(60)]
    stem_map = read_stem_map(_write_plot(tmp_path / 'plot.csv', rows))
    config = with_overrides(preset('venman'), {'change.tree_loss_per_year': 0.3})
    world = StemMapWorld(config, 0, stem_map)
    box = (-5.0, -5.0, 35.0, 25.0)
    at_start, later = world.at(0.0).stems(*box), world.at(36.0).stems(*box)
    assert len(at_start.x) == 60 and not at_start.state.any()
    given = set(zip(stem_map.x.tolist(), stem_map.y.tolist()))
    assert set(zip(later.x.tolist(), later.y.tolist())) <= given
    assert 0 < int(later.state.sum()) and len(later.x) < 60  # some fell, some were removed
    foliage = [
        int(np.sum(world.at(months).mesh(0, 0).labels == meshes.FOLIAGE)) for months in (0.0, 6.0)
    ]
    assert foliage[0] != foliage[1]


def test_generated_routes_are_laid_inside_the_stem_map():
    stem_map = read_stem_map(EXAMPLE)
    assert len(stem_map) == 88
    x0, y0, x1, y1 = stem_map.extent
    for sequence in range(3):
        simulator = build_sequence('anymal', sequence=sequence, submaps=150, stems=EXAMPLE)
        path = simulator.trajectory.path_xy()
        assert path[:, 0].min() >= x0 and path[:, 0].max() <= x1
        assert path[:, 1].min() >= y0 and path[:, 1].max() <= y1
        assert np.ptp(path[:, 0]) > 15.0  # a real route, not a point


def test_a_stem_map_too_small_for_the_route_is_an_explicit_error(tmp_path, capsys):
    _write_plot(tmp_path / 'small.csv', [(0.0, 0.0, 0.3, '', '', ''), (9.0, 8.0, 0.3, '', '', '')])
    with pytest.raises(BadConfig, match=r'does not fit|covers 9 x 8 m'):
        build_sequence('anymal', submaps=40, stems=tmp_path / 'small.csv')
    out = tmp_path / 'out'
    code = main(['simulate', '--stems', str(tmp_path / 'small.csv'), '--out', str(out)])
    error = capsys.readouterr().err.strip()
    assert code == 1 and len(error.splitlines()) == 1
    assert 'stem map covers 9 x 8 m' in error and 'route.max_extent_m=' in error
    assert not out.exists()
    # the advice given works
    advice = error.split('fits: ')[1].split()
    overrides = dict(item.split('=') for item in advice if '=' in item)
    config = with_overrides(preset('anymal'), {k: float(v) for k, v in overrides.items()})
    simulator = build_sequence(config, submaps=40, stems=tmp_path / 'small.csv')
    assert len(simulator) == 40


BAD_FILES = [
    ('x,y\n1,2\n', None, "no column 'dbh'"),
    ('x,y,dbh\n1,2,0.3\n3,4,thick\n', 'row 2 (line 3)', "column 'dbh': 'thick' is not a number"),
    ('x,y,dbh\n1,2,0.3\n3,north,0.3\n', 'row 2 (line 3)', "column 'y': 'north'"),
    ('x,y,dbh\n1,2,-0.3\n', 'row 1 (line 2)', "column 'dbh': dbh must be > 0"),
    ('# cm!\nx,y,dbh\n1,2,0.3\n5,5,35\n', 'row 2 (line 4)', "column 'dbh': dbh 35 m is absurd"),
    ('x,y,dbh\n1,2,0.3\n4,4,\n', 'row 2 (line 3)', "column 'dbh': is empty"),
    ('x,y,dbh\n1,2,nan\n', 'row 1 (line 2)', "'nan' is not a finite number"),
    ('x,y,dbh\n1,2,0.5\n9,9,0.3\n1.2,2.1,0.4\n', 'row 3 (line 4)', 'closer than their radii'),
    ('x,y,dbh,height\n1,2,0.3,1.0\n', 'row 1 (line 2)', "column 'height': height must be"),
    ('x,y,dbh,kind\n1,2,0.3,palm\n', 'row 1 (line 2)', "column 'kind': 'palm' is neither"),
    ('x,y,dbh,lean_deg\n1,2,0.3,80\n', 'row 1 (line 2)', "column 'lean_deg'"),
    ('x,y,dbh\n1,2,0.3\n3\n', 'row 2 (line 3)', "column 'y': missing"),
    ('x,y,dbh\n', None, 'has a header but no trees'),
    ('# only a comment\n', None, 'is empty'),
]


@pytest.mark.parametrize(('content', 'where', 'what'), BAD_FILES)
def test_bad_stem_maps_get_one_line_naming_row_and_column(tmp_path, capsys, content, where, what):
    path = tmp_path / 'bad.csv'
    path.write_text(content)
    with pytest.raises(BadDataset) as caught:
        read_stem_map(path)
    message = str(caught.value)
    assert what in message and (where is None or where in message), message
    out = tmp_path / 'out'
    code = main(['simulate', '--preset', 'botanic', '--stems', str(path), '--out', str(out)])
    error = capsys.readouterr().err.strip()
    assert code == 1 and len(error.splitlines()) == 1 and what in error
    assert not out.exists()  # nothing written


def test_semicolons_quotes_extra_columns_and_empty_optional_cells_are_read(tmp_path):
    path = tmp_path / 'export.csv'
    path.write_text(
        '\ufeffTree ID;X;Y;DBH;Kind;Notes\n'
        '"A 1";10.5;-3;0.42;Coniferous;"leaning; hollow"\n'
        '"A 2";12;4;0.3;;\n'
        '\n'
        '"A 3";15;0;0.25\n'
    )
    stem_map = read_stem_map(path)
    assert stem_map.x.tolist() == [10.5, 12.0, 15.0] and stem_map.dbh.tolist()[0] == 0.42
    assert stem_map.conifer[0] == 1.0 and np.isnan(stem_map.conifer[1:]).all()
    assert np.isnan(stem_map.height).all() and stem_map.lines.tolist() == [2, 3, 5]
    assert math.isclose(stem_map.area_ha, 4.5 * 7 / 1e4)


@pytest.mark.slow
def test_cli_simulates_a_stem_map_along_a_trajectory_with_a_plot(tmp_path, capsys):
    walk = _write_walk(tmp_path / 'walk.txt', length_m=30.0)
    rows = [(x, y, d, '', '', '') for x, y, d in [(3, 3, 0.3), (10, -3, 0.5), (20, 4, 0.4)]]
    stems = _write_plot(tmp_path / 'plot.csv', rows)
    code = main(
        [
            'simulate', '--preset', 'venman', '--stems', str(stems), '--trajectory', str(walk),
            '--submaps', '2', '--sequences', '1', '--out', str(tmp_path / 'out'), '--plot',
            '--json',
        ]
    )  # fmt: skip
    assert code == 0
    assert '"submaps": [2]' in capsys.readouterr().out
    env = tmp_path / 'out' / 'venman'
    assert len(list((env / '01' / 'Clouds').glob('*.pcd'))) == 2
    assert (env / 'plots' / 'stem_map.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert 'plot.csv' in (env / 'simulation.yaml').read_text().splitlines()[1]
