"""Entry point of the `forestlpr` command: subcommands, one-line errors, exit codes."""

from __future__ import annotations

import argparse
import importlib
import sys

from forestlpr_ros import __version__
from forestlpr_ros.errors import ForestLPRError

# Each name is a module forestlpr_ros.cli.<name> with SUMMARY, EPILOG, a docstring (the
# description) and add_arguments(parser), which sets ``func``; heavy imports
# (torch, open3d, rclpy) happen inside the commands, so `forestlpr --help` stays fast.
COMMANDS = ['config', 'bev', 'simulate', 'train', 'evaluate', 'replay', 'play', 'demo', 'bench']

EPILOG = """examples:
  forestlpr config                          print the effective configuration
  forestlpr bev cloud.pcd --out slices.png  write a submap's BEV density slices
  forestlpr bench preprocess --json         time preprocessing on a forest-like cloud
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='forestlpr',
        description='ForestLPR LiDAR place recognition and loop closure for forests.',
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument('--version', action='version', version=f'forestlpr_ros {__version__}')
    subparsers = parser.add_subparsers(dest='command', metavar='COMMAND')
    subparsers.required = True
    for name in COMMANDS:
        module = importlib.import_module(f'forestlpr_ros.cli.{name}')
        command = subparsers.add_parser(
            name,
            help=module.SUMMARY,
            description=module.__doc__,
            epilog=module.EPILOG,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(command)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except ForestLPRError as err:
        print(f'forestlpr {args.command}: error: {err}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f'forestlpr {args.command}: interrupted', file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == '__main__':
    sys.exit(main())
