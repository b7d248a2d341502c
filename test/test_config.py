"""The typed configuration: defaults, YAML round trip, overrides, clear errors."""

import numpy as np
import pytest
import yaml

from forestlpr_ros.config import (
    ForestLPRConfig,
    config_hash,
    dump_config,
    flatten,
    from_dict,
    load_config,
    save_config,
    with_overrides,
)
from forestlpr_ros.errors import BadConfig


def test_defaults_are_the_papers():
    config = ForestLPRConfig()
    assert config.preprocess.csf.cloth_resolution == 0.3
    assert (config.preprocess.height.radius, config.preprocess.height.radius_max) == (3.0, 10.0)
    assert (config.preprocess.h_min, config.preprocess.h_max) == (1.0, 6.0)
    assert config.bev.grid_cells == 120 and config.bev.num_slices == 5
    assert config.model.levels == (2, 7, 12) and config.model.output_dim == 1024


def test_shipped_yaml_is_the_shipped_weights_configuration_and_lists_every_key():
    from forestlpr_ros.model.checkpoint import default_checkpoint_path, load_checkpoint

    shipped = load_checkpoint(default_checkpoint_path()).config
    assert load_config('config/forestlpr.yaml') == shipped  # so the node never warns on it
    listed = flatten(from_dict(ForestLPRConfig, yaml.safe_load(open('config/forestlpr.yaml'))))
    raw = yaml.safe_load(open('config/forestlpr.yaml'))

    def keys(node, prefix=''):
        for key, value in node.items():
            name = f'{prefix}{key}'
            yield from keys(value, name + '.') if isinstance(value, dict) else [name]

    assert set(keys(raw)) == set(listed)


def test_yaml_round_trip(tmp_path):
    config = with_overrides(ForestLPRConfig(), {'model.variant': 'single', 'bev.num_slices': 4})
    save_config(config, tmp_path / 'c.yaml')
    assert load_config(tmp_path / 'c.yaml') == config
    assert 'variant: single' in dump_config(config)


def test_flatten_names_are_dotted():
    flat = flatten(ForestLPRConfig())
    assert flat['preprocess.csf.cloth_resolution'] == 0.3
    assert flat['model.levels'] == [2, 7, 12]


@pytest.mark.parametrize(
    ('data', 'match'),
    [
        ({'preprocess': {'csf': {'cloth_resolutoin': 0.3}}}, 'cloth_resolutoin'),
        ({'bev': {'num_slices': 'five'}}, 'bev.num_slices must be an integer'),
        ({'model': {'variant': 'huge'}}, 'model.variant must be one of'),
        ({'preprocess': {'csf': {'cloth_resolution': -1}}}, 'cloth_resolution'),
        ({'bev': 3}, 'bev must be a mapping'),
        ({'bev': {'num_slices': 8}}, 'bev slices must lie inside'),
    ],
)
def test_bad_values_are_clear_errors(data, match):
    with pytest.raises(BadConfig, match=match):
        from_dict(ForestLPRConfig, data)


def test_bad_file(tmp_path):
    with pytest.raises(BadConfig, match='not found'):
        load_config(tmp_path / 'missing.yaml')
    (tmp_path / 'bad.yaml').write_text('model: [unclosed')
    with pytest.raises(BadConfig, match='not valid YAML'):
        load_config(tmp_path / 'bad.yaml')


def test_unknown_override_key():
    with pytest.raises(BadConfig, match='unknown configuration key'):
        with_overrides(ForestLPRConfig(), {'model.nope': 1})


def test_hash_changes_with_content():
    base = ForestLPRConfig()
    other = with_overrides(base, {'model.output_dim': 256})
    assert config_hash(base.model) == config_hash(ForestLPRConfig().model)
    assert config_hash(base.model) != config_hash(other.model)


def test_field_intervals_are_checked_where_they_are_declared():
    from forestlpr_ros.config import BevConfig, DenoiseConfig, VerificationConfig
    from forestlpr_ros.schema import interval, leaf_fields

    assert interval('[1, 1000]') == {'ge': 1.0, 'le': 1000.0}
    assert interval('(0, inf)') == {'gt': 0.0}
    assert interval('(-inf, 1)') == {'lt': 1.0}
    with pytest.raises(ValueError, match='not an interval'):
        interval('1..1000')
    with pytest.raises(BadConfig, match=r'preprocess.denoise.neighbors must be in \[1, 1000\]'):
        DenoiseConfig(neighbors=0)
    with pytest.raises(BadConfig, match=r'preprocess.denoise.voxel_size must be > 0, got 0'):
        DenoiseConfig(voxel_size=0.0)
    with pytest.raises(BadConfig, match=r'verification.min_fitness must be in \[0, 1\]'):
        VerificationConfig(min_fitness=1.5)
    with pytest.raises(BadConfig, match='bev.num_slices must be in'):
        BevConfig(num_slices=65)
    fields = leaf_fields(ForestLPRConfig)
    assert set(fields) == set(flatten(ForestLPRConfig()))
    assert all(spec.doc for spec in fields.values())  # every parameter explains itself
    live = {name for name, spec in fields.items() if spec.live}
    assert 'policy.distance_threshold' in live and 'database.top_k' in live
    assert not any(name.startswith(('preprocess.', 'bev.', 'model.')) for name in live)
    assert 'database.index' not in live and 'node.submap_topic' not in live


def test_the_frontend_rasterises_with_its_own_configuration():
    from forestlpr_ros.bench.clouds import forest_like_cloud
    from forestlpr_ros.bev import bev_slices
    from forestlpr_ros.frontend import Frontend
    from forestlpr_ros.preprocessing import Preprocessor

    config = with_overrides(
        ForestLPRConfig(), {'bev.num_slices': 4, 'preprocess.crop_radius': 25.0}
    )
    points = forest_like_cloud(60_000, seed=3)
    seen = Frontend(config).run(points)
    assert seen.slices.shape == (4, 120, 120) and seen.slices.dtype == np.float32
    assert seen.preprocess_ms > 0 and seen.bev_ms > 0
    assert np.hypot(seen.result.points[:, 0], seen.result.points[:, 1]).max() <= 25.0
    by_hand = bev_slices(Preprocessor(config.preprocess).run(points).points, config.bev)
    np.testing.assert_array_equal(seen.slices, by_hand)
