"""Fit a checkpoint's descriptor whitening on training worlds (learned whitening).

A descriptor trained on a few thousand submaps is nearly collapsed: views of one place and
of different places differ along few directions, and a cosine distance weighs every
direction alike. The learned whitening of Radenovic et al. (ECCV 2016, "CNN image retrieval
learns from BoW") fixes that in closed form from matching pairs, no gradient steps:

1. ``C_S``: the covariance of the differences of matching descriptors (submaps of one
   training world less than ``--positive-m`` apart, in different sequences or more than
   ``--time-window-s`` apart), shrunk towards its mean variance by ``--shrinkage``;
   with ``--yaw-pairs K``, also the differences between each submap and K copies of its
   BEV turned by random yaws (weighted by ``--yaw-weight``), so that what a turn of the
   robot changes is scaled down too; ``--shift-pairs K --shift-m S`` likewise with copies
   moved by up to S m (``--shift-along heading``: along the sensor's x axis only);
   ``--yaw-phases P`` fits the whitening of the model with ``model.yaw_phases`` P (its
   descriptors averaged over P turns inside a sector); a checkpoint's
   ``model.heading_shifts`` stay in the result, and the fit describes single passes (the
   whitening applies to each pass before their average);
2. ``W = C_S^(-1/2)``: what varies between views of one place is scaled down;
3. the eigenvectors ``U`` of the covariance of all whitened training descriptors, largest
   first: ``P = U^T W``, and the descriptor becomes ``L2Norm(P (G - m))``, ``m`` the mean
   training descriptor. The dimension stays D.

The result is the same network with ``model.whitening`` on and ``P``, ``m`` in its buffers:
a new checkpoint (new descriptor identity), weights otherwise unchanged. Only training
worlds are read; held-out worlds stay held out.

    python -m forestlpr_ros.training.whitening --checkpoint results/train/x/best.pt \\
        --dataset results/sim_data/train/venman_s104 ... --cache-dir results/sim_data/.bev_cache \\
        --out results/train/x/whitened.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np

from forestlpr_ros.errors import BadDataset
from forestlpr_ros.training import tool

SHIFT_DIRECTIONS = ('any', 'heading')


def matching_pairs(
    positions: np.ndarray,
    stamps_s: np.ndarray,
    sequence_ids: np.ndarray,
    *,
    positive_m: float,
    time_window_s: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) with i < j of the submaps of one world (x-y positions (N,2)) closer than
    ``positive_m``, in different sequences or more than ``time_window_s`` apart."""
    gaps = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    apart = (sequence_ids[:, None] != sequence_ids[None]) | (
        np.abs(stamps_s[:, None] - stamps_s[None]) > time_window_s
    )
    return np.nonzero(np.triu((gaps < positive_m) & apart, 1))


def fit_whitening(
    descriptors: np.ndarray, differences: np.ndarray, shrinkage: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """(mean (D,), matrix (D,D)) of the learned whitening (module docstring) from training
    descriptors (N,D) and the differences of matching pairs (M,D), float64."""
    if len(differences) < 2:
        raise BadDataset('the whitening needs matching pairs: none found in the training worlds')
    if not 0.0 <= shrinkage <= 1.0:
        raise BadDataset(f'shrinkage must be in [0, 1], got {shrinkage!r}')
    x = np.asarray(descriptors, np.float64)
    d = np.asarray(differences, np.float64)
    mean = x.mean(axis=0)
    within = d.T @ d / len(d)
    within = (1.0 - shrinkage) * within + shrinkage * np.trace(within) / len(within) * np.eye(
        len(within)
    )
    values, vectors = np.linalg.eigh(within)
    values = np.maximum(values, values.max() * 1e-6)
    whiten = vectors @ np.diag(values**-0.5) @ vectors.T
    spread = (x - mean) @ whiten.T
    _, axes = np.linalg.eigh(spread.T @ spread / len(spread))
    return mean, axes[:, ::-1].T @ whiten


def describe_turned(
    model: Any,
    images: np.ndarray,
    channels: slice,
    angles: np.ndarray,
    batch_size: int = 16,
    shifts: np.ndarray | None = None,
) -> np.ndarray:
    """Descriptors (N, D) of cached images (N, S + 1, G, G) turned about the sensor by
    ``angles`` (N,) radians (image rotation, as the training's augmentation does), then moved
    by ``shifts`` (N, 2) in half image widths when given."""
    import torch

    from forestlpr_ros.training.augment import transform_images
    from forestlpr_ros.training.data import decode_bev

    model.eval()
    out = []
    with torch.inference_mode():
        for i in range(0, images.shape[0], batch_size):
            batch = torch.from_numpy(decode_bev(images[i : i + batch_size, channels]))
            turn = torch.from_numpy(angles[i : i + batch_size].astype(np.float32))
            move = None
            if shifts is not None:
                move = torch.from_numpy(shifts[i : i + batch_size].astype(np.float32))
            turned = transform_images(batch, turn, move).clamp_(0.0, 1.0)
            out.append(torch.nn.functional.normalize(model(turned).float(), dim=-1).numpy())
    return np.concatenate(out, axis=0)


def fit_configs(model_config, phases: int):
    """The model configuration the fit describes with (unwhitened, ``phases`` yaw phases,
    single passes) and the result's (whitened, the same phases, the source's heading
    shifts, averaged after the whitening of each pass)."""
    describing = dataclasses.replace(
        model_config.without_spectrum_head(),
        whitening=False,
        yaw_phases=phases,
        heading_shifts=(),
        heading_centre=True,
    )
    return describing, dataclasses.replace(model_config, whitening=True, yaw_phases=phases)


def whitened_checkpoint(
    checkpoint: str | Path,
    datasets: list[str],
    cache_dir: str,
    out: str | Path,
    *,
    positive_m: float = 3.0,
    time_window_s: float = 30.0,
    shrinkage: float = 0.1,
    yaw_pairs: int = 0,
    yaw_weight: float = 1.0,
    yaw_phases: int = 0,
    shift_pairs: int = 0,
    shift_m: float = 1.0,
    shift_along: str = 'any',
    seed: int = 0,
    progress: bool = False,
) -> dict[str, Any]:
    """Fit the whitening of ``checkpoint`` on ``datasets`` and save the result to ``out``
    (atomically); returns what was fitted on (also written into the checkpoint metadata)."""
    if shift_pairs < 0 or not shift_m > 0:
        raise BadDataset(
            f'need shift_pairs >= 0 and shift_m > 0, got {shift_pairs!r}, {shift_m!r}'
        )
    if shift_along not in SHIFT_DIRECTIONS:
        raise BadDataset(f'shift_along must be one of {SHIFT_DIRECTIONS!r}, got {shift_along!r}')
    if yaw_pairs < 0 or not yaw_weight > 0:
        raise BadDataset(
            f'need yaw_pairs >= 0 and yaw_weight > 0, got {yaw_pairs!r}, {yaw_weight!r}'
        )
    import torch

    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.training.augment import random_moves
    from forestlpr_ros.training.heldout import cached_worlds, checkpoint_channels
    from forestlpr_ros.training.trainer import _describe_array, rebuilt

    loaded = load_checkpoint(checkpoint)
    config = loaded.config
    phases = yaw_phases or config.model.yaw_phases
    unwhitened, whitened_config = fit_configs(config.model, phases)
    model = rebuilt(loaded.model, unwhitened, config.bev.num_slices)
    base, sequences = cached_worlds(loaded, datasets, cache_dir, progress=progress)
    channels = checkpoint_channels(config, base)
    if not sequences:
        raise BadDataset(f'no sequences under {datasets!r}')
    described = [_describe_array(model, s.slices, channels) for s in sequences]
    differences, pairs_per_world = [], {}
    for env in sorted({s.env for s in sequences}):
        members = [i for i, s in enumerate(sequences) if s.env == env]
        positions = np.concatenate([sequences[i].poses[:, :2, 3] for i in members])
        stamps = np.concatenate([sequences[i].stamps_ns * 1e-9 for i in members])
        ids = np.concatenate([np.full(len(sequences[i]), k) for k, i in enumerate(members)])
        stacked = np.concatenate([described[i] for i in members])
        first, second = matching_pairs(
            positions, stamps, ids, positive_m=positive_m, time_window_s=time_window_s
        )
        differences.append(stacked[first] - stacked[second])
        pairs_per_world[env] = int(len(first))
    rng = np.random.default_rng(seed)
    for _ in range(yaw_pairs):
        for sequence, plain in zip(sequences, described):
            angles = rng.uniform(-np.pi, np.pi, len(sequence))
            turned = describe_turned(model, sequence.slices, channels, angles)
            differences.append(np.sqrt(yaw_weight) * (plain - turned))
    half_width = config.bev.size / 2.0
    for _ in range(shift_pairs):
        for sequence, plain in zip(sequences, described):
            shifts = random_moves(rng, len(sequence), shift_m, half_width, along=shift_along)
            moved = describe_turned(
                model, sequence.slices, channels, np.zeros(len(sequence)), shifts=shifts
            )
            differences.append(plain - moved)
    mean, matrix = fit_whitening(np.concatenate(described), np.concatenate(differences), shrinkage)
    # from the source: its ring-spectrum head (the describing model has none) stays
    result = rebuilt(loaded.model, whitened_config, config.bev.num_slices)
    with torch.no_grad():
        result.whitening_mean.copy_(torch.from_numpy(mean).float())
        result.whitening_matrix.copy_(torch.from_numpy(matrix).float())
    fitted = {
        'submaps': int(sum(len(d) for d in described)),
        'pairs': int(sum(pairs_per_world.values())),
        'worlds': len(pairs_per_world),
        'positive_m': positive_m,
        'time_window_s': time_window_s,
        'shrinkage': shrinkage,
        'yaw_pairs': yaw_pairs,
        'yaw_weight': yaw_weight,
        'yaw_phases': phases,
        'shift_pairs': shift_pairs,
        'shift_m': shift_m,
        'shift_along': shift_along,
    }
    return tool.save_fit(out, loaded, checkpoint, result, whitened_config, 'whitening', fitted)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    tool.add_fit_options(parser)
    parser.add_argument('--positive-m', type=float, default=3.0)
    parser.add_argument('--time-window-s', type=float, default=30.0)
    parser.add_argument('--shrinkage', type=float, default=0.1)
    parser.add_argument(
        '--yaw-pairs', type=int, default=0, help='turned copies of each submap (0: none)'
    )
    parser.add_argument('--yaw-weight', type=float, default=1.0, help='weight of a turned pair')
    parser.add_argument(
        '--yaw-phases',
        type=int,
        default=0,
        help="the result's model.yaw_phases (0: the checkpoint's); the fit describes with it",
    )
    parser.add_argument(
        '--shift-pairs', type=int, default=0, help='moved copies of each submap (0: none)'
    )
    parser.add_argument('--shift-m', type=float, default=1.0, help='a moved copy, up to (m)')
    parser.add_argument(
        '--shift-along',
        choices=SHIFT_DIRECTIONS,
        default='any',
        help="moved copies in any direction or along the sensor's heading only",
    )
    tool.add_threads_option(parser)
    args = parser.parse_args(argv)
    tool.use_threads(args.threads)
    return tool.run_tool(
        lambda: whitened_checkpoint(
            args.checkpoint,
            args.dataset,
            args.cache_dir,
            args.out,
            positive_m=args.positive_m,
            time_window_s=args.time_window_s,
            shrinkage=args.shrinkage,
            yaw_pairs=args.yaw_pairs,
            yaw_weight=args.yaw_weight,
            yaw_phases=args.yaw_phases,
            shift_pairs=args.shift_pairs,
            shift_m=args.shift_m,
            shift_along=args.shift_along,
            progress=tool.progress_wanted(),
        ),
        tool.print_result,
    )


if __name__ == '__main__':
    sys.exit(main())
