"""Options and helpers shared by several subcommands."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from forestlpr_ros.config import ForestLPRConfig, load_config, parse_override, with_overrides


def add_config_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--config', metavar='FILE', help='YAML configuration (default: built-in)')
    parser.add_argument(
        '--set',
        metavar='KEY=VALUE',
        action='append',
        default=[],
        help='override one dotted key, e.g. --set preprocess.csf.cloth_resolution=0.5',
    )


def config_from_args(args: argparse.Namespace) -> ForestLPRConfig:
    config = load_config(getattr(args, 'config', None))
    overrides = dict(parse_override(item) for item in getattr(args, 'set', []) or [])
    return with_overrides(config, overrides) if overrides else config


def print_json(payload: Any) -> None:
    json.dump(payload, sys.stdout, indent=None, sort_keys=False)
    sys.stdout.write('\n')
    sys.stdout.flush()
