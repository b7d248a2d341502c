"""Training: overlap, augmentation, loss, mining plans, the trainer, resume, the CLI.

The trainer tests use a tiny model (32 x 32 input, 2 layers) on a small synthetic world whose
BEV images are rasterised from world-frame "trunks" seen from poses along a loop, so that
positives, negatives and rotations mean what they mean on real data.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from forestlpr_ros.config import ForestLPRConfig, ModelConfig
from forestlpr_ros.errors import BadCheckpoint, BadConfig, BadDataset
from forestlpr_ros.training.config import TrainingConfig
from forestlpr_ros.training.data import (
    CachedSequence,
    TrainingSet,
    band_bev_config,
    decode_bev,
    rotate_images,
    single_variant_config,
    stage_channels,
)
from forestlpr_ros.training.loss import triplet_loss
from forestlpr_ros.training.mining import plan_step
from forestlpr_ros.training.overlap import submap_voxel_keys, voxel_iou, voxel_keys

TINY_MODEL = ModelConfig(
    image_size=32,
    patch_size=8,
    embed_dim=32,
    depth=2,
    num_heads=2,
    levels=(1, 2),
    output_dim=16,
)


def pose_xy_yaw(x: float, y: float, yaw: float) -> np.ndarray:
    pose = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:2, 3] = x, y
    return pose


def synthetic_world(seed: int, trunks: int = 300, extent: float = 80.0) -> np.ndarray:
    """World points (N, 3): vertical trunks (1-6 m high) at random places."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-extent, extent, (trunks, 2))
    heights = np.linspace(1.1, 5.9, 12)
    points = np.concatenate(
        [np.column_stack([np.repeat(c[None], heights.size, 0), heights]) for c in centres]
    )
    return points


def render(world: np.ndarray, pose: np.ndarray, slices: int = 5, grid: int = 120) -> np.ndarray:
    """BEV images (slices + 1, grid, grid) float16 of world points seen from ``pose``."""
    local = (world - pose[:3, 3]) @ pose[:3, :3]
    keep = np.hypot(local[:, 0], local[:, 1]) < 30
    local = local[keep]
    out = np.zeros((slices + 1, grid, grid), np.float32)
    cols = np.clip(((local[:, 0] + 30) / 60 * grid).astype(int), 0, grid - 1)
    rows = np.clip(((30 - local[:, 1]) / 60 * grid).astype(int), 0, grid - 1)
    level = np.clip((local[:, 2] - 1.0).astype(int), 0, slices - 1)
    np.add.at(out, (level, rows, cols), 1.0)
    np.add.at(out, (np.full(level.size, slices), rows, cols), 1.0)
    out = np.log1p(out)
    out /= np.maximum(out.max(axis=(1, 2), keepdims=True), 1e-6)
    return out.astype(np.float16)


def synthetic_sequence(
    env: str,
    name: str,
    world: np.ndarray,
    count: int,
    phase: float,
    loops: int = 2,
    voxel_size: float = 2.0,
) -> CachedSequence:
    """``loops`` times round a circle of radius 12 m, ``count`` submaps 1 s apart."""
    poses, slices, keys = [], [], []
    for i in range(count):
        angle = phase + 2 * math.pi * loops * i / count
        pose = pose_xy_yaw(12 * math.cos(angle), 12 * math.sin(angle), angle + math.pi / 2)
        local = (world - pose[:3, 3]) @ pose[:3, :3]
        poses.append(pose)
        slices.append(render(world, pose))
        keys.append(submap_voxel_keys(local, pose, voxel_size, crop_radius=30.0))
    offsets = np.zeros(count + 1, np.int64)
    offsets[1:] = np.cumsum([k.size for k in keys])
    return CachedSequence(
        env=env,
        name=name,
        stamps_ns=np.arange(count, dtype=np.int64) * 10**9,
        poses=np.stack(poses),
        valid=np.ones(count, bool),
        slices=np.stack(slices),
        voxels=np.concatenate(keys),
        voxel_offsets=offsets,
    )


@pytest.fixture(scope='module')
def sequences() -> list[CachedSequence]:
    world_a, world_b = synthetic_world(1), synthetic_world(2)
    return [
        synthetic_sequence('forest_a', 'seq01', world_a, 24, 0.0),
        synthetic_sequence('forest_a', 'seq02', world_a, 24, 0.05),
        synthetic_sequence('forest_b', 'seq01', world_b, 24, 0.0),
    ]


def tiny_training(**changes) -> TrainingConfig:
    values = dict(
        stage1_steps=2,
        stage2_steps=2,
        batch_size=2,
        negatives=2,
        mining_refresh_steps=2,
        mining_pool=4,
        checkpoint_every=1,
        steps_per_epoch=2,
        val_time_window_s=5.0,
        positive_iou=0.5,
        warmup_steps=1,
        num_workers=0,
        threads=1,
    )
    values.update(changes)
    return TrainingConfig(**values)


def tiny_config(variant: str = 'paper') -> ForestLPRConfig:
    from dataclasses import replace

    return ForestLPRConfig(model=replace(TINY_MODEL, variant=variant))


# ---------------------------------------------------------------------------------------------
# overlap


def test_voxel_iou_counts_union_not_min() -> None:
    grid = np.stack(np.meshgrid(np.arange(10), np.arange(10), [0], indexing='ij'), -1)
    points = grid.reshape(-1, 3) + 0.5  # one point per 1 m voxel, 100 voxels
    keys = voxel_keys(points, 1.0)
    assert keys.size == 100
    shifted = voxel_keys(points + [1.0, 0.0, 0.0], 1.0)
    assert voxel_iou(keys, shifted) == pytest.approx(90 / 110)
    half = voxel_keys(points[points[:, 0] < 5], 1.0)
    # All of `half` lies in `keys`: min() would say 1.0, the paper's IoU says 0.5.
    assert voxel_iou(keys, half) == pytest.approx(0.5)
    assert voxel_iou(keys, keys) == 1.0
    assert voxel_iou(np.zeros(0, np.int64), np.zeros(0, np.int64)) == 0.0


def test_submap_keys_live_in_the_world_frame() -> None:
    world = synthetic_world(3, trunks=50, extent=20)
    pose_a, pose_b = pose_xy_yaw(1.0, 2.0, 0.3), pose_xy_yaw(-3.0, 0.5, 2.0)
    local_a = (world - pose_a[:3, 3]) @ pose_a[:3, :3]
    local_b = (world - pose_b[:3, 3]) @ pose_b[:3, :3]
    keys_a = submap_voxel_keys(local_a, pose_a, 1.0)
    keys_b = submap_voxel_keys(local_b, pose_b, 1.0)
    assert voxel_iou(keys_a, keys_b) > 0.97  # the same world points (up to rounding)
    cropped = submap_voxel_keys(local_a, pose_a, 1.0, crop_radius=5.0)
    assert 0 < cropped.size < keys_a.size


# ---------------------------------------------------------------------------------------------
# augmentation, loss


def test_rotation_by_quarter_turn_is_rot90() -> None:
    rng = np.random.default_rng(0)
    images = torch.from_numpy(rng.random((2, 3, 12, 12)).astype(np.float32))
    out = rotate_images(images, torch.tensor([math.pi / 2, 0.0]))
    assert torch.allclose(
        out[0], torch.from_numpy(np.rot90(images[0].numpy(), 1, (1, 2)).copy()), atol=1e-5
    )
    assert torch.allclose(out[1], images[1], atol=1e-6)
    # Mass inside the 60 m disc is kept at any angle (the disc fits in the square).
    disc = torch.zeros(1, 1, 120, 120)
    yy, xx = torch.meshgrid(torch.arange(120) - 59.5, torch.arange(120) - 59.5, indexing='ij')
    disc[0, 0][(xx**2 + yy**2) < 55**2] = 1.0
    turned = rotate_images(disc, torch.tensor([0.7]))
    assert float(turned.sum()) == pytest.approx(float(disc.sum()), rel=0.01)


def test_triplet_loss_values() -> None:
    q = torch.tensor([1.0, 0.0])
    p = torch.tensor([math.cos(0.3), math.sin(0.3)])
    n1 = torch.tensor([0.0, 1.0])  # d = 1
    n2 = torch.tensor([math.cos(0.2), math.sin(0.2)])  # closer than the positive
    batch = torch.stack([q, p, n1, n2])[None]
    loss, stats = triplet_loss(batch, margin=0.3)
    d_pos = 1 - math.cos(0.3)
    expected = (max(d_pos - 1 + 0.3, 0) + max(d_pos - (1 - math.cos(0.2)) + 0.3, 0)) / 2
    assert float(loss) == pytest.approx(expected, rel=1e-6)
    assert stats['active'] == pytest.approx(0.5)
    assert stats['d_pos'] == pytest.approx(d_pos, rel=1e-5)


# ---------------------------------------------------------------------------------------------
# samples, positives, plans


def test_positives_by_iou_and_negatives_by_distance(sequences) -> None:
    config = tiny_training()
    data = TrainingSet(sequences, config)
    assert len(data) == 72 and data.queries.size > 0
    for query in data.queries:
        for positive in data.positives[query]:
            assert data.env_ids[positive] == data.env_ids[query]
            assert voxel_iou(data._keys(query), data._keys(positive)) > config.positive_iou
        # revisits (another sequence, or > positive_exclude_s apart) are preferred; temporal
        # neighbours are positives only where a query has no revisit
        positives = data.positives[query]
        same = data.seq_ids[positives] == data.seq_ids[query]
        gap = np.abs(data.stamps_s[positives] - data.stamps_s[query])
        revisit = ~same | (gap >= config.positive_exclude_s)
        assert np.all(revisit) or not np.any(revisit)
    mask = data.negative_mask(0)
    distance = np.linalg.norm(data.positions[:, :2] - data.positions[0, :2], axis=1)
    assert np.all(mask[data.env_ids != data.env_ids[0]])
    assert np.array_equal(
        mask[data.env_ids == data.env_ids[0]],
        distance[data.env_ids == data.env_ids[0]] > config.negative_distance,
    )
    with pytest.raises(BadDataset, match='positive_iou'):
        # one lap, submaps 6 m apart: no pair overlaps that much
        lap = synthetic_sequence('forest_c', 'seq01', synthetic_world(4), 12, 0.0, loops=1)
        TrainingSet([lap], tiny_training(positive_iou=0.99))


def test_plans_are_deterministic_and_mine_hard_negatives(sequences) -> None:
    config = tiny_training(batch_size=6, negatives=2, mining_pool=2)
    data = TrainingSet(sequences, config)
    plan = plan_step(data, config, 1, 7, None)
    rows, angles = plan.indices, plan.angles
    again = plan_step(data, config, 1, 7, None)
    assert np.array_equal(rows, again.indices) and np.array_equal(angles, again.angles)
    assert np.array_equal(plan.seeds, again.seeds) and not plan.places
    assert not np.array_equal(rows, plan_step(data, config, 1, 8, None).indices)
    assert np.all(np.abs(angles) < math.pi) and np.std(angles) > 0.5
    rng = np.random.default_rng(0)
    descriptors = rng.normal(size=(len(data), 8)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    rows = plan_step(data, config, 2, 3, descriptors).indices
    for row in rows:
        query, positive, negatives = row[0], row[1], row[2:]
        assert positive in data.positives[query]
        candidates = np.flatnonzero(data.negative_mask(query))
        hardest = candidates[np.argsort(-(descriptors[candidates] @ descriptors[query]))[:2]]
        assert set(negatives) == set(hardest)


def test_stage_configs() -> None:
    config = ForestLPRConfig()
    band = band_bev_config(config.bev)
    assert (band.num_slices, band.slice_height, band.z_min, band.z_max) == (1, 5.0, 1.0, 6.0)
    single = single_variant_config(config)
    assert single.model.variant == 'single' and single.bev.num_slices == 1
    assert stage_channels(1, 5) == slice(5, 6) and stage_channels(2, 5) == slice(0, 5)
    with pytest.raises(BadConfig, match='negative_distance'):
        TrainingConfig(negative_distance=5.0, positive_search_radius=8.0)


# ---------------------------------------------------------------------------------------------
# the trainer


def _trainer(tmp_path, sequences, training, name='run', variant='paper'):
    from forestlpr_ros.training.trainer import Trainer

    data = TrainingSet(sequences[:1] + sequences[2:], training)
    return Trainer(
        tiny_config(variant), training, data, sequences[1:2], tmp_path / name, progress=False
    )


def test_two_stage_run_writes_checkpoints_and_metrics(tmp_path, sequences) -> None:
    from forestlpr_ros.model.checkpoint import load_checkpoint

    summary = _trainer(tmp_path, sequences, tiny_training()).run()
    out = tmp_path / 'run'
    assert summary['step'] == 4 and not summary['stopped']
    for name in (
        'train_state.pt',
        'stage1.pt',
        'best.pt',
        'last.pt',
        'metrics.json',
        'train_config.json',
    ):
        assert (out / name).exists(), name
    metrics = json.loads((out / 'metrics.json').read_text())
    assert [e['stage'] for e in metrics['history']] == [1, 2]
    assert all(0.0 <= e['val']['intra_r1'] <= 1.0 for e in metrics['history'])
    for entry in metrics['history']:  # best.pt is chosen on the three figures, F1 included
        val = entry['val']
        three = [val[k] for k in ('intra_r1', 'intra_f1', 'inter_r1') if val[k] is not None]
        assert val['score'] == pytest.approx(np.mean(three))
    assert metrics['best']['stage'] == 2
    stage1 = load_checkpoint(out / 'stage1.pt')
    assert stage1.config.model.variant == 'single' and stage1.config.bev.num_slices == 1
    best = load_checkpoint(out / 'best.pt')
    assert best.config.model.variant == 'paper' and best.config.bev.num_slices == 5
    assert best.metadata['trained_steps'] in (2, 4)
    # stage 2 started from stage 1: the shared backbone weights moved on from stage 1's
    last = load_checkpoint(out / 'last.pt').model.state_dict()
    first = stage1.model.state_dict()
    key = 'backbone.blocks.0.attn.qkv.weight'
    assert not torch.equal(first[key], last[key])
    assert torch.allclose(first[key], last[key], atol=0.05)
    config = json.loads((out / 'train_config.json').read_text())
    assert config['training']['stage1_steps'] == 2
    assert config['pipeline']['model']['image_size'] == 32


def test_resume_reproduces_the_uninterrupted_run(tmp_path, sequences) -> None:
    training = tiny_training(stage1_steps=3, stage2_steps=2)
    _trainer(tmp_path, sequences, training, 'straight').run()
    # the resumed run loads its batches in a worker process (the straight one in-process)
    training = dataclasses.replace(training, num_workers=1, checkpoint_every=2)
    interrupted = _trainer(tmp_path, sequences, training, 'resumed')
    assert interrupted.run(stop_after=2)['stopped']  # mid stage 1
    assert (
        _trainer(tmp_path, sequences, training, 'resumed').run(resume=True, stop_after=2)['step']
        == 4
    )  # across the stage boundary
    _trainer(tmp_path, sequences, training, 'resumed').run(resume=True)
    a = torch.load(tmp_path / 'straight' / 'train_state.pt', weights_only=True)
    b = torch.load(tmp_path / 'resumed' / 'train_state.pt', weights_only=True)
    assert a['step'] == b['step'] == 5
    for key, value in a['model'].items():
        assert torch.equal(value, b['model'][key]), key
    assert torch.equal(a['descriptors'], b['descriptors'])
    # a state from another configuration is refused, not silently mixed
    other = _trainer(tmp_path, sequences, tiny_training(margin=0.1), 'resumed')
    with pytest.raises(BadCheckpoint, match='another configuration'):
        other.run(resume=True)


def test_single_variant_trains_on_the_band(tmp_path, sequences) -> None:
    from forestlpr_ros.model.checkpoint import load_checkpoint

    _trainer(
        tmp_path,
        sequences,
        tiny_training(stage1_steps=1, stage2_steps=1),
        'single',
        variant='single',
    ).run()
    best = load_checkpoint(tmp_path / 'single' / 'best.pt')
    assert best.config.model.variant == 'single' and best.config.bev.num_slices == 1


def test_cli_help_lists_train() -> None:
    from forestlpr_ros.cli.main import build_parser

    parser = build_parser()
    text = parser._subparsers._group_actions[0].choices['train'].format_help()
    assert '--resume' in text and '--init-from' in text and 'examples:' in text


def test_train_warns_when_the_preset_replaces_the_config_files_model(tmp_path, caplog) -> None:
    """The model preset replaces a --config file's model section; what it replaced (and
    --set did not restate) is named in a warning, so a fine-tune from a file's settings does
    not silently train another network."""
    from forestlpr_ros.cli.main import build_parser
    from forestlpr_ros.cli.train import pipeline_config_from_args
    from forestlpr_ros.config import ForestLPRConfig, save_config
    from forestlpr_ros.model.presets import model_preset

    model = dataclasses.replace(model_preset('cpu'), gem_p=4.0, mlp_ratio=2.0)
    save_config(ForestLPRConfig(model=model), tmp_path / 'file.yaml')
    parser = build_parser()

    def config_of(*extra: str):
        base = ['train', '--dataset', 'D', '--out', 'O', '--config', str(tmp_path / 'file.yaml')]
        return pipeline_config_from_args(parser.parse_args([*base, *extra]))

    with caplog.at_level('WARNING', logger='forestlpr_ros.cli.train'):
        assert config_of().model.gem_p == model_preset('cpu').gem_p
    assert 'gem_p, mlp_ratio' in caplog.text
    caplog.clear()
    with caplog.at_level('WARNING', logger='forestlpr_ros.cli.train'):
        assert config_of('--set', 'model.mlp_ratio=2.0').model.mlp_ratio == 2.0
    assert 'replaced these model settings' in caplog.text and 'mlp_ratio' not in caplog.text
    caplog.clear()
    with caplog.at_level('WARNING', logger='forestlpr_ros.cli.train'):
        config_of('--set', 'model.mlp_ratio=2.0', '--set', 'model.gem_p=4.0')
    assert caplog.text == ''


DDP_WORKER = """
import sys
sys.path.insert(0, {test_dir!r})
import torch
from test_training import _trainer, synthetic_sequence, synthetic_world, tiny_training
from forestlpr_ros.training.trainer import Distributed
from pathlib import Path

world = synthetic_world(1), synthetic_world(2)
sequences = [
    synthetic_sequence('forest_a', 'seq01', world[0], 24, 0.0),
    synthetic_sequence('forest_a', 'seq02', world[0], 24, 0.05),
    synthetic_sequence('forest_b', 'seq01', world[1], 24, 0.0),
]
trainer = _trainer(Path({out!r}), sequences, tiny_training(bf16=False), {name!r})
trainer.dist = Distributed.from_environment() if {ddp!r} else Distributed()
trainer.run()
if {ddp!r}:
    torch.distributed.destroy_process_group()
"""


@pytest.mark.slow
def test_ddp_under_torchrun_matches_one_process(tmp_path) -> None:
    """Two gloo ranks with one triplet each give the one-process run with two triplets."""
    import subprocess
    import sys
    from pathlib import Path

    test_dir = str(Path(__file__).parent)
    for name, ddp in (('single', False), ('ddp', True)):
        script = tmp_path / f'{name}.py'
        script.write_text(
            DDP_WORKER.format(test_dir=test_dir, out=str(tmp_path), name=name, ddp=ddp)
        )
        env = {**__import__('os').environ, 'OMP_NUM_THREADS': '1'}
        if ddp:
            command = [
                sys.executable,
                '-m',
                'torch.distributed.run',
                '--standalone',
                '--nproc-per-node',
                '2',
                str(script),
            ]
        else:
            command = [sys.executable, str(script)]
        done = subprocess.run(command, capture_output=True, text=True, timeout=240, env=env)
        assert done.returncode == 0, done.stderr[-3000:]
    a = torch.load(tmp_path / 'single' / 'train_state.pt', weights_only=True)
    b = torch.load(tmp_path / 'ddp' / 'train_state.pt', weights_only=True)
    assert a['step'] == b['step'] == 4
    # Adam turns rounding differences of the all-reduced gradients into differences of up to
    # a fraction of the learning rate (3e-4); the runs are the same well below that.
    for key, value in a['model'].items():
        assert torch.allclose(value, b['model'][key], atol=1e-4), key


# ---------------------------------------------------------------------------------------------
# the on-disk BEV cache (real preprocessing: CSF, height normalisation, BEV)


def _write_dataset(root, count: int = 3) -> None:
    from forestlpr_ros.bench.clouds import forest_like_cloud
    from forestlpr_ros.io.pcd import write_pcd
    from forestlpr_ros.io.poses import write_poses_csv

    for name in ('seq01', 'seq02'):
        folder = root / 'forest' / name
        (folder / 'Clouds').mkdir(parents=True)
        stamps = (1_700_000_000 + np.arange(count)).astype(np.int64) * 10**9
        poses = np.stack([pose_xy_yaw(2.0 * i, 0.0, 0.0) for i in range(count)])
        for i, stamp in enumerate(stamps):
            cloud = forest_like_cloud(20_000, seed=i)
            write_pcd(folder / 'Clouds' / f'{stamp}.pcd', cloud)
        write_poses_csv(folder / 'poses.csv', stamps, poses)


@pytest.mark.slow
def test_cache_is_built_once_per_dataset_and_configuration(tmp_path) -> None:
    from forestlpr_ros.bev import bev_slices
    from forestlpr_ros.config import with_overrides
    from forestlpr_ros.io.dataset import find_sequences, load_sequence
    from forestlpr_ros.preprocessing import Preprocessor
    from forestlpr_ros.training.data import load_cached_dataset

    _write_dataset(tmp_path / 'data')
    config = ForestLPRConfig()
    cache = tmp_path / 'cache'
    cached = load_cached_dataset(
        tmp_path / 'data', config, cache, voxel_size=2.0, workers=2, progress=False
    )
    assert [s.label for s in cached] == ['forest/seq01', 'forest/seq02']
    first = cached[0]
    # uint8 on disk (half of float16): 32 worlds of 200 submaps take 0.55 GB
    assert first.slices.shape == (3, 6, 120, 120) and first.slices.dtype == np.uint8
    assert np.all(first.valid)
    # channel 0..4 are the model's slices, channel 5 the whole band, as computed directly
    # (cache workers run one OpenMP thread; CSF's result depends slightly on the count)
    sequence = load_sequence(find_sequences(tmp_path / 'data' / 'forest' / 'seq01')[0])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        points = Preprocessor(config.preprocess).run(sequence.load_points(1)).points
    finally:
        torch.set_num_threads(threads)
    expected = bev_slices(points, config.bev)
    assert np.abs(decode_bev(first.slices[1, :5]) - expected).max() < 0.5 / 255 + 2e-3
    band = bev_slices(points, band_bev_config(config.bev))
    assert np.abs(decode_bev(first.slices[1, 5:]) - band).max() < 0.5 / 255 + 2e-3
    assert first.keys(0).size > 100 and np.all(np.diff(first.keys(0)) > 0)
    folders = sorted(p.name for p in cache.iterdir())
    again = load_cached_dataset(tmp_path / 'data', config, cache, voxel_size=2.0, progress=False)
    assert sorted(p.name for p in cache.iterdir()) == folders  # read back, not rebuilt
    assert np.array_equal(again[1].slices, cached[1].slices)
    # another voxel size adds voxel sets only (coarser voxels: fewer keys), same slices
    coarse = load_cached_dataset(tmp_path / 'data', config, cache, voxel_size=4.0, progress=False)
    assert sorted(p.name for p in cache.iterdir()) == folders
    assert 0 < coarse[0].keys(0).size < first.keys(0).size
    assert coarse[0].slices.filename == first.slices.filename
    # another configuration is another cache
    other = with_overrides(config, {'bev.resolution': 1.0})
    load_cached_dataset(
        tmp_path / 'data', other, cache, voxel_size=2.0, progress=False, sequences=['seq01']
    )
    assert len(list(cache.iterdir())) == len(folders) + 1


def test_ablation_starts_from_another_runs_stage1(tmp_path, sequences) -> None:
    """--init-from a ForestLPR checkpoint: an ablation variant shares the stage-1 weights."""
    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.training.trainer import Trainer

    _trainer(
        tmp_path,
        sequences,
        tiny_training(stage1_steps=1, stage2_steps=0),
        'base',
        variant='single',
    ).run()
    stage1 = tmp_path / 'base' / 'best.pt'
    training = tiny_training(stage1_steps=0, stage2_steps=1, lr_stage2=0.0)
    data = TrainingSet(sequences[:1] + sequences[2:], training)
    Trainer(
        tiny_config('maxpool'),
        training,
        data,
        sequences[1:2],
        tmp_path / 'maxpool',
        init_from=stage1,
        progress=False,
    ).run()
    source = load_checkpoint(stage1).model.state_dict()
    result = load_checkpoint(tmp_path / 'maxpool' / 'last.pt')
    assert result.config.model.variant == 'maxpool'
    for key, value in result.model.state_dict().items():
        assert torch.equal(value, source[key]), key  # learning rate 0: nothing moved


def test_a_run_continues_from_another_runs_training_state(tmp_path, sequences) -> None:
    """--init-from a train_state.pt: the new run starts at that state's model (its step)."""
    from forestlpr_ros.errors import BadCheckpoint
    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.training.trainer import Trainer

    _trainer(tmp_path, sequences, tiny_training(stage1_steps=2, stage2_steps=0), 'first').run()
    state = tmp_path / 'first' / 'train_state.pt'
    saved = torch.load(state, map_location='cpu', weights_only=True)
    training = tiny_training(stage1_steps=1, stage2_steps=0, lr_stage1=0.0)
    trainer = Trainer(
        tiny_config(),
        training,
        TrainingSet(sequences[:1] + sequences[2:], training),
        sequences[1:2],
        tmp_path / 'second',
        init_from=state,
        progress=False,
    )
    trainer.run()
    result = load_checkpoint(tmp_path / 'second' / 'last.pt').model.state_dict()
    for key, value in result.items():
        assert torch.equal(value, saved['model'][key]), key  # learning rate 0: nothing moved
    saved['format'] = 999
    torch.save(saved, tmp_path / 'other_version.pt')
    trainer.init_from = tmp_path / 'other_version.pt'
    with pytest.raises(BadCheckpoint, match='not a training state of this version'):
        trainer._init_from_file(trainer.build_model(1), 1)


def test_cache_key_tells_worlds_with_equal_names_and_stamps_apart(tmp_path) -> None:
    from types import SimpleNamespace

    from forestlpr_ros.config import ForestLPRConfig
    from forestlpr_ros.training.data import sequence_cache_key

    stamps = np.array([10, 20, 30], np.int64)

    def world(name: str, size: int) -> SimpleNamespace:
        paths = []
        for stamp in stamps:
            path = tmp_path / name / f'{stamp}.pcd'
            path.parent.mkdir(parents=True, exist_ok=True)
            if not path.exists():
                path.write_bytes(b'x' * size)
            paths.append(path)
        return SimpleNamespace(env='venman', name='01', stamps_ns=stamps, cloud_paths=paths)

    config = ForestLPRConfig()
    seed_a, seed_b = world('seed_a', 100), world('seed_b', 120)
    assert sequence_cache_key(seed_a, config) == sequence_cache_key(world('seed_a', 100), config)
    assert sequence_cache_key(seed_a, config) != sequence_cache_key(seed_b, config)


# ---------------------------------------------------------------------------------------------
# the campaign's levers: pair losses over P places x K views, BEV augmentation


def _unit(*angles: float) -> torch.Tensor:
    return torch.tensor([[math.cos(a), math.sin(a)] for a in angles])


def test_multi_similarity_loss_matches_hand_computation() -> None:
    from forestlpr_ros.training.loss import multi_similarity_loss

    # two places of two views; place 0 views at 0 and 0.4 rad, place 1 at 1.0 and 1.2 rad
    descriptors = _unit(0.0, 0.4, 1.0, 1.2)
    labels = torch.tensor(
        [[0, 1, -1, -1], [1, 0, -1, -1], [-1, -1, 0, 1], [-1, -1, 1, 0]], dtype=torch.int8
    )
    alpha, beta, base, margin = 2.0, 50.0, 0.5, 0.1
    loss, stats = multi_similarity_loss(
        descriptors, labels, alpha=alpha, beta=beta, base=base, mining_margin=margin
    )
    sim = (descriptors @ descriptors.T).numpy()
    expected = []
    for i in range(4):
        pos = [j for j in range(4) if labels[i, j] > 0]
        neg = [j for j in range(4) if labels[i, j] < 0]
        hardest_pos, hardest_neg = min(sim[i, pos]), max(sim[i, neg])
        keep_neg = [j for j in neg if sim[i, j] + margin > hardest_pos]
        keep_pos = [j for j in pos if sim[i, j] - margin < hardest_neg]
        term = math.log1p(sum(math.exp(-alpha * (sim[i, j] - base)) for j in keep_pos)) / alpha
        term += math.log1p(sum(math.exp(beta * (sim[i, j] - base)) for j in keep_neg)) / beta
        expected.append(term)
    assert float(loss) == pytest.approx(float(np.mean(expected)), rel=1e-5)
    assert stats['d_pos'] == pytest.approx(float(1 - np.mean([sim[0, 1], sim[2, 3]])), rel=1e-5)
    # well separated places with tight views: nothing is mined, the loss is 0
    apart, _ = multi_similarity_loss(_unit(0.0, 0.01, 3.0, 3.01), labels)
    assert float(apart) == 0.0
    # the closer the other place, the larger the loss
    near, _ = multi_similarity_loss(_unit(0.0, 0.2, 0.3, 0.5), labels)
    assert float(near) > float(loss)


def test_info_nce_loss_matches_hand_computation_and_ignores_unlabelled_pairs() -> None:
    from forestlpr_ros.training.loss import info_nce_loss

    descriptors = _unit(0.0, 0.3, 1.0, 2.0)
    labels = torch.tensor(
        [[0, 1, -1, 0], [1, 0, -1, -1], [-1, -1, 0, 0], [0, -1, 0, 0]], dtype=torch.int8
    )
    t = 0.1
    loss, _ = info_nce_loss(descriptors, labels, temperature=t)
    sim = (descriptors @ descriptors.T).numpy()
    terms = []
    for i, j in ((0, 1), (1, 0)):
        negatives = [n for n in range(4) if labels[i, n] < 0]
        positive = math.exp(sim[i, j] / t)
        terms.append(
            -math.log(positive / (positive + sum(math.exp(sim[i, n] / t) for n in negatives)))
        )
    assert float(loss) == pytest.approx(float(np.mean(terms)), rel=1e-5)
    # anchor 1 has sample 3 as a negative: moving it close raises the loss
    moved, _ = info_nce_loss(_unit(0.0, 0.3, 1.0, 0.05), labels, temperature=t)
    assert float(moved) > float(loss)
    # anchor 0 has sample 3 unlabelled: alone, its loss does not see it move
    only_anchor_0 = torch.tensor(
        [[0, 1, -1, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]], dtype=torch.int8
    )
    a, _ = info_nce_loss(descriptors, only_anchor_0, temperature=t)
    b, _ = info_nce_loss(_unit(0.0, 0.3, 1.0, 0.05), only_anchor_0, temperature=t)
    assert float(a) == pytest.approx(float(b), rel=1e-6)


def test_place_plans_hold_distinct_places_with_positive_views(sequences) -> None:
    from forestlpr_ros.training.data import pair_labels

    config = tiny_training(loss='multi_similarity', batch_size=3, views_per_place=3)
    data = TrainingSet(sequences, config)
    plan = plan_step(data, config, 1, 5, None)
    assert plan.places and plan.indices.shape == (3, 3) == plan.seeds.shape
    again = plan_step(data, config, 1, 5, None)
    assert np.array_equal(plan.indices, again.indices)
    assert np.array_equal(plan.seeds, again.seeds)
    anchors = plan.indices[:, 0]
    for r, row in enumerate(plan.indices):
        assert all(view in data.positives[row[0]] for view in row[1:])
        for earlier in anchors[:r]:
            assert data.negative_mask(int(earlier))[row[0]]  # places are distinct
    labels = pair_labels(data, plan.indices)
    assert labels.shape == (9, 9) and np.all(np.diag(labels) == 0)
    assert np.array_equal(labels, labels.T)
    flat = plan.indices.reshape(-1)
    for i in range(9):
        for j in range(9):
            if i // 3 != j // 3:
                assert labels[i, j] == (-1 if data.negative_mask(int(flat[i]))[flat[j]] else 0)
            elif i != j and (i % 3 == 0 or j % 3 == 0):
                assert labels[i, j] == 1  # a place's query and its positives
    # with descriptors the second place is among the most similar queries to the first
    rng = np.random.default_rng(0)
    descriptors = rng.normal(size=(len(data), 8)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    hard = plan_step(data, dataclasses.replace(config, mining_pool=3), 2, 5, descriptors)
    first, second = hard.indices[0, 0], hard.indices[1, 0]
    candidates = data.queries[data.negative_mask(int(first))[data.queries]]
    closest = candidates[np.argsort(-(descriptors[candidates] @ descriptors[first]))[:3]]
    assert second in closest


def test_place_plans_draw_their_places_from_batch_worlds(sequences) -> None:
    config = tiny_training(loss='multi_similarity', batch_size=3, batch_worlds=1)
    data = TrainingSet(sequences, config)
    rng = np.random.default_rng(0)
    descriptors = rng.normal(size=(len(data), 8)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    drawn = set()
    for step in range(12):
        anchors = plan_step(data, config, 1, step, descriptors if step % 2 else None).indices[:, 0]
        envs = data.env_ids[anchors]
        # the step's world first; another only once no place of it is apart from the batch's
        first_other = np.flatnonzero(envs != envs[0])
        if first_other.size:
            r = int(first_other[0])
            world = np.flatnonzero(data.env_ids == envs[0])
            apart = np.ones(len(data), bool)
            for a in anchors[:r]:
                apart &= data.apart_mask(int(a))
            assert not np.any(apart[np.intersect1d(world, data.queries)])
        drawn.add(int(envs[0]))
    assert drawn == {0, 1}  # every environment is drawn at times
    with pytest.raises(BadConfig, match='batch_worlds needs a pair loss'):
        tiny_training(batch_worlds=1)
    with pytest.raises(BadConfig, match='batch_worlds must be >= 0'):
        tiny_training(loss='multi_similarity', batch_worlds=-1)


def test_neighbours_share_batches_and_rank_behind_positives(sequences) -> None:
    from forestlpr_ros.training.data import pair_labels
    from forestlpr_ros.training.loss import (
        NEIGHBOUR,
        neighbour_ranking_loss,
        without_neighbours,
    )

    config = tiny_training(
        loss='multi_similarity', batch_size=4, views_per_place=2, neighbour_distance=10.0
    )
    data = TrainingSet(sequences, config)
    xy = data.positions[:, :2]
    for sample in (0, 5, 30):
        near = data.neighbour_mask(sample)
        metres = np.linalg.norm(xy - xy[sample], axis=1)
        same_env = data.env_ids == data.env_ids[sample]
        assert np.array_equal(near, same_env & (metres > 10.0) & (metres <= 15.0))
        assert near.any() and not np.any(near & data.negative_mask(sample))
    rng = np.random.default_rng(0)
    descriptors = rng.normal(size=(len(data), 8)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    found = 0
    for step in range(6):
        plan = plan_step(data, config, 1, step, descriptors)
        anchors = plan.indices[:, 0]
        for r in range(1, anchors.size):
            assert all(data.apart_mask(int(a))[anchors[r]] for a in anchors[:r])
        labels = pair_labels(data, plan.indices)
        flat = plan.indices.reshape(-1)
        for i in range(flat.size):
            for j in range(flat.size):
                if i // 2 == j // 2:
                    continue
                expected = 0
                if data.negative_mask(int(flat[i]))[flat[j]]:
                    expected = -1
                elif data.neighbour_mask(int(flat[i]))[flat[j]]:
                    expected = NEIGHBOUR
                assert labels[i, j] == expected
        found += int((labels == NEIGHBOUR).sum())
        pairs = without_neighbours(torch.from_numpy(labels))
        assert not torch.any(pairs == NEIGHBOUR)
        assert torch.equal(
            pairs[torch.from_numpy(labels) != NEIGHBOUR],
            torch.from_numpy(labels)[torch.from_numpy(labels) != NEIGHBOUR],
        )
    assert found > 0  # the hard-mined places are neighbours at times
    # anchor 0, positive 1, neighbour 2: the hinge on s_an - s_ap + margin
    labels = torch.tensor([[0, 1, NEIGHBOUR], [1, 0, 0], [NEIGHBOUR, 0, 0]], dtype=torch.int8)
    close = _unit(0.0, 0.3, 0.2)
    loss, violated = neighbour_ranking_loss(close, labels, margin=0.05)
    s = close @ close.T
    assert float(loss) == pytest.approx(float(s[0, 2] - s[0, 1] + 0.05), rel=1e-5)
    assert violated == 1.0
    ranked, violated = neighbour_ranking_loss(_unit(0.0, 0.1, 1.5), labels, margin=0.05)
    assert float(ranked) == 0.0 and violated == 0.0
    none, _ = neighbour_ranking_loss(close, without_neighbours(labels))
    assert float(none) == 0.0
    with pytest.raises(BadConfig, match='neighbour_distance'):
        tiny_training(loss='multi_similarity', neighbour_distance=20.0)
    with pytest.raises(BadConfig, match='pair loss'):
        tiny_training(neighbour_distance=10.0)


def test_turn_consistency_adds_each_query_turned_and_pulls_it_in(sequences) -> None:
    from forestlpr_ros.training.data import pair_labels
    from forestlpr_ros.training.loss import turn_consistency_loss

    plain = tiny_training(loss='multi_similarity', batch_size=3, views_per_place=2)
    turned = dataclasses.replace(plain, turn_consistency=0.5)
    data = TrainingSet(sequences, plain)
    base = plan_step(data, plain, 1, 5, None)
    plan = plan_step(data, turned, 1, 5, None)
    assert plan.indices.shape == (3, 3) == plan.angles.shape
    assert np.array_equal(plan.indices[:, :2], base.indices)  # the same places and views
    assert np.array_equal(plan.indices[:, 2], plan.indices[:, 0])  # the query again
    assert np.all(plan.angles[:, 2] != plan.angles[:, 0])  # under another turn
    labels = pair_labels(data, plan.indices)
    assert np.all(labels[np.arange(0, 9, 3), np.arange(2, 9, 3)] == 1)
    same = _unit(0.0, 0.3, 0.0, 1.0, 1.2, 1.0).reshape(2, 3, 2)
    assert float(turn_consistency_loss(same)) == pytest.approx(0.0, abs=1e-6)
    apart = _unit(0.0, 0.3, 0.5, 1.0, 1.2, 1.0).reshape(2, 3, 2)
    assert float(turn_consistency_loss(apart)) == pytest.approx((1 - math.cos(0.5)) / 2)
    with pytest.raises(BadConfig, match='pair loss'):
        tiny_training(turn_consistency=1.0)


def test_augmentations_do_what_they_say_and_are_seeded() -> None:
    from forestlpr_ros.training.augment import augment_batch, degrade

    grid = 120
    images = np.zeros((1, 5, grid, grid), np.float32)
    images[0, :, 60, 90] = 1.0  # a trunk 15 m east of the sensor (0.5 m cells)
    images[0, 2, 30:90, 30:90] = 0.5
    angles = np.zeros(1, np.float32)
    seeds = np.array([7], np.int64)
    # a shift of exactly 4 m moves the trunk by 8 cells (none of the others are on)
    shifted = augment_batch(images, angles, seeds, tiny_training(shift_m=4.0), cell_m=0.5).numpy()[
        0, 0
    ]
    rows, cols = np.nonzero(shifted > 0.05)
    centre = np.array(
        [
            np.average(rows, weights=shifted[rows, cols]),
            np.average(cols, weights=shifted[rows, cols]),
        ]
    )
    moved = np.hypot(centre[0] - 60, centre[1] - 90) * 0.5
    assert 0.0 < moved <= 4.0 + 0.5
    same = augment_batch(images, angles, seeds, tiny_training(shift_m=4.0), cell_m=0.5)
    assert np.array_equal(same.numpy()[0, 0], shifted)  # seeded: the same image again
    # a 90-degree sector is blanked about the sensor with probability 1
    occluded = degrade(
        images[0],
        np.random.default_rng(3),
        tiny_training(occlusion_probability=1.0, occlusion_deg=90.0),
    )
    blanked = (images[0, 2] > 0) & (occluded[2] == 0)
    assert 0.2 < blanked.sum() / (images[0, 2] > 0).sum() < 0.3
    # density dropout removes about that fraction of occupied cells, noise keeps [0, 1]
    thinned = degrade(images[0], np.random.default_rng(4), tiny_training(density_dropout=0.3))
    kept = (thinned[2] > 0).sum() / (images[0, 2] > 0).sum()
    assert 0.65 < kept < 0.75
    noisy = degrade(images[0], np.random.default_rng(5), tiny_training(density_noise=0.2))
    assert noisy.min() >= 0.0 and noisy.max() <= 1.0 and np.std(noisy[2][images[0, 2] > 0]) > 0.05
    # slice jitter blends a slice with a neighbour: mass moves between slices, none is made
    jittered = degrade(images[0], np.random.default_rng(6), tiny_training(slice_jitter=0.5))
    assert not np.allclose(jittered[1], images[0, 1]) or not np.allclose(jittered[3], images[0, 3])
    assert jittered[2].sum() <= images[0, 2].sum() + 1e-3
    # the band (one channel) has no neighbour slice: jitter leaves it alone
    band = degrade(images[0, :1], np.random.default_rng(6), tiny_training(slice_jitter=0.5))
    assert np.array_equal(band, images[0, :1])


def test_pair_loss_run_with_augmentation_trains_and_resumes_exactly(tmp_path, sequences) -> None:
    levers = dict(
        loss='infonce',
        views_per_place=2,
        shift_m=2.0,
        occlusion_probability=0.5,
        density_dropout=0.1,
        density_noise=0.1,
        slice_jitter=0.3,
        turn_consistency=0.5,
        neighbour_distance=10.0,
    )
    training = tiny_training(stage1_steps=2, stage2_steps=2, **levers)
    _trainer(tmp_path, sequences, training, 'straight').run()
    metrics = json.loads((tmp_path / 'straight' / 'metrics.json').read_text())
    assert all(np.isfinite(e['loss']) and e['loss'] > 0 for e in metrics['history'])
    assert all(-1.0 <= e['turn_cos'] <= 1.0 for e in metrics['history'])
    assert all(0.0 <= e['neighbour_violated'] <= 1.0 for e in metrics['history'])
    resumed = dataclasses.replace(training, num_workers=1)
    assert _trainer(tmp_path, sequences, resumed, 'resumed').run(stop_after=3)['stopped']
    _trainer(tmp_path, sequences, resumed, 'resumed').run(resume=True)
    a = torch.load(tmp_path / 'straight' / 'train_state.pt', weights_only=True)
    b = torch.load(tmp_path / 'resumed' / 'train_state.pt', weights_only=True)
    for key, value in a['model'].items():
        assert torch.equal(value, b['model'][key]), key


def test_resume_on_more_worlds_mines_afresh(tmp_path, sequences) -> None:
    """A campaign resumes on the worlds simulated since: the old mining descriptors (of
    fewer samples) are dropped, not indexed out of range."""
    from forestlpr_ros.training.trainer import Trainer

    training = tiny_training(stage1_steps=2, stage2_steps=3, mining_refresh_steps=2)
    _trainer(tmp_path, sequences, training, 'grow').run(stop_after=3)
    more = TrainingSet(sequences, training)  # all three sequences now
    trainer = Trainer(
        tiny_config(), training, more, sequences[1:2], tmp_path / 'grow', progress=False
    )
    assert trainer.run(resume=True)['step'] == 5
    state = torch.load(tmp_path / 'grow' / 'train_state.pt', weights_only=True)
    assert state['descriptors'] is None or state['descriptors'].shape[0] == len(more)


def test_learning_curve_of_a_run_has_steps_minutes_and_recall(tmp_path, sequences) -> None:
    from forestlpr_ros.training.curves import learning_curve, main

    _trainer(tmp_path, sequences, tiny_training(), 'curve').run()
    rows = learning_curve(tmp_path / 'curve')
    assert [r['step'] for r in rows] == [2, 4] and [r['stage'] for r in rows] == [1, 2]
    assert rows[0]['wall_min'] <= rows[1]['wall_min']
    assert all(0.0 <= r['intra_r1'] <= 100.0 for r in rows)
    assert main([str(tmp_path / 'curve'), '--json']) == 0
    assert main([str(tmp_path / 'missing')]) == 2


@pytest.mark.slow
def test_heldout_scores_come_from_the_pipelines_descriptors(tmp_path, capsys) -> None:
    """The campaign's quick scoring reads the BEV cache: its descriptors are those of the
    node's path (preprocess, BEV, DescriptorExtractor) up to the cache's 1/255 rounding, for a
    multi-slice and a band checkpoint, and it reports the protocol's metrics."""
    from synthetic_forest import loop_trajectory, make_forest
    from synthetic_forest import synthetic_sequence as synthetic_clouds

    from forestlpr_ros.bev import bev_slices
    from forestlpr_ros.config import with_overrides
    from forestlpr_ros.io.dataset import find_sequences, load_sequence
    from forestlpr_ros.io.pcd import write_pcd
    from forestlpr_ros.io.poses import write_poses_csv
    from forestlpr_ros.model.checkpoint import load_checkpoint, save_checkpoint
    from forestlpr_ros.model.inference import DescriptorExtractor
    from forestlpr_ros.model.network import build_model
    from forestlpr_ros.preprocessing import Preprocessor
    from forestlpr_ros.training.data import load_cached_dataset
    from forestlpr_ros.training.heldout import checkpoint_channels
    from forestlpr_ros.training.heldout import main as heldout_main
    from forestlpr_ros.training.trainer import _describe_array

    root = tmp_path / 'data'
    forest = make_forest(seed=2)
    for name, (count, laps, seed) in {'S-01': (16, 2, 0), 'S-02': (8, 1, 1)}.items():
        stamps_ns, poses = loop_trajectory(count, laps=laps, seed=seed)
        clouds = synthetic_clouds(forest, stamps_ns, poses, seed=seed, num_points=20_000)
        folder = root / 'grove' / name
        (folder / 'Clouds').mkdir(parents=True)
        for stamp, cloud in zip(stamps_ns, clouds):
            write_pcd(folder / 'Clouds' / f'{stamp}.pcd', cloud)
        write_poses_csv(folder / 'poses.csv', stamps_ns, poses)
    config = with_overrides(
        ForestLPRConfig(model=TINY_MODEL), {'preprocess.csf.cloth_resolution': 1.0}
    )
    paper, single = tmp_path / 'paper.pt', tmp_path / 'single.pt'
    save_checkpoint(paper, build_model(config.model, 5, seed=0), config)
    band = single_variant_config(config)
    save_checkpoint(single, build_model(band.model, 1, seed=1), band)
    cache = tmp_path / 'bev'
    code = heldout_main(
        ['--dataset', str(root), '--cache-dir', str(cache), '--time-window-s', '5',
         '--checkpoint', str(paper), '--checkpoint', str(single)]
    )  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0, captured.err
    scores = json.loads(captured.out)
    for path in (paper, single):
        result = scores[str(path)]
        assert set(result['intra']) == {'grove/S-01'} and set(result['inter']) == {'grove'}
        assert 0 <= result['intra_r1'] <= 1 and 0 <= result['inter_r1'] <= 1
    sequences = load_cached_dataset(root, config, cache, voxel_size=2.0, progress=False)
    raw = load_sequence(find_sequences(root / 'grove' / 'S-01')[0])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the cache workers
    try:
        points = [Preprocessor(config.preprocess).run(raw.load_points(i)).points for i in range(4)]
    finally:
        torch.set_num_threads(threads)
    for path in (paper, single):
        loaded = load_checkpoint(path)
        channels = checkpoint_channels(loaded.config, config)
        cached = _describe_array(loaded.model, sequences[0].slices[:4], channels)
        extractor = DescriptorExtractor(loaded.model, loaded.config, precision='fp32')
        direct = extractor.describe_batch([bev_slices(p, loaded.config.bev) for p in points])
        cosine = np.sum(cached * np.asarray(direct), axis=1)
        assert np.all(cosine > 0.999), (path.name, cosine)
    with pytest.raises(BadCheckpoint, match='neither'):
        checkpoint_channels(with_overrides(config, {'bev.num_slices': 3}), config)


def test_a_run_is_lengthened_by_resuming_with_more_steps(tmp_path, sequences) -> None:
    short = tiny_training(stage1_steps=2, stage2_steps=0)
    assert _trainer(tmp_path, sequences, short, 'long').run()['step'] == 2
    longer = dataclasses.replace(short, stage1_steps=4)
    summary = _trainer(tmp_path, sequences, longer, 'long').run(resume=True)
    assert summary['step'] == 4
    metrics = json.loads((tmp_path / 'long' / 'metrics.json').read_text())
    assert [e['step'] for e in metrics['history']] == [2, 4]
    # into stage 2, then a stage 1 that would cover the saved stage-2 step is refused
    two = dataclasses.replace(longer, stage2_steps=2)
    assert _trainer(tmp_path, sequences, two, 'long').run(resume=True, stop_after=1)['step'] == 5
    wrong = dataclasses.replace(two, stage1_steps=8)
    with pytest.raises(BadCheckpoint, match='stage 1'):
        _trainer(tmp_path, sequences, wrong, 'long').run(resume=True)


def test_learned_whitening_turns_apart_what_views_of_one_place_share():
    """Places differ along a few directions, views of a place along others and by more: the
    raw nearest neighbour is often another place, the whitened one the same place; the
    within-place covariance becomes the identity (no shrinkage)."""
    from forestlpr_ros.training.whitening import fit_whitening, matching_pairs

    rng = np.random.default_rng(0)
    places, views, dim = 60, 4, 16
    centres = np.zeros((places, dim))
    centres[:, :4] = rng.normal(0.0, 1.0, (places, 4))
    noise = np.zeros((places, views, dim))
    noise[..., 4:] = rng.normal(0.0, 3.0, (places, views, dim - 4))
    noise[..., :4] = rng.normal(0.0, 0.05, (places, views, 4))
    x = (centres[:, None] + noise).reshape(-1, dim)
    place = np.repeat(np.arange(places), views)
    first, second = matching_pairs(
        np.column_stack([place * 10.0, np.zeros(len(place))]),
        np.arange(len(place)) * 100.0,
        np.zeros(len(place), int),
        positive_m=3.0,
        time_window_s=30.0,
    )
    assert np.all(place[first] == place[second]) and len(first) == places * 6
    mean, matrix = fit_whitening(x, x[first] - x[second], shrinkage=0.0)

    def accuracy(descriptors):
        unit = descriptors / np.linalg.norm(descriptors, axis=1, keepdims=True)
        similarity = unit @ unit.T
        np.fill_diagonal(similarity, -np.inf)
        return np.mean(place[similarity.argmax(axis=1)] == place)

    within = (x[first] - x[second]) @ matrix.T
    np.testing.assert_allclose(within.T @ within / len(within), np.eye(dim), atol=1e-6)
    assert accuracy(x - x.mean(0)) < 0.5 < 0.9 < accuracy((x - mean) @ matrix.T)


def test_whitening_turned_pairs_describe_the_turned_images():
    """The whitening's turned copies (``--yaw-pairs``) are the descriptors of the images as the
    training's augmentation turns them: unturned at 0, a quarter turn at pi / 2; a weight
    that is not positive is refused."""
    from forestlpr_ros.model.network import build_model
    from forestlpr_ros.training.trainer import _describe_array
    from forestlpr_ros.training.whitening import describe_turned, whitened_checkpoint

    model = build_model(TINY_MODEL, 3, seed=0).eval()
    grid = TINY_MODEL.image_size
    rng = np.random.default_rng(0)
    images = (rng.random((3, 4, grid, grid)) < 0.2).astype(np.float32)
    channels = slice(0, 3)
    plain = _describe_array(model, images, channels)
    np.testing.assert_allclose(
        describe_turned(model, images, channels, np.zeros(3)), plain, atol=1e-5
    )
    quarter = describe_turned(model, images, channels, np.full(3, math.pi / 2))
    expected = (images, np.rot90(images, k=1, axes=(2, 3)), np.rot90(images, k=-1, axes=(2, 3)))
    turned = [_describe_array(model, np.ascontiguousarray(e), channels) for e in expected[1:]]
    errors = [np.abs(quarter - t).max() for t in turned]
    assert min(errors) < 1e-4, errors
    with pytest.raises(BadDataset, match='yaw_weight'):
        whitened_checkpoint('missing.pt', [], '', 'out.pt', yaw_weight=0.0)


def test_random_moves_fill_the_disc_or_lie_along_the_heading():
    from forestlpr_ros.training.augment import random_moves

    anywhere = random_moves(np.random.default_rng(0), 2000, 2.0, 30.0)
    ahead = random_moves(np.random.default_rng(0), 2000, 2.0, 30.0, along='heading')
    assert anywhere.dtype == np.float32 and np.hypot(*anywhere.T).max() <= 2.0 / 30.0 + 1e-6
    assert np.abs(anywhere[:, 0]).max() > 0.05 and np.abs(anywhere[:, 1]).max() > 0.05
    assert np.all(ahead[:, 0] == 0.0)  # along the image rows only, ahead and behind
    assert (ahead[:, 1] > 0).mean() > 0.4 and (ahead[:, 1] < 0).mean() > 0.4
    np.testing.assert_allclose(np.abs(ahead[:, 1]), np.hypot(*anywhere.T), rtol=1e-6)


def test_whitening_shifted_pairs_describe_the_moved_images():
    """``--shift-pairs``' copies: the images moved by whole cells give the descriptors of the
    images rolled by those cells (zeros coming in); a shift that is not positive is refused."""
    from forestlpr_ros.model.network import build_model
    from forestlpr_ros.training.trainer import _describe_array
    from forestlpr_ros.training.whitening import describe_turned, whitened_checkpoint

    model = build_model(TINY_MODEL, 3, seed=0).eval()
    grid = TINY_MODEL.image_size
    rng = np.random.default_rng(0)
    images = (rng.random((3, 4, grid, grid)) < 0.2).astype(np.float32)
    channels = slice(0, 3)
    cell = 2.0 / grid  # one cell in half image widths
    moved = describe_turned(
        model, images, channels, np.zeros(3), shifts=np.tile([[2 * cell, 0.0]], (3, 1))
    )
    rolled = np.zeros_like(images)
    rolled[..., :-2] = images[..., 2:]  # the content moves towards -x by two cells
    np.testing.assert_allclose(moved, _describe_array(model, rolled, channels), atol=1e-4)
    assert np.abs(moved - _describe_array(model, images, channels)).max() > 1e-3
    with pytest.raises(BadDataset, match='shift_m'):
        whitened_checkpoint('missing.pt', [], '', 'out.pt', shift_pairs=1, shift_m=0.0)


# ---------------------------------------------------------------------------------------------
# distilling the yaw-averaged teacher into one pass


def _polar_teacher(tmp_path, **model_settings):
    from dataclasses import replace

    from forestlpr_ros.model.checkpoint import save_checkpoint
    from forestlpr_ros.model.network import build_model

    model_config = replace(TINY_MODEL, stem='polar', pooling='rings', **model_settings)
    config = ForestLPRConfig(model=model_config)
    path = tmp_path / 'teacher.pt'
    model = build_model(config.model, 5, seed=3)
    with torch.no_grad():  # trained-looking attention bias, so that turns change the output
        model.azimuth_bias.azimuth.normal_(0.0, 0.5)
    save_checkpoint(path, model, config)
    return path


def test_distillation_targets_are_the_teachers_phase_average(tmp_path, sequences) -> None:
    """The targets are the teacher's descriptors with P phases (before any whitening), the
    student a one-phase unwhitened checkpoint of the same network."""
    from dataclasses import replace

    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.model.network import build_model
    from forestlpr_ros.training.distill import STUDENT_FILE, TARGETS_FILE, distill
    from forestlpr_ros.training.trainer import _describe_array, transfer_weights

    teacher_path = _polar_teacher(tmp_path)
    out = tmp_path / 'distill'
    summary = distill(
        teacher_path, sequences[:2], out, phases=3, steps=2, batch_size=4, save_every=2,
        probe_every=2, probe_count=6, log=lambda line: None,
    )  # fmt: skip
    assert summary['step'] == 2 and 0.0 <= summary['loss'] <= 2.0
    assert -1.0 <= summary['cos_to_teacher'] <= 1.0
    targets = np.load(out / TARGETS_FILE)
    assert targets.shape == (48, TINY_MODEL.output_dim)
    teacher = load_checkpoint(teacher_path)
    phased = build_model(replace(teacher.config.model, yaw_phases=3), 5, seed=0)
    transfer_weights(teacher.model, phased)
    expected = _describe_array(phased, sequences[1].slices[:5], slice(0, 5))
    np.testing.assert_allclose(targets[24:29], expected, atol=1e-5)
    one_phase = _describe_array(teacher.model, sequences[1].slices[:5], slice(0, 5))
    assert np.abs(targets[24:29] - one_phase).max() > 1e-3  # the phases do change it
    student = load_checkpoint(out / STUDENT_FILE)
    assert student.config.model.yaw_phases == 1 and not student.config.model.whitening
    assert student.metadata['distillation']['phases'] == 3


def test_distillation_teacher_averages_over_shifts(tmp_path, sequences) -> None:
    """With ``shift_m`` (and one phase) the target is the normalised mean of the teacher's
    unit descriptors of the BEV and of its four copies moved by +-shift_m along x and y."""
    import torch.nn.functional as F

    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.model.network import transform_images
    from forestlpr_ros.training.data import decode_bev
    from forestlpr_ros.training.distill import TARGETS_FILE, distill, shift_offsets

    teacher_path = _polar_teacher(tmp_path)
    out = tmp_path / 'shifted'
    summary = distill(
        teacher_path, sequences[:1], out, phases=1, shift_m=2.0, canonical_yaw=4, steps=2,
        batch_size=4, save_every=2, probe_every=2, probe_count=4, log=lambda line: None,
    )  # fmt: skip
    assert -1.0 <= summary['cos_shifted_to_unshifted'] <= 1.0
    student = load_checkpoint(out / 'last.pt')
    assert student.config.model.canonical_yaw == 4
    assert student.metadata['distillation']['shift_m'] == 2.0
    teacher = load_checkpoint(teacher_path)
    size = teacher.config.bev.size
    offsets = shift_offsets(2.0, size)
    assert offsets[1] == (2.0 / (size / 2.0), 0.0) and len(offsets) == 5
    images = torch.from_numpy(decode_bev(sequences[0].slices[:3, 0:5]))
    teacher.model.eval()
    with torch.no_grad():
        total = 0.0
        for dx, dy in offsets:
            moved = transform_images(images, torch.zeros(3), torch.tensor([[dx, dy]] * 3))
            total = total + F.normalize(teacher.model(moved.clamp(0.0, 1.0)), dim=-1)
        expected = F.normalize(total, dim=-1).numpy()
        plain = F.normalize(teacher.model(images), dim=-1).numpy()
    targets = np.load(out / TARGETS_FILE)
    np.testing.assert_allclose(targets[:3], expected, atol=1e-5)
    assert np.abs(targets[:3] - plain).max() > 1e-3  # the shifts do change it


def test_a_heading_shift_checkpoint_teaches_its_average_and_keeps_it_through_whitening(
    tmp_path, sequences
) -> None:
    """``model.heading_shifts`` on the teacher: its averaged descriptors are the targets (one
    phase, no --shift-m needed) and the student runs one pass; the whitening of such a
    checkpoint describes single passes and the result keeps the shifts."""
    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.training.data import decode_bev
    from forestlpr_ros.training.distill import TARGETS_FILE, distill
    from forestlpr_ros.training.settings import with_model_settings
    from forestlpr_ros.training.whitening import fit_configs

    plain_path = _polar_teacher(tmp_path)
    shifted_path = tmp_path / 'shifted.pt'
    with_model_settings(plain_path, {'heading_shifts': [3.0]}, shifted_path)
    out = tmp_path / 'heading'
    distill(
        shifted_path, sequences[:1], out, phases=1, steps=2, batch_size=4, save_every=2,
        probe_every=2, probe_count=4, log=lambda line: None,
    )  # fmt: skip
    assert load_checkpoint(out / 'last.pt').config.model.heading_shifts == ()
    images = torch.from_numpy(decode_bev(sequences[0].slices[:3, 0:5]))
    with torch.no_grad():
        expected = load_checkpoint(shifted_path).model.eval()(images).numpy()
    np.testing.assert_allclose(np.load(out / TARGETS_FILE)[:3], expected, atol=1e-5)
    describing, result = fit_configs(load_checkpoint(shifted_path).config.model, 2)
    assert describing.heading_shifts == () and not describing.whitening
    assert result.heading_shifts == (3.0,) and result.whitening and result.yaw_phases == 2


def test_distillation_in_the_whitened_space_keeps_the_whitening(tmp_path, sequences) -> None:
    """``whitened``: the targets are the checkpoint's own whitened descriptors (averaged over
    the shifts), the student keeps the same fixed whitening; refused without one."""
    from dataclasses import replace

    from forestlpr_ros.model.checkpoint import load_checkpoint, save_checkpoint
    from forestlpr_ros.model.network import build_model
    from forestlpr_ros.training.distill import TARGETS_FILE, distill, shift_averaged, shift_offsets
    from forestlpr_ros.training.trainer import _describe_array

    model_config = replace(TINY_MODEL, stem='polar', pooling='rings', whitening=True)
    config = ForestLPRConfig(model=model_config)
    model = build_model(model_config, 5, seed=3)
    with torch.no_grad():
        model.azimuth_bias.azimuth.normal_(0.0, 0.5)
        model.whitening_mean.normal_(0.0, 0.1)
        model.whitening_matrix.add_(0.3 * torch.randn(16, 16))
    path = tmp_path / 'whitened.pt'
    save_checkpoint(path, model, config)
    out = tmp_path / 'distill'
    distill(
        path, sequences[:1], out, phases=1, shift_m=1.5, whitened=True, steps=1, batch_size=4,
        save_every=1, probe_every=1, probe_count=4, log=lambda line: None,
    )  # fmt: skip
    teacher = load_checkpoint(path).model
    averaged = shift_averaged(teacher, shift_offsets(1.5, config.bev.size))
    expected = _describe_array(averaged, sequences[0].slices[:4], slice(0, 5))
    np.testing.assert_allclose(np.load(out / TARGETS_FILE)[:4], expected, atol=1e-5)
    student = load_checkpoint(out / 'last.pt')
    assert student.config.model.whitening and student.metadata['distillation']['whitened']
    torch.testing.assert_close(student.model.whitening_matrix, teacher.whitening_matrix)
    plain = _polar_teacher(tmp_path)
    with pytest.raises(BadCheckpoint, match='no whitening'):
        distill(plain, sequences[:1], tmp_path / 'x', shift_m=1.0, whitened=True)


def test_a_student_of_fewer_blocks_keeps_their_weights_and_renumbers_the_levels() -> None:
    from dataclasses import replace

    from forestlpr_ros.model.network import build_model
    from forestlpr_ros.training.distill import block_weights, kept_blocks
    from forestlpr_ros.training.trainer import rebuilt

    config = replace(TINY_MODEL, depth=4, levels=(2, 4))
    teacher = build_model(config, 5, seed=3)
    student_config = kept_blocks(config, (1, 2, 4))
    assert student_config.depth == 3 and student_config.levels == (2, 3)
    student = rebuilt(block_weights(teacher.state_dict(), (1, 2, 4)), student_config, 5)
    torch.testing.assert_close(
        student.backbone.blocks[2].mlp.fc1.weight, teacher.backbone.blocks[3].mlp.fc1.weight
    )
    torch.testing.assert_close(student.projection.weight, teacher.projection.weight)
    assert len(block_weights(teacher.state_dict(), (1, 2, 4))) < len(teacher.state_dict())
    refused = (((1, 3), 'leave out the levels'), ((2, 1, 4), 'increasing'), ((0, 4), 'in'))
    for bad, match in refused:
        with pytest.raises(BadDataset, match=match):
            kept_blocks(config, bad)


def test_a_mimicking_student_starts_at_the_teacher_on_its_own_turned_input(
    tmp_path, sequences
) -> None:
    """``mimic``: the teacher describes the student's own (turned) input, so a student of all
    the teacher's blocks starts at cosine 1 on every turned probe; with fewer blocks it does
    not, and the saved student has the smaller depth."""
    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.training.distill import distill

    teacher_path = _polar_teacher(tmp_path, depth=3, levels=(1, 3))
    common = dict(
        phases=1, mimic=True, steps=1, batch_size=4, lr=1e-12, save_every=1, probe_every=1,
        probe_count=4, log=lambda line: None,
    )  # fmt: skip
    whole = distill(teacher_path, sequences[:1], tmp_path / 'all', blocks=(1, 2, 3), **common)
    assert whole['cos_to_teacher'] == pytest.approx(1.0, abs=1e-4)
    fewer = distill(teacher_path, sequences[:1], tmp_path / 'fewer', blocks=(1, 3), **common)
    assert fewer['cos_to_teacher'] < 0.99
    student = load_checkpoint(tmp_path / 'fewer' / 'last.pt')
    assert student.config.model.depth == 2 and student.config.model.levels == (1, 2)
    assert student.metadata['distillation']['blocks'] == [1, 3]
    with pytest.raises(BadDataset, match='no teacher shifts'):
        distill(teacher_path, sequences[:1], tmp_path / 'x', shift_m=1.0, mimic=True)
    from forestlpr_ros.training.settings import with_model_settings

    shifted = tmp_path / 'shifted.pt'
    with_model_settings(teacher_path, {'heading_shifts': [2.0]}, shifted)
    with pytest.raises(BadDataset, match='no teacher shifts'):
        distill(shifted, sequences[:1], tmp_path / 'x', blocks=(1, 3), mimic=True)


def test_distillation_resumes_exactly_and_refuses_bad_arguments(tmp_path, sequences) -> None:
    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.training.distill import STUDENT_FILE, distill

    teacher_path = _polar_teacher(tmp_path)
    common = dict(phases=2, batch_size=4, save_every=2, probe_every=4, probe_count=4)
    quiet = dict(log=lambda line: None)
    distill(teacher_path, sequences, tmp_path / 'whole', steps=4, **common, **quiet)
    distill(teacher_path, sequences, tmp_path / 'parts', steps=2, **common, **quiet)
    distill(teacher_path, sequences, tmp_path / 'parts', steps=4, resume=True, **common, **quiet)
    whole = load_checkpoint(tmp_path / 'whole' / STUDENT_FILE)
    parts = load_checkpoint(tmp_path / 'parts' / STUDENT_FILE)
    assert whole.weights_digest == parts.weights_digest
    with pytest.raises(BadDataset, match='at least 2 yaw phases, a shift'):
        distill(teacher_path, sequences, tmp_path / 'x', phases=1, **quiet)
    with pytest.raises(BadDataset, match='student_shift_m'):
        distill(teacher_path, sequences, tmp_path / 'x', shift_m=1.0, student_shift_m=-1.0)
    with pytest.raises(BadDataset, match='fewer than a batch'):
        distill(teacher_path, sequences[:1], tmp_path / 'x', batch_size=100, **quiet)
    from forestlpr_ros.model.checkpoint import save_checkpoint
    from forestlpr_ros.model.network import build_model

    patch = tmp_path / 'patch.pt'
    save_checkpoint(patch, build_model(TINY_MODEL, 5, seed=0), ForestLPRConfig(model=TINY_MODEL))
    with pytest.raises(BadCheckpoint, match='polar stem'):
        distill(patch, sequences, tmp_path / 'x', **quiet)


def test_canonical_yaw_is_turned_on_without_touching_the_weights(tmp_path, sequences) -> None:
    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.training.canonical import main, with_canonical_yaw

    teacher_path = _polar_teacher(tmp_path)
    before = load_checkpoint(teacher_path)
    out = tmp_path / 'canonical.pt'
    assert with_canonical_yaw(teacher_path, 4, out) == before.weights_digest
    after = load_checkpoint(out)
    assert after.config.model.canonical_yaw == 4
    assert after.metadata['model_settings']['source_digest'] == before.weights_digest
    images = torch.from_numpy(np.asarray(sequences[0].slices[:3, 0:5], np.float32) / 255.0)
    with torch.no_grad():
        assert (after.model.eval()(images) - before.model.eval()(images)).abs().max() > 1e-6
    assert main(['--checkpoint', str(teacher_path), '--order', '3', '--out', str(out)]) == 2
    assert load_checkpoint(out).config.model.canonical_yaw == 4  # the refused one wrote nothing


def test_model_settings_change_test_time_options_only_and_keep_the_weights(
    tmp_path, sequences
) -> None:
    """``training.settings``: heading shifts (and yaw phases) set on a trained checkpoint; the
    weights digest stays, the descriptor changes; a setting that needs other weights or a
    bad value is refused and writes nothing."""
    from forestlpr_ros.errors import BadConfig
    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.training.settings import main, with_model_settings

    teacher_path = _polar_teacher(tmp_path)
    before = load_checkpoint(teacher_path)
    out = tmp_path / 'shifted.pt'
    changes = {'heading_shifts': [2.0], 'yaw_phases': 2}
    assert with_model_settings(teacher_path, changes, out) == before.weights_digest
    after = load_checkpoint(out)
    assert after.config.model.heading_shifts == (2.0,) and after.config.model.yaw_phases == 2
    assert after.metadata['model_settings'] == {
        'heading_shifts': [2.0],  # stored as JSON
        'yaw_phases': 2,
        'source_digest': before.weights_digest,
    }
    images = torch.from_numpy(np.asarray(sequences[0].slices[:3, 0:5], np.float32) / 255.0)
    with torch.no_grad():
        assert (after.model.eval()(images) - before.model.eval()(images)).abs().max() > 1e-6
    with pytest.raises(BadConfig, match='without retraining'):
        with_model_settings(teacher_path, {'depth': 2}, tmp_path / 'deep.pt')
    assert not (tmp_path / 'deep.pt').exists()
    bad = ['--checkpoint', str(teacher_path), '--set', 'heading_shifts=[0]', '--out', str(out)]
    assert main(bad) == 2
    assert load_checkpoint(out).config.model.heading_shifts == (2.0,)  # nothing written
    assert main(['--checkpoint', str(teacher_path), '--set', 'nonsense', '--out', str(out)]) == 2


def test_error_breakdown_bins_wrong_answers_by_metres() -> None:
    from forestlpr_ros.training.errors import sequence_errors, similarity_by_distance

    xy = np.array([[0, 0], [10, 0], [20, 0], [0.5, 0], [10.5, 0], [30, 0]], float)
    stamps = np.array([0, 10, 20, 40, 50, 60], float)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(6, 4))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[3] = 0.9 * d[1] + 0.1 * d[0]  # the revisit of submap 0 looks like submap 1, 9.5 m off
    d[4] = d[1] + 0.05 * d[4]  # the revisit of submap 1 finds it
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    out = sequence_errors(d, xy, stamps, time_window_s=30.0)
    assert (out['revisits'], out['queries'], out['r1']) == (2, 3, 0.5)
    assert out['missed_revisits_by_m']['8-15 m'] == 1
    assert sum(out['missed_revisits_by_m'].values()) == 1
    assert out['neighbour_nearer'] == 0.5  # query 3 has submap 1 nearer; query 4 does not
    pairs = similarity_by_distance(d, xy, stamps, 30.0)
    assert sum(len(v) for v in pairs.values()) == 6  # pairs more than 30 s apart, once each
    assert pairs['0-3 m'] == pytest.approx([float(d[0] @ d[3]), float(d[1] @ d[4])])
