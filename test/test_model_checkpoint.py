"""Checkpoints: round trip, identity, rejected mismatched, wrong, truncated and corrupt files."""

import dataclasses
import json

import pytest
import torch

from forestlpr_ros.config import ForestLPRConfig, ModelConfig, with_overrides
from forestlpr_ros.errors import BadCheckpoint, BadConfig
from forestlpr_ros.model.checkpoint import (
    FORMAT,
    copy_matching_weights,
    default_checkpoint_path,
    descriptor_identity,
    load_checkpoint,
    save_checkpoint,
    weights_digest,
)
from forestlpr_ros.model.network import build_model

TINY = ModelConfig(
    image_size=32,
    patch_size=8,
    embed_dim=32,
    depth=3,
    num_heads=2,
    levels=(1, 2, 3),
    output_dim=16,
)


@pytest.fixture
def config() -> ForestLPRConfig:
    return ForestLPRConfig(model=TINY)


@pytest.fixture
def saved(tmp_path, config):
    model = build_model(config.model, config.bev.num_slices, seed=0).eval()
    with torch.no_grad():
        model.gem.p.fill_(2.5)  # a trained-looking value, not the initial one
    path = tmp_path / 'model.pt'
    metadata = {'data': ['sim/forest-01'], 'steps': 120, 'metrics': {'recall_at_1': 0.75}}
    digest = save_checkpoint(path, model, config, metadata)
    return path, model, metadata, digest


def test_round_trip(saved, config):
    path, model, metadata, digest = saved
    loaded = load_checkpoint(path)
    assert loaded.config == config
    assert loaded.metadata == metadata
    assert loaded.weights_digest == digest == weights_digest(model)
    assert not loaded.model.training
    # built on the meta device and handed the stored tensors: none may be left unset
    state = loaded.model.state_dict()
    assert not any(t.is_meta for t in [*state.values(), *loaded.model.buffers()])
    assert all(p.requires_grad for p in loaded.model.parameters())  # trainable as before
    slices = torch.rand(2, 5, 40, 40)
    with torch.no_grad():
        assert torch.equal(loaded.model(slices), model(slices))
    assert loaded.identity == descriptor_identity(config, model)
    assert [p.name for p in path.parent.iterdir()] == ['model.pt']  # no temp files left


def test_expected_config_is_checked_on_descriptor_sections_only(saved, config):
    path = saved[0]
    relaxed = with_overrides(config, {'policy.distance_threshold': 0.2, 'node.qos_depth': 9})
    assert load_checkpoint(path, expected=relaxed).config == relaxed
    other = with_overrides(config, {'model.embed_dim': 64, 'bev.resolution': 0.25})
    with pytest.raises(
        BadCheckpoint, match='model.embed_dim: checkpoint 32 != expected 64'
    ) as err:
        load_checkpoint(path, expected=other)
    assert 'bev.resolution: checkpoint 0.5 != expected 0.25' in str(err.value)


def test_identity_depends_on_config_and_weights(config):
    model = build_model(config.model, 5, seed=0)
    other = build_model(config.model, 5, seed=1)
    base = descriptor_identity(config, model)
    assert base.split('-')[0] == descriptor_identity(config)
    assert descriptor_identity(config, other) != base
    assert descriptor_identity(with_overrides(config, {'bev.size': 40.0}), model) != base
    assert descriptor_identity(with_overrides(config, {'database.top_k': 3}), model) == base


def test_a_later_setting_at_its_neutral_value_keeps_the_identity_of_saved_maps(config):
    """``model.heading_shifts``, ``heading_centre`` and the ring spectrum came after
    databases were saved: at their neutral values the identity is the one computed without
    them (those maps keep loading); set, the descriptor differs."""
    from forestlpr_ros.config import config_hash, to_dict
    from forestlpr_ros.model.checkpoint import LATER_MODEL_SETTINGS

    model = build_model(config.model, 5, seed=0)
    sections = [to_dict(config.preprocess), to_dict(config.bev), to_dict(config.model)]
    for key in LATER_MODEL_SETTINGS:
        del sections[2][key]
    assert descriptor_identity(config).split('-')[0] == config_hash(*sections)
    shifted = with_overrides(config, {'model.heading_shifts': [2.0]})
    assert descriptor_identity(shifted, model) != descriptor_identity(config, model)
    spread = with_overrides(shifted, {'model.heading_centre': False})
    assert descriptor_identity(spread, model) != descriptor_identity(shifted, model)


def test_truncated_and_garbage_files_are_rejected(saved, tmp_path):
    path = saved[0]
    data = path.read_bytes()
    truncated = tmp_path / 'truncated.pt'
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(BadCheckpoint, match='truncated or corrupt'):
        load_checkpoint(truncated)
    garbage = tmp_path / 'garbage.pt'
    garbage.write_bytes(b'\x00not a checkpoint' * 100)
    with pytest.raises(BadCheckpoint, match='truncated or corrupt'):
        load_checkpoint(garbage)
    with pytest.raises(BadCheckpoint, match='not found'):
        load_checkpoint(tmp_path / 'missing.pt')


def test_damaged_tensor_bytes_are_detected(saved, tmp_path):
    path, model, _, _ = saved
    data = bytearray(path.read_bytes())
    # Overwrite bytes of the largest tensor (the projection) in place.
    marker = model.projection.weight.detach().numpy().tobytes()[:64]
    offset = bytes(data).find(marker)
    assert offset > 0
    data[offset : offset + 32] = b'\xff' * 32
    damaged = tmp_path / 'damaged.pt'
    damaged.write_bytes(bytes(data))
    with pytest.raises(BadCheckpoint, match='corrupt'):
        load_checkpoint(damaged)


def test_wrong_state_dict_and_foreign_files_are_rejected(saved, tmp_path):
    path = saved[0]
    payload = torch.load(path, weights_only=True)
    del payload['state_dict']['projection.weight']
    payload['state_dict']['extra.weight'] = torch.zeros(1)
    payload['weights_digest'] = weights_digest(payload['state_dict'])
    wrong = tmp_path / 'wrong.pt'
    torch.save(payload, wrong)
    with pytest.raises(BadCheckpoint, match=r"missing \['projection.weight'\]") as err:
        load_checkpoint(wrong)
    assert "unexpected ['extra.weight']" in str(err.value)

    payload = torch.load(path, weights_only=True)
    payload['state_dict']['gem.p'] = torch.ones(2)
    payload['weights_digest'] = weights_digest(payload['state_dict'])
    torch.save(payload, wrong)
    with pytest.raises(BadCheckpoint, match=r'gem.p \(2,\) != \(1,\)'):
        load_checkpoint(wrong)

    foreign = tmp_path / 'foreign.pt'
    torch.save({'state_dict': {}}, foreign)
    with pytest.raises(BadCheckpoint, match=f'not a ForestLPR checkpoint.*{FORMAT}'):
        load_checkpoint(foreign)

    payload = torch.load(path, weights_only=True)
    payload['version'] = 99
    torch.save(payload, wrong)
    with pytest.raises(BadCheckpoint, match='format version 99'):
        load_checkpoint(wrong)

    payload = torch.load(path, weights_only=True)
    config = json.loads(payload['config'])
    config['model']['variant'] = 'bogus'
    payload['config'] = json.dumps(config)
    torch.save(payload, wrong)
    with pytest.raises(BadCheckpoint, match='unreadable configuration.*bogus'):
        load_checkpoint(wrong)


def test_save_rejects_inconsistent_arguments(tmp_path, config):
    model = build_model(config.model, 5, seed=0)
    with pytest.raises(BadConfig, match='config.model'):
        save_checkpoint(tmp_path / 'a.pt', model, ForestLPRConfig())
    with pytest.raises(BadCheckpoint, match='JSON'):
        save_checkpoint(tmp_path / 'a.pt', model, config, {'tensor': torch.zeros(1)})
    assert not any(tmp_path.iterdir())


def test_stage_one_weights_transfer_to_the_full_model(config):
    single = build_model(ModelConfig(**{**TINY.__dict__, 'variant': 'single'}), 5, seed=0)
    full = build_model(config.model, 5, seed=1)
    not_copied = copy_matching_weights(full, single)
    assert not_copied == ['interaction.score.weight']
    assert torch.equal(full.backbone.pos_embed, single.backbone.pos_embed)


def test_default_checkpoint_path():
    path = default_checkpoint_path()
    assert path.parts[-3:] == ('forestlpr_ros', 'weights', 'forestlpr_cpu.pt')


def test_operating_point_is_written_into_the_checkpoint(saved, tmp_path):
    from forestlpr_ros.errors import BadDataset
    from forestlpr_ros.training.operating_point import main, read_operating_point

    path, _, metadata, digest = saved
    results = tmp_path / 'results.json'
    point = {'threshold': 0.0431, 'f1': 0.5, 'precision': 0.4, 'recall': 0.66, 'queries': 10}
    results.write_text(json.dumps({'operating_point': {'forestlpr': point, 'other': {}}}))
    assert main(['--checkpoint', str(path), '--results', str(results)]) == 0
    loaded = load_checkpoint(path)
    assert loaded.config.policy.distance_threshold == 0.0431
    assert loaded.weights_digest == digest  # the weights are untouched
    assert loaded.metadata['operating_point'] == point
    assert loaded.metadata['steps'] == metadata['steps']
    with pytest.raises(BadDataset):
        read_operating_point(results, 'other')
    assert main(['--checkpoint', str(path), '--results', str(tmp_path / 'missing.json')]) == 2
    recorded = dict(point, threshold=0.5)
    results.write_text(json.dumps({'operating_point': {'forestlpr': recorded}}))
    assert main(['--checkpoint', str(path), '--results', str(results), '--record-only']) == 0
    loaded = load_checkpoint(path)
    assert loaded.config.policy.distance_threshold == 0.0431  # kept
    assert loaded.metadata['operating_point'] == recorded


def test_stored_config_is_read_without_torch(saved, tmp_path, config):
    import subprocess
    import sys
    from pathlib import Path

    from forestlpr_ros.model.stored_config import read_stored_config

    path = saved[0]
    assert read_stored_config(path) == load_checkpoint(path).config == config
    garbage = tmp_path / 'garbage.pt'
    garbage.write_bytes(b'PK\x03\x04 not really a zip')
    assert read_stored_config(garbage) is None and read_stored_config(tmp_path / 'no') is None
    probe = (
        'import sys; from forestlpr_ros.model.stored_config import read_stored_config; '
        f'c = read_stored_config({str(path)!r}); '
        "print(c.model.embed_dim, 'torch' in sys.modules)"
    )
    repo = str(Path(__file__).resolve().parent.parent)
    out = subprocess.run(
        [sys.executable, '-c', probe], capture_output=True, text=True, timeout=60,
        env={'PYTHONPATH': repo, 'PATH': '/usr/bin:/bin'},
    )  # fmt: skip
    assert out.stdout.split() == [str(config.model.embed_dim), 'False'], out.stderr


def test_polar_stem_round_trip(tmp_path):
    """The polar stem's sampling grid and token indices are made on use, not stored: a
    checkpoint loaded on the meta device computes what the saved model did."""
    config = ForestLPRConfig(model=dataclasses.replace(TINY, stem='polar'))
    model = build_model(config.model, config.bev.num_slices, seed=0).eval()
    with torch.no_grad():
        model.azimuth_bias.azimuth.normal_()
    save_checkpoint(tmp_path / 'polar.pt', model, config)
    loaded = load_checkpoint(tmp_path / 'polar.pt')
    slices = torch.rand(2, 5, 40, 40)
    with torch.no_grad():
        assert torch.equal(loaded.model(slices), model(slices))
