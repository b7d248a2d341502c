"""Checkpoints scored on held-out worlds from the BEV cache, in seconds instead of minutes.

``forestlpr evaluate`` preprocesses every submap again for every checkpoint (about 15 min for
the model card's 1600 evaluation submaps on the 2-core development machine); a training
campaign compares many checkpoints. This tool preprocesses the worlds once into the training
cache (uint8 BEV images) and runs the same protocol (:func:`validation_metrics`: intra R@1 and
max F1, inter R@1 and MRR, the Wild-Places metrics of ``forestlpr_ros.evaluation.metrics``) on
the cached images. The only difference from ``forestlpr evaluate`` is the cache's rounding of
the images to 1/255.

    python -m forestlpr_ros.training.heldout --dataset results/sim_data/eval \\
        --cache-dir results/sim_data/.bev_cache --time-window-s 30 \\
        --checkpoint forestlpr_ros/weights/forestlpr_cpu.pt --checkpoint results/train/x/best.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

from forestlpr_ros.config import ForestLPRConfig
from forestlpr_ros.errors import BadCheckpoint
from forestlpr_ros.training import tool
from forestlpr_ros.training.data import band_bev_config, load_cached_dataset, stage_channels


def checkpoint_channels(checkpoint_config: ForestLPRConfig, base: ForestLPRConfig) -> slice:
    """Which cached channels (of ``base``'s slices + band) a checkpoint reads."""
    num_slices = base.bev.num_slices
    if checkpoint_config.bev == base.bev:
        return stage_channels(2, num_slices)
    if checkpoint_config.bev == band_bev_config(base.bev):
        return stage_channels(1, num_slices)
    raise BadCheckpoint(
        f'checkpoint BEV {checkpoint_config.bev!r} is neither the cache slices nor their band'
    )


def cache_config(config: ForestLPRConfig) -> ForestLPRConfig:
    """The configuration the BEV cache is made with for a checkpoint of ``config``: the cache
    holds the full slices and their band, so a single-variant checkpoint's BEV (the band of
    the multi-slice configuration) reads the default slices' cache."""
    if config.bev.num_slices == 1:
        return dataclasses.replace(config, bev=ForestLPRConfig().bev)
    return config


def cached_worlds(
    checkpoint: Any,
    dataset: str | list[str],
    cache_dir: str,
    workers: int = 1,
    progress: bool = False,
) -> tuple[ForestLPRConfig, list]:
    """The cache configuration of a loaded checkpoint and the cached sequences under
    ``dataset`` (built first where missing)."""
    base = cache_config(checkpoint.config)
    sequences = load_cached_dataset(
        dataset, base, cache_dir, voxel_size=2.0, workers=workers, progress=progress
    )
    return base, sequences


def score_checkpoints(
    checkpoints: list[str],
    dataset: str | list[str],
    cache_dir: str,
    *,
    time_window_s: float,
    threshold_m: float = 3.0,
    workers: int = 1,
    progress: bool = False,
) -> dict[str, Any]:
    """``{checkpoint path: validation_metrics(...)}`` on the sequences under ``dataset``
    (one folder or several)."""
    import torch

    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.training.mining import bf16_available
    from forestlpr_ros.training.trainer import validation_metrics

    loaded = [load_checkpoint(path) for path in checkpoints]
    base, sequences = cached_worlds(loaded[0], dataset, cache_dir, workers, progress)
    bf16 = bf16_available(torch.device('cpu'))
    out = {}
    for path, checkpoint in zip(checkpoints, loaded):
        if checkpoint.config.preprocess != base.preprocess:
            raise BadCheckpoint(
                f'{path!r} was made with another preprocessing than {checkpoints[0]!r}'
            )
        channels = checkpoint_channels(checkpoint.config, base)
        out[path] = validation_metrics(
            checkpoint.model,
            sequences,
            channels,
            time_window_s=time_window_s,
            threshold_m=threshold_m,
            bf16=bf16,
        )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--checkpoint', action='append', required=True, metavar='FILE')
    parser.add_argument(
        '--dataset', action='append', required=True, metavar='DIR', help='repeat for several'
    )
    parser.add_argument('--cache-dir', required=True, metavar='DIR')
    parser.add_argument('--time-window-s', type=float, default=30.0)
    parser.add_argument('--threshold-m', type=float, default=3.0)
    parser.add_argument('--workers', type=int, default=1)
    tool.add_threads_option(parser)
    args = parser.parse_args(argv)
    tool.use_threads(args.threads)
    return tool.run_tool(
        lambda: score_checkpoints(
            args.checkpoint,
            args.dataset,
            str(Path(args.cache_dir)),
            time_window_s=args.time_window_s,
            threshold_m=args.threshold_m,
            workers=args.workers,
            progress=tool.progress_wanted(),
        ),
        tool.print_result,
    )


if __name__ == '__main__':
    sys.exit(main())
