"""Write a checkpoint's operating point (its default ``policy.distance_threshold``) into it.

A distance threshold belongs to the weights that produced the distances: the detector, the
node and the CLI take the policy from the checkpoint's configuration. The value comes from
``forestlpr evaluate``'s ``operating_point`` (all intra-sequence queries pooled, max F1) of
that checkpoint; the weights and the descriptor identity are unchanged.

``python -m forestlpr_ros.training.operating_point --checkpoint FILE --results
results/eval_cpu/results.json [--method forestlpr] [--record-only]``

``--record-only`` keeps the checkpoint's ``policy.distance_threshold`` and only records the
point in its metadata: for a pipeline that lets the re-ranking and the verification decide
(the shipped weights gate at 2.0, which lets every re-ranked match reach them).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from forestlpr_ros.config import with_overrides
from forestlpr_ros.errors import BadDataset, ForestLPRError
from forestlpr_ros.model.checkpoint import load_checkpoint, save_checkpoint
from forestlpr_ros.training import tool


def read_operating_point(results: str | Path, method: str = 'forestlpr') -> dict[str, Any]:
    """The ``operating_point`` entry of ``method`` in an evaluation's results.json."""
    try:
        payload = json.loads(Path(results).read_text())
        point = payload['operating_point'][method]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise BadDataset(f'no operating point of {method!r} in {str(results)!r}: {err}') from err
    if not isinstance(point, dict) or point.get('threshold') is None:
        raise BadDataset(f'{method!r} has no max-F1 threshold in {str(results)!r}')
    return point


def write_operating_point(
    checkpoint: str | Path, point: dict[str, Any], *, record_only: bool = False
) -> float:
    """Set ``policy.distance_threshold`` of ``checkpoint`` (atomically; not with
    ``record_only``) and record ``point`` in its metadata. Returns the threshold in force."""
    loaded = load_checkpoint(checkpoint)
    config = loaded.config
    if not record_only:
        config = with_overrides(config, {'policy.distance_threshold': float(point['threshold'])})
    metadata = dict(loaded.metadata)
    metadata['operating_point'] = point
    digest = save_checkpoint(checkpoint, loaded.model, config, metadata)
    if digest != loaded.weights_digest:
        raise ForestLPRError(f'weights changed while rewriting {str(checkpoint)!r}')
    return config.policy.distance_threshold


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--checkpoint', required=True, metavar='FILE')
    parser.add_argument('--results', required=True, metavar='JSON', help='evaluate results.json')
    parser.add_argument('--method', default='forestlpr', help='row of the results (forestlpr)')
    parser.add_argument(
        '--record-only',
        action='store_true',
        help='keep policy.distance_threshold; only record the point in the metadata',
    )
    args = parser.parse_args(argv)

    def write() -> tuple[dict[str, Any], float]:
        point = read_operating_point(args.results, args.method)
        return point, write_operating_point(args.checkpoint, point, record_only=args.record_only)

    def report(written: tuple[dict[str, Any], float]) -> None:
        point, threshold = written
        print(
            f'{args.checkpoint}: policy.distance_threshold = {threshold:.4f}; max-F1 point '
            f'{point["threshold"]:.4f} (max F1 {100 * point["f1"]:.2f} %, '
            f'precision {100 * point["precision"]:.2f} %, '
            f'recall {100 * point["recall"]:.2f} %, {point["queries"]} queries)'
        )

    return tool.run_tool(write, report)


if __name__ == '__main__':
    sys.exit(main())
