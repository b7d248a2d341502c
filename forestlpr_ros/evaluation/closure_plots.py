"""Top views of a trajectory with its published loop closures (matplotlib Agg, PNG).

A line per closure from the query submap to its match: green true, red false (grey when not
scored); orange dots: revisits the method missed. After an earlier session its trajectory is
drawn too (light blue), and closures into it end there.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from forestlpr_ros.evaluation.closures import ClosureEvaluation
from forestlpr_ros.io.atomic import atomic_write_bytes


def _pyplot():
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    return plt


def _percent(value: float) -> str:
    return 'n/a' if not math.isfinite(value) else f'{100 * value:.1f}%'


def draw_closures(
    ax: Any,
    stamps_ns: np.ndarray,
    poses: np.ndarray,
    closures: Sequence[Any],
    evaluation: ClosureEvaluation | None = None,
    *,
    earlier_poses: np.ndarray | None = None,
) -> None:
    """Draw the trajectory, the closures and the missed revisits on ``ax``."""
    xy = np.asarray(poses, np.float64)[:, :2, 3]
    index = {int(s): i for i, s in enumerate(np.asarray(stamps_ns, np.int64))}
    earlier_xy = None if earlier_poses is None else np.asarray(earlier_poses)[:, :2, 3]
    if earlier_xy is not None:
        ax.plot(earlier_xy[:, 0], earlier_xy[:, 1], '-', color='tab:blue', alpha=0.35, lw=1.0,
                label='earlier session')  # fmt: skip
    ax.plot(xy[:, 0], xy[:, 1], '-', color='0.55', lw=1.0, label='trajectory')
    ax.plot(xy[:1, 0], xy[:1, 1], 'o', color='0.2', ms=5, label='start')
    labelled = set()
    for k, closure in enumerate(closures):
        q = index.get(int(closure.query_stamp_ns))
        if earlier_xy is not None and int(closure.match_id) < len(earlier_xy):
            end = earlier_xy[int(closure.match_id)]
        else:
            m = index.get(int(closure.match_stamp_ns))
            end = None if m is None else xy[m]
        if q is None or end is None:
            continue
        if evaluation is None:
            color, label = '0.3', 'closure'
        elif evaluation.closure_true[k]:
            color, label = 'tab:green', 'true closure'
        else:
            color, label = 'tab:red', 'false closure'
        ax.plot([xy[q, 0], end[0]], [xy[q, 1], end[1]], '-', color=color, lw=2.0,
                label=None if label in labelled else label)  # fmt: skip
        labelled.add(label)
    if evaluation is not None:
        missed = evaluation.revisit & ~evaluation.found
        if missed.any():
            ax.plot(xy[missed, 0], xy[missed, 1], 'o', color='tab:orange', ms=4,
                    label='missed revisit')  # fmt: skip
    ax.set_xlabel('x [m]')
    ax.set_ylabel('y [m]')
    ax.set_aspect('equal', adjustable='datalim')
    ax.grid(True, alpha=0.3)
    ax.legend(loc='best', fontsize=7)


def _title(name: str, evaluation: ClosureEvaluation | None) -> str:
    if evaluation is None:
        return name
    return (
        f'{name}: {evaluation.num_closures} closures ({evaluation.false_closures} false), '
        f'precision {_percent(evaluation.precision)}, recall {_percent(evaluation.recall)}'
    )


def _save(fig: Any, path: str | Path) -> Path:
    buffer = io.BytesIO()
    fig.savefig(buffer, format='png', bbox_inches='tight')
    _pyplot().close(fig)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buffer.getvalue())
    return path


def plot_trajectory(
    path: str | Path,
    stamps_ns: np.ndarray,
    poses: np.ndarray,
    closures: Sequence[Any],
    evaluation: ClosureEvaluation | None = None,
    *,
    title: str = 'loop closures',
) -> Path:
    """One trajectory with its closures, written as PNG."""
    fig, ax = _pyplot().subplots(figsize=(7, 7), dpi=110)
    draw_closures(ax, stamps_ns, poses, closures, evaluation)
    ax.set_title(_title(title, evaluation))
    return _save(fig, path)


def plot_methods(
    path: str | Path,
    stamps_ns: np.ndarray,
    poses: np.ndarray,
    runs: Mapping[str, tuple[Sequence[Any], ClosureEvaluation]],
    *,
    title: str,
    earlier_poses: Mapping[str, np.ndarray | None] | None = None,
) -> Path:
    """The closures of several methods on one sequence, one panel per method, as PNG."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(runs), figsize=(6 * len(runs), 6), dpi=100, squeeze=False)
    for ax, (method, (closures, evaluation)) in zip(axes[0], runs.items()):
        earlier = (earlier_poses or {}).get(method)
        draw_closures(ax, stamps_ns, poses, closures, evaluation, earlier_poses=earlier)
        ax.set_title(_title(method, evaluation), fontsize=9)
    fig.suptitle(title)
    return _save(fig, path)


__all__ = ['draw_closures', 'plot_methods', 'plot_trajectory']
