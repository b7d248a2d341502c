"""`forestlpr bench NAME`: benchmark commands that print medians (and --json).

Benchmarks are commands, not timed tests: they print medians per stage.
"""

from __future__ import annotations

import argparse
import importlib

from forestlpr_ros.bench import BENCHMARKS
from forestlpr_ros.cli.common import add_config_options, config_from_args, print_json

SUMMARY = 'run a benchmark (medians, peers measured in the same run)'
EPILOG = 'example: forestlpr bench preprocess --points 300000 --json'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    benches = parser.add_subparsers(dest='benchmark', metavar='NAME')
    benches.required = True
    for name, module_name in BENCHMARKS.items():
        module = importlib.import_module(f'forestlpr_ros.bench.{module_name}')
        sub = benches.add_parser(name, help=module.__doc__.strip().splitlines()[0])
        module.add_arguments(sub)
        if getattr(module, 'CONFIGURABLE', False):
            add_config_options(sub)
        sub.add_argument('--json', action='store_true', help='print one JSON object')
        sub.set_defaults(func=lambda args, module=module: _run(module, args))


def _run(module, args: argparse.Namespace) -> int:
    """Run one benchmark; a configurable one gets ``args.forestlpr_config`` (--config/--set)."""
    if getattr(module, 'CONFIGURABLE', False):
        args.forestlpr_config = config_from_args(args)
    result = module.run(args)
    if args.json:
        print_json(result)
    else:
        print(module.format_result(result))
    return 0
