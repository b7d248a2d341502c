"""Pictures of an evaluation (matplotlib, Agg backend; PNG files).

- ``pr_<seq>.png``: precision-recall curves of every method on one sequence, swept over the
  1000 top-1 distance thresholds (the points behind the F1 max).
- ``matches_<method>_<seq>.png``: the trajectory (x/y, metres) with the top-1 matches of the
  queries that the method accepts at its best-F1 threshold: green dots (queries) and lines (to
  their top-1) for a top-1 within the revisit distance (true), red for one further away
  (false); grey dots: revisits it missed.
- ``closures_<seq>.png`` (``forestlpr evaluate --closures``): the trajectory with the closures
  each pipeline published, a panel per method (:mod:`forestlpr_ros.evaluation.closure_plots`).
- ``r1_vs_distance_<seq>.png``: R@1 against the revisit/correctness distance, 1-10 m (the
  paper's Fig. 6); not necessarily monotonic (the denominator grows too).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from forestlpr_ros.evaluation.harness import Evaluation


def _safe(name: str) -> str:
    return re.sub(r'[^A-Za-z0-9_.-]+', '_', name)


def _pyplot():
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    return plt


def _save(plt: Any, fig: Any, path: Path) -> Path:
    """Write ``fig`` as a PNG and free it (a long evaluation draws hundreds)."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_pr_curves(evaluation: Evaluation, out_dir: Path) -> list[Path]:
    plt = _pyplot()
    written = []
    seqs = list(evaluation.sequences)
    for seq in seqs:
        fig, ax = plt.subplots(figsize=(5, 4))
        drawn = False
        for method, rows in evaluation.intra.items():
            m = rows.get(seq)
            if m is None or m.num_queries == 0:
                continue
            keep = (m.precision > 0) | (m.recall > 0)
            ax.plot(m.recall[keep], m.precision[keep], label=f'{method} (F1 {m.f1:.2f})')
            drawn = True
        ax.set(xlabel='recall', ylabel='precision', xlim=(0, 1.02), ylim=(0, 1.02))
        ax.set_title(f'{seq}: precision-recall (top-1)')
        ax.grid(alpha=0.3)
        if drawn:
            ax.legend(fontsize=8, loc='lower left')
        written.append(_save(plt, fig, out_dir / f'pr_{_safe(seq)}.png'))
    return written


def plot_matches(evaluation: Evaluation, out_dir: Path) -> list[Path]:
    plt = _pyplot()
    from matplotlib.collections import LineCollection

    written = []
    for method, rows in evaluation.intra.items():
        for seq, m in rows.items():
            xy = evaluation.positions(seq)
            fig, ax = plt.subplots(figsize=(5.5, 5))
            ax.plot(xy[:, 0], xy[:, 1], '-', color='0.7', lw=0.8, zorder=1)
            threshold = m.best_threshold if np.isfinite(m.best_threshold) else -1.0
            accepted = (m.top1_index >= 0) & (m.top1_distance < threshold)
            for flag, color, label in ((True, 'tab:green', 'true'), (False, 'tab:red', 'false')):
                pick = accepted & (m.correct == flag)
                if np.any(pick):
                    segments = np.stack([xy[m.query_index[pick]], xy[m.top1_index[pick]]], axis=1)
                    ax.add_collection(LineCollection(segments, colors=color, lw=1.0, zorder=2))
                    ax.scatter(*xy[m.query_index[pick]].T, s=10, c=color, zorder=4, label=label)
            missed = m.is_revisit & ~(accepted & m.correct)
            if np.any(missed):
                ax.scatter(*xy[m.query_index[missed]].T, s=6, c='0.35', zorder=3, label='missed')
            ax.set_aspect('equal', adjustable='datalim')
            ax.set(xlabel='x (m)', ylabel='y (m)')
            ax.set_title(f'{method} on {seq}: top-1 matches at the best-F1 threshold', fontsize=9)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=8, loc='best')
            written.append(_save(plt, fig, out_dir / f'matches_{_safe(method)}_{_safe(seq)}.png'))
    return written


def plot_r1_vs_distance(evaluation: Evaluation, out_dir: Path) -> list[Path]:
    plt = _pyplot()
    written = []
    thresholds = evaluation.settings.distance_thresholds_m
    for seq in evaluation.sequences:
        fig, ax = plt.subplots(figsize=(5, 4))
        for method, rows in evaluation.r1_vs_distance.items():
            curve = rows.get(seq)
            if curve is None:
                continue
            values = np.array([np.nan if v is None else v for v in curve], float)
            ax.plot(thresholds, 100 * values, marker='o', ms=3, label=method)
        ax.set(xlabel='distance threshold (m)', ylabel='R@1 (%)', ylim=(0, 102))
        ax.set_title(f'{seq}: intra-sequence R@1 vs distance threshold', fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc='lower right')
        written.append(_save(plt, fig, out_dir / f'r1_vs_distance_{_safe(seq)}.png'))
    return written


def write_plots(evaluation: Evaluation, out_dir: str | Path) -> list[Path]:
    """All the pictures under ``out_dir`` (created); returns the files written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if not evaluation.intra:
        return []
    return (
        plot_pr_curves(evaluation, out_dir)
        + plot_matches(evaluation, out_dir)
        + plot_r1_vs_distance(evaluation, out_dir)
    )


__all__ = ['plot_matches', 'plot_pr_curves', 'plot_r1_vs_distance', 'write_plots']


def write_closure_plots(results: Any, out_dir: str | Path) -> list[Path]:
    """``closures_<seq>.png`` for every sequence (and later session) of a
    ``closure_pipelines.ClosureEvaluations``."""
    from forestlpr_ros.evaluation.closure_plots import plot_methods

    out_dir = Path(out_dir)
    paths = []
    for rows_of in (results.results, results.sessions):
        labels = []
        for rows in rows_of.values():
            labels += [label for label in rows if label not in labels]
        for label in labels:
            runs, earlier = {}, {}
            sequence = None
            for method, rows in rows_of.items():
                if label not in rows:
                    continue
                result = rows[label]
                runs[method] = (result.run.closures, result.evaluation)
                sequence = result.sequence
                if result.earlier is not None and result.run.earlier_indices is not None:
                    earlier[method] = result.earlier.poses[result.run.earlier_indices]
            path = out_dir / f'closures_{_safe(label)}.png'
            paths.append(
                plot_methods(
                    path,
                    sequence.stamps_ns,
                    sequence.poses,
                    runs,
                    title=label,
                    earlier_poses=earlier,
                )  # fmt: skip
            )
    return paths
