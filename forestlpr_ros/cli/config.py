"""`forestlpr config`: print the effective configuration (defaults + file + overrides).

Print the configuration after the YAML file and --set overrides.
"""

from __future__ import annotations

import argparse

from forestlpr_ros.cli.common import add_config_options, config_from_args, print_json
from forestlpr_ros.config import dump_config, to_dict

SUMMARY = 'print the effective configuration'
EPILOG = 'example: forestlpr config --set model.variant=single'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_options(parser)
    parser.add_argument('--json', action='store_true', help='print JSON instead of YAML')
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    if args.json:
        print_json(to_dict(config))
    else:
        print(dump_config(config), end='')
    return 0
