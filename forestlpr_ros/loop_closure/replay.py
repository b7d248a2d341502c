"""Offline replay: the node's detector over a rosbag2, without ROS (`forestlpr replay`).

The same LoopClosureDetector that lpr_node runs is fed every submap of a bag in bag order (as
fast as it goes), with the pose from the bag's odometry when there is one. The closures
are written as CSV here; scoring them against ground truth and plotting them is
:mod:`forestlpr_ros.evaluation.closures` and :mod:`forestlpr_ros.evaluation.closure_plots`.
"""

from __future__ import annotations

import csv
import logging
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from forestlpr_ros.errors import ForestLPRError
from forestlpr_ros.loop_closure.types import CSV_COLUMNS, LoopClosure

LOGGER = logging.getLogger(__name__)


@dataclass
class ReplayResult:
    """What a replay saw and found.

    stamps_ns (N,) int64 of the submaps processed (in order); poses (N, 4, 4) world_T_submap
    or None when any submap had no pose; closures in the order found; skipped: (stamp_ns,
    reason) of submaps the detector rejected; timings_ms: stage -> per-submap values.
    """

    stamps_ns: np.ndarray
    poses: np.ndarray | None
    closures: list[Any]
    skipped: list[tuple[int, str]] = field(default_factory=list)
    timings_ms: dict[str, list[float]] = field(default_factory=dict)
    wall_s: float = 0.0

    def median_ms(self, stage: str = 'total') -> float:
        values = self.timings_ms.get(stage) or []
        return float(np.median(values)) if values else math.nan


def replay_submaps(
    detector: Any,
    submaps: Iterable[Any],
    *,
    on_submap: Callable[[int, list[Any]], None] | None = None,
) -> ReplayResult:
    """Feed ``submaps`` (objects with stamp_ns, points (N,3) float32, pose (4,4)|None) to
    ``detector.process``; a submap the detector rejects (ForestLPRError) is skipped and kept
    in ``skipped``. ``on_submap(stamp_ns, closures)`` is called after each one."""
    stamps: list[int] = []
    poses: list[np.ndarray | None] = []
    closures: list[Any] = []
    skipped: list[tuple[int, str]] = []
    timings: dict[str, list[float]] = {}
    start = time.perf_counter()
    for submap in submaps:
        try:
            found = detector.process(submap.points, int(submap.stamp_ns), pose=submap.pose)
        except ForestLPRError as err:
            LOGGER.warning('skipping submap at %d ns: %s', submap.stamp_ns, err)
            skipped.append((int(submap.stamp_ns), str(err)))
            if on_submap is not None:
                on_submap(int(submap.stamp_ns), [])
            continue
        stamps.append(int(submap.stamp_ns))
        poses.append(None if submap.pose is None else np.asarray(submap.pose, np.float64))
        closures.extend(found)
        for stage, value in (getattr(detector, 'last_timings_ms', None) or {}).items():
            timings.setdefault(stage, []).append(float(value))
        if on_submap is not None:
            on_submap(int(submap.stamp_ns), list(found))
    have_poses = bool(poses) and all(p is not None for p in poses)
    return ReplayResult(
        stamps_ns=np.asarray(stamps, dtype=np.int64),
        poses=np.stack(poses) if have_poses else None,
        closures=closures,
        skipped=skipped,
        timings_ms=timings,
        wall_s=time.perf_counter() - start,
    )


def replay_bag(
    detector: Any,
    path: str | Path,
    *,
    topic: str = '/submap',
    odom_topic: str | None = '/odom',
    pose_tolerance_s: float = 0.05,
    on_submap: Callable[[int, list[Any]], None] | None = None,
) -> ReplayResult:
    """Replay the PointCloud2 ``topic`` of the bag at ``path`` through ``detector``."""
    from forestlpr_ros.io.bag import read_bag_submaps

    submaps = read_bag_submaps(path, topic, odom_topic, pose_tolerance_s=pose_tolerance_s)
    return replay_submaps(detector, submaps, on_submap=on_submap)


# ---------------------------------------------------------------------------------------------
# outputs


def write_closures_csv(path: str | Path, closures: Sequence[LoopClosure]) -> Path:
    """Write closures as CSV (columns ``CSV_COLUMNS``), atomically."""
    import io

    from forestlpr_ros.io.atomic import atomic_write_text

    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(CSV_COLUMNS), lineterminator='\n')
    writer.writeheader()
    for closure in closures:
        writer.writerow(closure.csv_row())
    path = Path(path)
    if path.parent != Path(''):
        path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, buffer.getvalue())
    return path


def read_closures_csv(path: str | Path) -> list[dict[str, str]]:
    """The rows of a closures CSV as dicts of strings (for tools and tests)."""
    with open(path, newline='') as handle:
        return list(csv.DictReader(handle))


def read_closures(path: str | Path) -> list[LoopClosure]:
    """A closures CSV back as records (:meth:`LoopClosure.from_row`; the CSV has no
    covariance, NaN then, and no sessions, None)."""
    return [LoopClosure.from_row(row) for row in read_closures_csv(path)]
