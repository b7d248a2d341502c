"""Same weights, other test-time model settings: a checkpoint's ``model.heading_shifts``,
``model.yaw_phases``, ``model.canonical_yaw``, ``model.ring_spectrum`` or ``model.side_view``
changed without retraining.

These settings only decide which copies of a BEV the network reads and how their descriptors
are combined, so trained weights serve any of them; what changes is the descriptor (and its
cost: ``heading_shifts`` of n values and P yaw phases cost (1 + 2 n) P passes, 2 n P without
``heading_centre``, twice that with ``side_view``, one more with ``side_view_copies``
false, none more with ``side_view_tokens``). The result
keeps the source's metadata and records the change and the source's weights digest under
``model_settings``.

    python -m forestlpr_ros.training.settings \\
        --checkpoint forestlpr_ros/weights/forestlpr_cpu.pt \\
        --set heading_shifts=[2.0] --out results/train/shifted.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

from forestlpr_ros.errors import BadConfig
from forestlpr_ros.training import tool

TEST_TIME_SETTINGS = (
    'canonical_yaw',
    'heading_centre',
    'heading_shifts',
    'ring_spectrum',
    'ring_spectrum_harmonics',
    'side_view',
    'side_view_blank_deg',
    'side_view_copies',
    'side_view_tokens',
    'yaw_phases',
)


def with_model_settings(checkpoint: str | Path, changes: dict[str, Any], out: str | Path) -> str:
    """Save ``checkpoint``'s weights under its model configuration with ``changes`` applied to
    ``out``; returns the weights' digest (unchanged). Other keys than ``TEST_TIME_SETTINGS``
    are refused (they would need other weights), before anything is written."""
    unknown = sorted(set(changes) - set(TEST_TIME_SETTINGS))
    if unknown:
        raise BadConfig(f'only {TEST_TIME_SETTINGS!r} change without retraining, got {unknown!r}')
    from forestlpr_ros.model.checkpoint import load_checkpoint, save_checkpoint
    from forestlpr_ros.training.trainer import rebuilt

    loaded = load_checkpoint(checkpoint)
    try:
        model_config = dataclasses.replace(loaded.config.model, **changes)
    except (TypeError, ValueError) as err:
        raise BadConfig(f'bad model setting {changes!r}: {err}') from err
    model = rebuilt(loaded.model, model_config, loaded.config.bev.num_slices, complete=True)
    metadata = dict(loaded.metadata)
    previous = metadata.get('model_settings', {})
    metadata['model_settings'] = {
        **previous,
        **{key: getattr(model_config, key) for key in changes},
        'source_digest': previous.get('source_digest', loaded.weights_digest),
    }
    config = dataclasses.replace(loaded.config, model=model_config)
    return save_checkpoint(out, model, config, metadata)


def parse_setting(text: str) -> tuple[str, Any]:
    """``'heading_shifts=[2.0]'`` -> ``('heading_shifts', [2.0])`` (the value read as YAML)."""
    import yaml

    key, sep, value = text.partition('=')
    if not sep or not key.strip():
        raise BadConfig(f'a setting is KEY=VALUE, got {text!r}')
    return key.strip(), yaml.safe_load(value)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--checkpoint', required=True, metavar='FILE')
    parser.add_argument(
        '--set',
        dest='settings',
        action='append',
        required=True,
        metavar='KEY=VALUE',
        help=f'a model setting to change, one of {", ".join(TEST_TIME_SETTINGS)} (repeatable)',
    )
    parser.add_argument('--out', required=True, metavar='FILE')
    args = parser.parse_args(argv)

    def change() -> tuple[dict[str, Any], str]:
        changes = dict(parse_setting(text) for text in args.settings)
        return changes, with_model_settings(args.checkpoint, changes, args.out)

    def report(changed: tuple[dict[str, Any], str]) -> None:
        changes, digest = changed
        shown = ', '.join(f'model.{key} {value!r}' for key, value in changes.items())
        print(f'{args.out}: {shown}, weights {digest}')

    return tool.run_tool(change, report)


if __name__ == '__main__':
    sys.exit(main())
