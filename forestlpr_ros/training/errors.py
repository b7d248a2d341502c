"""Where a checkpoint's intra-sequence errors lie, in metres: the campaign's diagnosis.

For every sequence of the held-out worlds (the BEV cache of :mod:`.heldout`, the same
protocol: 30 s window, 3 m revisits): the revisit queries whose top-1 is wrong, binned by
how far that top-1 lies from the query; the false positives at the sequence's max-F1
threshold, binned the same way; the share of revisit queries with a *neighbour* (a submap
8-25 m away) nearer in descriptor space than the nearest true match; and the cosine
similarity of all pairs more than the time window apart, by their distance. On the
simulated worlds (trajectories within about 25 x 25 m) almost every error lies 8-25 m from
the query, the distance the training's negatives (> 25 m) never reach within a world.

``python -m forestlpr_ros.training.errors --checkpoint FILE --dataset DIR --cache-dir DIR
[--json]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from forestlpr_ros.training import tool

#: Distance bins (m) of the errors and of the similarity table.
BINS_M = (0.0, 3.0, 5.0, 8.0, 15.0, 25.0, 40.0, float('inf'))
NEIGHBOUR_M = (8.0, 25.0)


def _bin_labels() -> list[str]:
    return [
        f'{low:g}-{high:g} m' if np.isfinite(high) else f'>{low:g} m'
        for low, high in zip(BINS_M[:-1], BINS_M[1:])
    ]


def _histogram(metres: np.ndarray) -> dict[str, int]:
    counts, _ = np.histogram(np.asarray(metres, np.float64), bins=np.array(BINS_M))
    return dict(zip(_bin_labels(), counts.tolist()))


def sequence_errors(
    descriptors: np.ndarray,
    positions: np.ndarray,
    stamps_s: np.ndarray,
    *,
    time_window_s: float,
    threshold_m: float = 3.0,
) -> dict[str, Any]:
    """The error breakdown of one sequence (descriptors (N, D) L2-normalised, positions
    (N, 2|3) or poses, stamps (N,) s); see the module docstring."""
    from forestlpr_ros.evaluation import metrics

    xy = metrics.planar_positions(positions)
    top1, dist = metrics.intra_top1_from_descriptors(descriptors, stamps_s, time_window_s)
    result = metrics.evaluate_intra(
        xy, stamps_s, top1, dist, time_window_s=time_window_s, threshold_m=threshold_m
    )
    accepted = result.top1_distance < result.best_threshold
    _, sizes = metrics.intra_windows(stamps_s, time_window_s)
    gaps = []
    for q in np.flatnonzero(sizes > 0):
        metres = np.linalg.norm(xy[: sizes[q]] - xy[q], axis=1)
        near = (metres > NEIGHBOUR_M[0]) & (metres < NEIGHBOUR_M[1])
        if metres.min() >= threshold_m or not near.any():
            continue
        cosine = 1.0 - descriptors[: sizes[q]] @ descriptors[q]
        gaps.append(float(cosine[near].min() - cosine[metres < threshold_m].min()))
    return {
        'r1': result.r1,
        'f1': result.f1,
        'revisits': result.num_revisits,
        'queries': result.num_queries,
        'missed_revisits_by_m': _histogram(result.top1_geo_m[result.is_revisit & ~result.correct]),
        'false_positives_by_m': _histogram(result.top1_geo_m[accepted & ~result.correct]),
        'neighbour_nearer': float(np.mean(np.array(gaps) < 0)) if gaps else None,
        'neighbour_gap_median': float(np.median(gaps)) if gaps else None,
    }


def similarity_by_distance(
    descriptors: np.ndarray, positions: np.ndarray, stamps_s: np.ndarray, time_window_s: float
) -> dict[str, list[float]]:
    """Cosine similarity of the pairs more than ``time_window_s`` apart (each once), per
    distance bin: ``{bin: similarities}`` (the caller pools sequences)."""
    from forestlpr_ros.evaluation import metrics

    xy = metrics.planar_positions(positions)
    metres = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    apart = np.abs(stamps_s[:, None] - stamps_s[None]) > time_window_s
    apart &= np.triu(np.ones_like(apart), k=1)  # each pair once
    similarity = descriptors @ descriptors.T
    out = {}
    for label, low, high in zip(_bin_labels(), BINS_M[:-1], BINS_M[1:]):
        chosen = apart & (metres >= low) & (metres < high)
        out[label] = similarity[chosen].tolist()
    return out


def checkpoint_errors(
    checkpoint: str, dataset: str, cache_dir: str, *, time_window_s: float = 30.0
) -> dict[str, Any]:
    """``{'sequences': {label: sequence_errors}, 'similarity_by_m': {bin: {pairs,
    quartiles}}}`` for a checkpoint on the cached worlds under ``dataset``."""
    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.training.heldout import cached_worlds, checkpoint_channels
    from forestlpr_ros.training.trainer import _describe_array

    loaded = load_checkpoint(checkpoint)
    base, sequences = cached_worlds(loaded, dataset, cache_dir)
    channels = checkpoint_channels(loaded.config, base)
    per_sequence, pooled = {}, {label: [] for label in _bin_labels()}
    for sequence in sequences:
        descriptors = _describe_array(loaded.model, sequence.slices, channels)
        stamps_s = sequence.stamps_ns * 1e-9
        per_sequence[sequence.label] = sequence_errors(
            descriptors, sequence.poses, stamps_s, time_window_s=time_window_s
        )
        for label, values in similarity_by_distance(
            descriptors, sequence.poses, stamps_s, time_window_s
        ).items():
            pooled[label].extend(values)
    similarity = {
        label: {
            'pairs': len(values),
            'quartiles': np.percentile(values, [25, 50, 75]).round(3).tolist() if values else None,
        }
        for label, values in pooled.items()
    }
    return {'sequences': per_sequence, 'similarity_by_m': similarity}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog='python -m forestlpr_ros.training.errors', description=__doc__.splitlines()[0]
    )
    parser.add_argument('--checkpoint', required=True, metavar='FILE')
    parser.add_argument('--dataset', required=True, metavar='DIR')
    parser.add_argument('--cache-dir', required=True, metavar='DIR')
    parser.add_argument('--time-window-s', type=float, default=30.0)
    parser.add_argument('--json', action='store_true')
    args = parser.parse_args(argv)
    return tool.run_tool(
        lambda: checkpoint_errors(
            args.checkpoint,
            args.dataset,
            str(Path(args.cache_dir)),
            time_window_s=args.time_window_s,
        ),
        tool.print_result if args.json else print_report,
    )


def print_report(report: dict[str, Any]) -> None:
    """:func:`checkpoint_errors`' report, a line per sequence and per distance bin."""
    for label, row in report['sequences'].items():
        print(
            f'{label}: R@1 {row["r1"]:.3f}, max F1 {row["f1"]:.3f}; missed revisits by m '
            f'{row["missed_revisits_by_m"]}; false positives at max F1 by m '
            f'{row["false_positives_by_m"]}; neighbour nearer {row["neighbour_nearer"]}'
        )
    for label, row in report['similarity_by_m'].items():
        print(f'similarity {label}: {row["pairs"]} pairs, quartiles {row["quartiles"]}')


if __name__ == '__main__':
    sys.exit(main())
