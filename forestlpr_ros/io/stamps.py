"""Time stamps: integer nanoseconds everywhere, and the few conversions they need.

Stamps are int nanoseconds (exact, as in ROS headers and rosbag2); float seconds only where a
consumer reads them so (LIO-SAM's loop input, plots, JSON). The nearest-pose lookup is the
one rule that attaches an odometry or ground-truth pose to a submap stamp.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence

import numpy as np

NS_PER_S = 1_000_000_000


def ns_to_s(stamp_ns: int) -> float:
    """int nanoseconds -> float seconds as LIO-SAM reads header stamps (sec + nsec * 1e-9)."""
    seconds, nanoseconds = split_ns(stamp_ns)
    return seconds + nanoseconds * 1e-9


def split_ns(stamp_ns: int) -> tuple[int, int]:
    """int nanoseconds -> (sec, nanosec) as in builtin_interfaces/Time (floor division)."""
    return divmod(int(stamp_ns), NS_PER_S)


def join_ns(sec: int, nanosec: int) -> int:
    """(sec, nanosec) -> int nanoseconds."""
    return int(sec) * NS_PER_S + int(nanosec)


def nearest_index(
    stamps: Sequence[int] | np.ndarray, stamp_ns: int, tolerance_ns: int
) -> int | None:
    """Index of the sorted ``stamps`` entry nearest ``stamp_ns`` when it is within
    ``tolerance_ns`` (the earlier one on a tie), else None."""
    count = len(stamps)
    if not count:
        return None
    index = bisect.bisect_left(stamps, stamp_ns)
    neighbours = [i for i in (index - 1, index) if 0 <= i < count]
    best = min(neighbours, key=lambda i: abs(int(stamps[i]) - stamp_ns))
    return best if abs(int(stamps[best]) - stamp_ns) <= tolerance_ns else None
