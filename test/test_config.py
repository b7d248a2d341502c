"""The typed configuration: defaults, YAML round trip, overrides, clear errors."""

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
