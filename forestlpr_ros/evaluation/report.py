"""Tables of an evaluation in the paper's layout (Markdown) and its JSON form.

Intra-sequence: one row per method, per sequence the F1 max and R@1, then their means over the
sequences (a sequence without a defined value is left out of that mean). Inter-sequence: one
row per method, per environment R@1 and MRR (averaged over the ordered pairs), then the mean.
Tables show percentages with two decimals like the paper; JSON holds fractions in [0, 1] and
``null`` where a value is undefined (a sequence without revisits, an environment without
evaluated queries).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

Scores = Mapping[str, Mapping[str, Mapping[str, float | None]]]


def _mean(values: list[float | None]) -> float | None:
    defined = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(defined)) if defined else None


def _pct(value: float | None) -> str:
    return '-' if value is None else f'{100 * value:.2f}'


def column_means(scores: Scores, keys: tuple[str, ...]) -> dict[str, dict[str, float | None]]:
    """Per method, the mean of each score key over the columns (sequences or environments)."""
    return {
        method: {key: _mean([cell.get(key) for cell in row.values()]) for key in keys}
        for method, row in scores.items()
    }


def _table(scores: Scores, keys: tuple[str, ...], labels: tuple[str, ...], title: str) -> str:
    columns: list[str] = []
    for row in scores.values():
        for column in row:
            if column not in columns:
                columns.append(column)
    if not scores or not columns:
        return f'{title}\n\n(no results)\n'
    means = column_means(scores, keys)
    header = ['Method']
    for column in columns:
        header += [f'{column} {label}' for label in labels]
    header += [f'Mean {label}' for label in labels]
    lines = [title, '', '| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    for method, row in scores.items():
        cells = [method]
        for column in columns:
            cell = row.get(column, {})
            cells += [_pct(cell.get(key)) for key in keys]
        cells += [_pct(means[method][key]) for key in keys]
        lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def intra_table(intra: Scores) -> str:
    """Markdown table: methods x sequences, F1 and R@1 (percent), and their means."""
    return _table(intra, ('f1', 'r1'), ('F1', 'R@1'), '### Intra-sequence (loop closure)')


def inter_table(inter: Scores) -> str:
    """Markdown table: methods x environments, R@1 and MRR (percent), and their means."""
    return _table(inter, ('r1', 'mrr'), ('R@1', 'MRR'), '### Inter-sequence (re-localisation)')


def _number(value: float | None, digits: int) -> str:
    return '-' if value is None else f'{value:.{digits}f}'


def closure_table(closures: Scores, title: str) -> str:
    """Markdown table of published closures: a row per method and sequence (precision,
    recall, closures / false, median pose error, median ms per submap), then the means."""
    if not closures:
        return f'{title}\n\n(no results)\n'
    lines = [
        title,
        '',
        '| Method | Sequence | Precision | Recall | Closures (false) | Revisits found | '
        'Pose error m / deg | ms per submap |',
        '|---|---|---|---|---|---|---|---|',
    ]
    keys = ('precision', 'recall', 'median_translation_error_m', 'median_rotation_error_deg',
            'ms_per_submap')  # fmt: skip
    means = column_means(closures, keys)
    for method, rows in closures.items():
        for seq, row in rows.items():
            lines.append(
                f'| {method} | {seq} | {_pct(row.get("precision"))} | {_pct(row.get("recall"))} | '
                f'{row.get("closures")} ({row.get("false")}) | '
                f'{row.get("revisits_found")} / {row.get("revisits")} | '
                f'{_number(row.get("median_translation_error_m"), 3)} / '
                f'{_number(row.get("median_rotation_error_deg"), 2)} | '
                f'{_number(row.get("ms_per_submap"), 1)} |'
            )
        mean = means[method]
        lines.append(
            f'| **{method}** | **mean** | {_pct(mean["precision"])} | '
            f'{_pct(mean["recall"])} | | | '
            f'{_number(mean["median_translation_error_m"], 3)} / '
            f'{_number(mean["median_rotation_error_deg"], 2)} | '
            f'{_number(mean["ms_per_submap"], 1)} |'
        )
    return '\n'.join(lines) + '\n'


def markdown_report(payload: Mapping[str, Any]) -> str:
    """The whole report from the JSON payload (see :func:`forestlpr_ros.evaluation.harness`)."""
    settings = payload.get('settings', {})
    parts = ['# ForestLPR evaluation (Wild-Places protocol)', '']
    if settings:
        parts.append(
            f'Time window {settings.get("time_window_s")} s, revisit threshold '
            f'{settings.get("threshold_m")} m, top {settings.get("top_k")} for inter-sequence; '
            'values in percent.'
        )
        parts.append('')
    if 'intra' in payload:
        parts.append(intra_table(payload.get('intra', {})))
    if 'inter' in payload:
        parts.append(inter_table(payload.get('inter', {})))
    if 'closures' in payload:
        window = payload.get('closures_settings', {}).get('time_window_s')
        parts.append(
            closure_table(
                payload['closures'],
                f'### Published loop closures (each pipeline online, {window} s window)',
            )
        )
    if 'closures_sessions' in payload:
        parts.append(
            closure_table(
                payload['closures_sessions'],
                '### Published loop closures, second session (earlier database loaded)',
            )
        )
    points = {m: op for m, op in payload.get('operating_point', {}).items() if op.get('threshold')}
    if points:
        parts += [
            '### Operating point (intra-sequence, all sequences pooled, max F1)',
            '',
            '| Method | Threshold | F1 | Precision | Recall |',
            '|---|---|---|---|---|',
        ]
        for method, op in points.items():
            parts.append(
                f'| {method} | {op["threshold"]:.4f} | {_pct(op["f1"])} | '
                f'{_pct(op["precision"])} | {_pct(op["recall"])} |'
            )
        parts.append('')
    counts = payload.get('counts', {}).get('intra', {})
    if counts:
        parts += [
            '### Sequences',
            '',
            '| Sequence | Submaps | Queries | Revisits |',
            '|---|---|---|---|',
        ]
        for seq, c in counts.items():
            parts.append(
                f'| {seq} | {c["num_submaps"]} | {c["num_queries"]} | {c["num_revisits"]} |'
            )
        parts.append('')
    return '\n'.join(parts)


__all__ = ['closure_table', 'column_means', 'inter_table', 'intra_table', 'markdown_report']
