"""`forestlpr train`: the paper's two-stage training on a Wild-Places-layout dataset."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import time
from pathlib import Path

from forestlpr_ros.cli.common import add_config_options, print_json

SUMMARY = 'train the ForestLPR model (two stages, triplet loss, hard negatives)'

EPILOG = """examples:
  forestlpr train --dataset data/train --val-dataset data/val \\
      --out results/train_cpu --preset cpu --stage1-steps 400 --stage2-steps 200
  forestlpr train --dataset data/train --out results/train_cpu --resume
  forestlpr train --dataset DIR --out results/maxpool --variant maxpool --stage1-steps 0 \\
      --init-from results/train_cpu/stage1.pt      # ablation sharing the stage-1 weights
  torchrun --nproc-per-node 4 -m forestlpr_ros.cli.main train --dataset DIR --out DIR

  forestlpr train --dataset DIR --out DIR --loss multi_similarity --views-per-place 3 \
      --shift-m 3 --occlusion-probability 0.5 --set model.stem=conv   # campaign levers

--loss triplet (default, the paper's) or a loss over every pair of --batch-size places x
--views-per-place views (multi_similarity, infonce with --temperature). --shift-m,
--occlusion-probability, --density-dropout, --density-noise and --slice-jitter augment the
BEV images (all off by default). Stage 1 trains on the single BEV of the whole band, stage 2
the multi-BEV model end to end (initialised from stage 1). Every --checkpoint-every steps
the state is saved; --resume continues from it. best.pt (best validation score), last.pt,
stage1.pt, train_config.json and metrics.json are written to --out. BEV tensors are cached
in --cache-dir per dataset and configuration.
"""

# CLI flag -> TrainingConfig field
_TRAINING_FLAGS = {
    'seed': int,
    'stage1_steps': int,
    'stage2_steps': int,
    'batch_size': int,
    'stage2_batch_size': int,
    'negatives': int,
    'margin': float,
    'lr_stage1': float,
    'lr_stage2': float,
    'positive_iou': float,
    'voxel_size': float,
    'negative_distance': float,
    'mining_refresh_steps': int,
    'checkpoint_every': int,
    'steps_per_epoch': int,
    'val_time_window_s': float,
    'num_workers': int,
    'threads': int,
    'loss': str,
    'views_per_place': int,
    'temperature': float,
    'shift_m': float,
    'occlusion_probability': float,
    'density_dropout': float,
    'density_noise': float,
    'slice_jitter': float,
}


def default_cache_dir() -> Path:
    base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return Path(base) / 'forestlpr_ros' / 'bev'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        '--dataset',
        required=True,
        action='append',
        metavar='DIR',
        help='training data: a folder of environments, one environment or one '
        'sequence (Wild-Places layout); repeatable (each root holds its own worlds)',
    )
    parser.add_argument(
        '--sequences', metavar='A,B', help='only these sequences (name or env/name)'
    )
    parser.add_argument(
        '--val-dataset',
        action='append',
        metavar='DIR',
        help='held-out validation sequences (validation R@1 per epoch); repeatable',
    )
    parser.add_argument('--val-sequences', metavar='A,B', help='filter for --val-dataset')
    parser.add_argument('--out', required=True, metavar='DIR', help='run folder')
    parser.add_argument(
        '--cache-dir',
        metavar='DIR',
        default=None,
        help=f'BEV tensor cache (default {default_cache_dir()})',
    )
    parser.add_argument(
        '--cache-workers',
        type=int,
        default=2,
        metavar='N',
        help='processes that preprocess submaps into the cache (default 2)',
    )
    parser.add_argument(
        '--preset',
        choices=['cpu', 'paper'],
        default='cpu',
        help="model preset (default cpu): it replaces a --config file's model section (a "
        'warning names what differs); --set model.* still overrides it',
    )
    parser.add_argument(
        '--variant',
        choices=['paper', 'single', 'concat', 'maxpool', 'no_interaction'],
        help="model variant (ablation); default: the preset's",
    )
    add_config_options(parser)
    group = parser.add_argument_group('training (forestlpr_ros.training.config.TrainingConfig)')
    for name, kind in _TRAINING_FLAGS.items():
        group.add_argument(
            f'--{name.replace("_", "-")}', dest=name, type=kind, default=None, metavar='X'
        )
    group.add_argument(
        '--no-rotation', action='store_true', help='disable z-rotation augmentation'
    )
    group.add_argument(
        '--train-set',
        action='append',
        default=[],
        metavar='KEY=VALUE',
        help='set any other TrainingConfig field, e.g. --train-set mining_pool=32',
    )
    parser.add_argument('--resume', action='store_true', help='continue from --out/train_state.pt')
    parser.add_argument(
        '--init-from',
        metavar='FILE',
        help="initialise the first stage from a ForestLPR checkpoint (e.g. another run's "
        'stage1.pt: an ablation sharing stage 1) or a timm DeiT file (deit_*_distilled '
        'layout); default: random initialisation',
    )
    parser.add_argument(
        '--stop-after',
        type=int,
        metavar='N',
        help='save and stop after N steps of this invocation',
    )
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')
    parser.add_argument('--json', action='store_true', help='print the summary as JSON')
    parser.set_defaults(func=run)


def pipeline_config_from_args(args: argparse.Namespace):
    """YAML/defaults -> model preset -> --variant -> --set overrides."""
    from forestlpr_ros.config import flatten, load_config, parse_override, with_overrides
    from forestlpr_ros.model.presets import model_preset

    loaded = load_config(args.config)
    config = dataclasses.replace(loaded, model=model_preset(args.preset))
    if args.variant:
        config = dataclasses.replace(
            config, model=dataclasses.replace(config.model, variant=args.variant)
        )
    overrides = dict(parse_override(item) for item in args.set or [])
    config = with_overrides(config, overrides) if overrides else config
    final = flatten(config.model)
    replaced = sorted(k for k, v in flatten(loaded.model).items() if final[k] != v)
    if args.config and replaced:  # the built-in model section is the preset's to replace
        logging.getLogger(__name__).warning(
            'the %s preset replaced these model settings of %s: %s (restate them with --set '
            'model.KEY=VALUE to keep them)',
            args.preset,
            args.config,
            ', '.join(replaced),
        )
    return config


def training_config_from_args(args: argparse.Namespace):
    from forestlpr_ros.config import from_dict, parse_override, to_dict
    from forestlpr_ros.training.config import TrainingConfig

    values = to_dict(TrainingConfig())
    for name in _TRAINING_FLAGS:
        if getattr(args, name, None) is not None:
            values[name] = getattr(args, name)
    if args.no_rotation:
        values['rotation_augmentation'] = False
    values.update(dict(parse_override(item) for item in args.train_set))
    return from_dict(TrainingConfig, values, 'training')


def _names(text: str | None) -> list[str] | None:
    return [part.strip() for part in text.split(',') if part.strip()] if text else None


def run(args: argparse.Namespace) -> int:
    import torch

    from forestlpr_ros.training.data import TrainingSet, load_cached_dataset
    from forestlpr_ros.training.trainer import Distributed, Trainer

    logging.basicConfig(
        level=logging.INFO, format='%(asctime)s %(levelname)s %(name)s: %(message)s'
    )
    config = pipeline_config_from_args(args)
    training = training_config_from_args(args)
    if training.threads > 0:
        torch.set_num_threads(training.threads)
    distributed = Distributed.from_environment()
    cache_dir = Path(args.cache_dir) if args.cache_dir else default_cache_dir()
    progress = not args.no_progress
    t0 = time.monotonic()
    common = dict(
        voxel_size=training.voxel_size,
        workers=args.cache_workers,
        progress=progress and distributed.is_main,
    )
    train_sequences = load_cached_dataset(
        args.dataset, config, cache_dir, sequences=_names(args.sequences), **common
    )
    val_sequences = []
    if args.val_dataset:
        val_sequences = load_cached_dataset(
            args.val_dataset, config, cache_dir, sequences=_names(args.val_sequences), **common
        )
    cache_seconds = time.monotonic() - t0
    t0 = time.monotonic()
    train_set = TrainingSet(train_sequences, training)
    logging.getLogger(__name__).info(
        'data ready: cache %.0f s, positives %.0f s: %s',
        cache_seconds,
        time.monotonic() - t0,
        json.dumps(train_set.summary()),
    )
    trainer = Trainer(
        config,
        training,
        train_set,
        val_sequences,
        args.out,
        init_from=args.init_from,
        progress=progress,
        distributed=distributed,
        run_info={
            'dataset': [str(d) for d in args.dataset],
            'val_dataset': [str(d) for d in args.val_dataset or []],
            'preset': args.preset,
        },
    )
    summary = trainer.run(resume=args.resume, stop_after=args.stop_after)
    if distributed.is_main:
        if args.json:
            print_json(summary)
        else:
            best = summary.get('best') or {}
            stopped = ' (stopped; --resume continues)' if summary['stopped'] else ''
            print(
                f'trained {summary["step"]}/{summary["total_steps"]} steps in '
                f'{summary["seconds"]:.0f} s{stopped}; best validation score '
                f'{best.get("score")!r} at step {best.get("step")!r}; files in '
                f'{summary["out_dir"]}'
            )
    if distributed.world_size > 1:
        torch.distributed.destroy_process_group()
    return 0
