"""Learning curves of training runs: validation R@1 against steps and wall minutes.

``python -m forestlpr_ros.training.curves RUN_DIR [RUN_DIR ...] [--json]`` reads each run's
``metrics.json`` and prints, per validation, the step, the wall minutes since the run began,
the mean training loss of the epoch and the validation intra / inter R@1 (%), so that levers
tried on the same data can be compared at equal steps or at equal time.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from forestlpr_ros.errors import BadDataset
from forestlpr_ros.training import tool


def learning_curve(run_dir: str | Path) -> list[dict[str, Any]]:
    """One row per validated epoch of ``run_dir/metrics.json``."""
    path = Path(run_dir) / 'metrics.json'
    try:
        history = json.loads(path.read_text())['history']
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise BadDataset(f'no training metrics in {str(path)!r}: {err}') from err
    rows = []
    for entry in history:
        val = entry.get('val') or {}
        if val.get('score') is None:
            continue
        rows.append(
            {
                'stage': entry.get('stage'),
                'step': entry.get('step'),
                'wall_min': round(entry.get('wall_s', float('nan')) / 60.0, 1),
                'loss': round(entry.get('loss', float('nan')), 4),
                'intra_r1': _percent(val.get('intra_r1')),
                'inter_r1': _percent(val.get('inter_r1')),
                'score': _percent(val.get('score')),
            }
        )
    return rows


def _percent(value: float | None) -> float | None:
    return None if value is None else round(100.0 * value, 1)


def markdown(curves: dict[str, list[dict[str, Any]]]) -> str:
    """The curves as one markdown table (run, stage, step, minutes, loss, R@1s)."""
    lines = [
        '| run | stage | step | wall min | loss | val intra R@1 | val inter R@1 |',
        '|---|---|---|---|---|---|---|',
    ]
    for name, rows in curves.items():
        for row in rows:
            lines.append(
                f'| {name} | {row["stage"]} | {row["step"]} | {row["wall_min"]} | '
                f'{row["loss"]} | {row["intra_r1"]} | {row["inter_r1"]} |'
            )
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('runs', nargs='+', metavar='RUN_DIR')
    parser.add_argument('--json', action='store_true', help='JSON instead of a markdown table')
    args = parser.parse_args(argv)
    return tool.run_tool(
        lambda: {Path(run).name: learning_curve(run) for run in args.runs},
        tool.print_result if args.json else lambda curves: print(markdown(curves)),
    )


if __name__ == '__main__':
    sys.exit(main())
