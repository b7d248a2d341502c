"""What every ``python -m forestlpr_ros.training.<tool>`` command shares.

Each tool parses its own options and calls its own function; around that they all need the
same few things: a ``--threads`` option for torch, progress bars and log lines on stderr
(stdout keeps the result, which scripts read), and bad input reported as one ``error:``
line with exit status 2 instead of a traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Callable
from typing import Any, TypeVar

from forestlpr_ros.errors import ForestLPRError

T = TypeVar('T')

#: Exit status of a tool whose input was refused (argparse's own for bad options).
REFUSED = 2


def add_fit_options(parser: argparse.ArgumentParser) -> None:
    """The options of a tool that fits part of a checkpoint on cached training worlds."""
    parser.add_argument('--checkpoint', required=True, metavar='FILE')
    parser.add_argument('--dataset', action='append', required=True, metavar='DIR')
    parser.add_argument('--cache-dir', required=True, metavar='DIR')
    parser.add_argument('--out', required=True, metavar='FILE')


def save_fit(
    out: Any, loaded: Any, source: Any, model: Any, model_config: Any, key: str, fit: dict
) -> dict[str, Any]:
    """Save ``model`` (its fitted buffers set) to ``out``, atomically, under the source
    checkpoint's configuration with ``model_config`` and its metadata, with ``fit`` under
    ``key`` after the source's path and weights digest; returns that record."""
    from forestlpr_ros.model.checkpoint import save_checkpoint

    record = {'source': str(source), 'source_digest': loaded.weights_digest, **fit}
    metadata = {**loaded.metadata, key: record}
    config = dataclasses.replace(loaded.config, model=model_config)
    save_checkpoint(out, model, config, metadata)
    return record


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
