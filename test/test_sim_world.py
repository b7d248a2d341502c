"""The procedural world: reproducible tiles, terrain, stand statistics, change over months."""

from __future__ import annotations

import math

import numpy as np
import pytest

from forestlpr_ros.config import with_overrides
from forestlpr_ros.errors import BadConfig
from forestlpr_ros.sim import meshes
from forestlpr_ros.sim.config import PRESETS, preset
from forestlpr_ros.sim.layout import World
from forestlpr_ros.sim.world import world_at


def _tile_bytes(state, i, j) -> bytes:
    mesh = state.mesh(i, j)
    return mesh.vertices.tobytes() + mesh.triangles.tobytes() + mesh.labels.tobytes()


def test_tiles_are_reproducible_and_independent_of_build_order():
    config = preset('anymal')
    first = World(config, 11).at(0)
    second = World(config, 11).at(0)
    a = _tile_bytes(first, 0, 0)
    _tile_bytes(second, 3, -2)  # another tile first: must not change tile (0, 0)
    assert _tile_bytes(second, 0, 0) == a
    assert _tile_bytes(World(config, 12).at(0), 0, 0) != a


def test_terrain_mesh_matches_height_and_slopes_are_bounded():
    config = preset('anymal')  # max_slope_deg 25
    world = World(config, 3)
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-500, 500, 20000), rng.uniform(-500, 500, 20000)
    gx, gy = world.terrain.gradient(x, y)
    slope = np.degrees(np.arctan(np.hypot(gx, gy)))
    assert 15.0 < np.percentile(slope, 99.9) < 32.0
    assert 3.0 < np.median(slope) < 15.0
    # the ground mesh is exactly the piecewise-linear height field
    vertices, triangles = world.terrain.mesh(0.0, 0.0, 16.0, 16.0)
    centroid = vertices[triangles].mean(axis=1)
    assert np.allclose(world.terrain.height(centroid[:, 0], centroid[:, 1]), centroid[:, 2])


@pytest.mark.parametrize('name', sorted(PRESETS))
def test_stand_statistics_follow_the_preset(name):
    config = preset(name)
    state = world_at(config, 5, 0)
    stems = state.stems(0.0, 0.0, 96.0, 96.0)
    area_ha = 96.0 * 96.0 / 1e4
    density = stems.x.size / area_ha
    # spacing rejection thins the densest presets a little
    assert 0.7 * config.trees.density_per_ha < density < 1.15 * config.trees.density_per_ha
    assert stems.dbh.min() >= 0.1 - 1e-9 and stems.dbh.max() <= 0.8 + 1e-9
    assert config.trees.height_range[0] <= stems.height.min()
    assert stems.height.max() <= config.trees.height_range[1]


def test_presets_differ_like_the_datasets():
    heights = {
        name: np.median(world_at(preset(name), 1, 0).stems(0, 0, 96, 96).height)
        for name in PRESETS
    }
    assert heights['venman'] > heights['karawatha'] > heights['botanic']
    shrubs = {name: preset(name).understory.shrub_density_per_ha for name in PRESETS}
    assert shrubs['karawatha'] > shrubs['venman'] and shrubs['anymal'] > shrubs['botanic']
    assert preset('anymal').lidar.blind_width_deg > 0
    assert preset('venman').mount.tilt_deg == 45.0 and preset('venman').mount.height_m == 1.5
    assert preset('botanic').mount.height_m == 1.16


def test_every_tile_holds_all_kinds_of_geometry():
    state = World(preset('karawatha'), 2).at(0)
    labels = np.concatenate([state.mesh(i, j).labels for i in range(2) for j in range(2)])
    counts = np.bincount(labels, minlength=len(meshes.LABELS))
    for label in ('ground', 'stem', 'branch', 'foliage', 'shrub', 'sapling', 'grass'):
        assert counts[meshes.LABELS.index(label)] > 100, label


def test_months_later_the_world_has_changed_but_is_the_same_forest():
    config = preset('venman')
    world = World(config, 9)
    now, later = world.at(0), world.at(14)
    box = (0.0, 0.0, 160.0, 160.0)
    before, after = now.stems(*box), later.stems(*box)
    standing_before = {(round(x, 6), round(y, 6)) for x, y in zip(before.x, before.y)}
    standing_after = {
        (round(x, 6), round(y, 6)) for x, y, s in zip(after.x, after.y, after.state) if s == 0
    }
    lost = len(standing_before - standing_after) / len(standing_before)
    expected = 1.0 - math.exp(-config.change.tree_loss_per_year * 14 / 12)
    assert 0.3 * expected < lost < 2.5 * expected
    assert standing_after <= standing_before  # nothing new in the overstorey
    assert (after.state == 1).any()  # some fell and lie as logs
    # the same month twice is the same world; another month differs in the details
    assert _tile_bytes(world.at(14), 1, 1) == _tile_bytes(later, 1, 1)
    count = {m: np.bincount(world.at(m).mesh(1, 1).labels, minlength=9) for m in (0.0, 6.0, 14.0)}
    foliage, sapling = meshes.FOLIAGE, meshes.SAPLING
    assert count[0.0][foliage] != count[6.0][foliage]
    assert count[14.0][sapling] > count[0.0][sapling]  # saplings were born and grew


def test_bad_configuration_values_are_named():
    with pytest.raises(BadConfig, match='trees.density_per_ha'):
        with_overrides(preset('anymal'), {'trees.density_per_ha': -5})
    with pytest.raises(BadConfig, match="'nowhere'"):
        preset('nowhere')
    with pytest.raises(BadConfig, match='lidar.dropout'):
        with_overrides(preset('venman'), {'lidar.dropout': 1.5})
