"""What every ``python -m forestlpr_ros.training.<tool>`` command shares.

Each tool parses its own options and calls its own function; around that they all need the
same few things: a ``--threads`` option for torch, progress bars and log lines on stderr
(stdout keeps the result, which scripts read), and bad input reported as one ``error:``
line with exit status 2 instead of a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from typing import Any, TypeVar

from forestlpr_ros.errors import ForestLPRError

T = TypeVar('T')

#: Exit status of a tool whose input was refused (argparse's own for bad options).
REFUSED = 2


def add_threads_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        '--threads', type=int, default=0, help="torch's threads (0: its default, every core)"
    )


def use_threads(threads: int) -> None:
    """``torch.set_num_threads`` when ``threads`` > 0 (torch imported only then)."""
    if threads > 0:
        import torch

        torch.set_num_threads(threads)


def log_to_stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def progress_wanted() -> bool:
    """Progress bars only where a person watches stderr, not in a log or CI."""
    return sys.stderr.isatty()


def print_result(payload: Any) -> None:
    """The tool's result on stdout as indented JSON."""
    print(json.dumps(payload, indent=1))


def run_tool(work: Callable[[], T], report: Callable[[T], None] = lambda _: None) -> int:
    """``work()``, then ``report(result)``: 0. Refused input (a ForestLPRError) prints its
    message as one ``error:`` line on stderr and returns :data:`REFUSED`, reporting
    nothing."""
    try:
        result = work()
    except ForestLPRError as err:
        print(f'error: {err}', file=sys.stderr)
        return REFUSED
    report(result)
    return 0
