"""The process's CPU cores, and the threads that split one search or product over them.

The geometry's kernels (numba, compiled ``nogil``) and torch's products on one thread release
the GIL, so a nearest-neighbour search over thousands of points or the re-ranking's products
over dozens of candidates, cut in contiguous parts, run on every core at once. The node
needs it after the model: the search, re-ranking and verification otherwise leave the
other cores idle.
"""

from __future__ import annotations

import functools
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar('T')

_PREFIX = 'forestlpr-part'


def available_cores() -> int:
    """CPU cores this process may run on (affinity-aware)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


@functools.lru_cache(maxsize=1)
def _pool(pid: int) -> ThreadPoolExecutor:
    """The shared threads of process ``pid``: a forked child makes its own (its parent's
    threads did not survive the fork)."""
    return ThreadPoolExecutor(max(1, available_cores() - 1), thread_name_prefix=_PREFIX)


def run_in_parts(work: Callable[[int, int], T], total: int, parts: int) -> list[T]:
    """``[work(start, stop), ...]`` over ``parts`` contiguous ranges covering
    ``range(total)``, in order: the first in the calling thread, the others on the shared
    threads (one per core but the caller's). Serial where there is one part, one core, or
    the caller is itself one of those threads (so parts never wait on each other)."""
    parts = max(1, min(int(parts), int(total), available_cores()))
    bounds = [total * i // parts for i in range(parts + 1)]
    if parts == 1 or threading.current_thread().name.startswith(_PREFIX):
        return [work(bounds[i], bounds[i + 1]) for i in range(parts)]
    jobs = [_pool(os.getpid()).submit(work, bounds[i], bounds[i + 1]) for i in range(1, parts)]
    first = work(bounds[0], bounds[1])
    return [first, *(job.result() for job in jobs)]
