"""Published loop closures scored against ground truth: what a SLAM back end receives.

A closure is *true* when its two submaps lie closer than ``threshold_m`` (planar, 3 m as in
Wild-Places); its pose ``T_match_query`` is compared with the ground-truth relative pose
``inv(P_match) @ P_query`` (translation error in metres, rotation error in degrees, medians
over the true closures). A submap is a *revisit* when some submap it was allowed to match
lies that close (:func:`forestlpr_ros.evaluation.metrics.nearest_eligible_m`: older by at
least the time window and ``exclude_recent_n`` submaps, or any submap of an earlier session).
precision = true closures / closures; recall = revisits that got a true closure / revisits.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from forestlpr_ros.errors import BadDataset
from forestlpr_ros.evaluation import metrics
from forestlpr_ros.io.stamps import NS_PER_S

REVISIT_THRESHOLD_M = metrics.REVISIT_THRESHOLD_M


@dataclass(frozen=True)
class EarlierSession:
    """The submaps of an earlier mapping run the current one may match (database entries
    ``0 .. len - 1`` of a database loaded before the run): stamps (M,) ns, poses (M, 4, 4)."""

    stamps_ns: np.ndarray
    poses: np.ndarray

    def __len__(self) -> int:
        return int(np.asarray(self.stamps_ns).size)


@dataclass
class ClosureEvaluation:
    """Closures scored against ground-truth poses (see the module docstring).

    Per closure (C,): ``closure_distance_m`` planar distance of its two submaps (inf when a
    submap has no ground truth), ``closure_true``, ``translation_error_m`` /
    ``rotation_error_deg`` of its pose (NaN for false closures). Per submap (N,): ``revisit``,
    ``found`` (a revisit with a true closure).
    """

    num_submaps: int
    num_closures: int
    true_closures: int
    false_closures: int
    num_revisits: int
    found_revisits: int
    precision: float
    recall: float
    threshold_m: float
    closure_distance_m: np.ndarray
    closure_true: np.ndarray
    translation_error_m: np.ndarray
    rotation_error_deg: np.ndarray
    revisit: np.ndarray
    found: np.ndarray

    @property
    def median_translation_error_m(self) -> float:
        return _median(self.translation_error_m)

    @property
    def median_rotation_error_deg(self) -> float:
        return _median(self.rotation_error_deg)

    @property
    def false_distances_m(self) -> list[float | None]:
        """How far apart the two submaps of each false closure are (m, ascending; None
        where one has no ground truth): a false closure at 3.1 m is a near miss, one at 20 m
        a wrong place."""
        far = np.sort(self.closure_distance_m[~self.closure_true])
        return [_plain(value) for value in far]

    def summary(self) -> dict[str, Any]:
        return {
            'submaps': self.num_submaps,
            'closures': self.num_closures,
            'true_closures': self.true_closures,
            'false_closures': self.false_closures,
            'false_distances_m': self.false_distances_m,
            'revisits': self.num_revisits,
            'revisits_found': self.found_revisits,
            'precision': _plain(self.precision),
            'recall': _plain(self.recall),
            'median_translation_error_m': _plain(self.median_translation_error_m),
            'median_rotation_error_deg': _plain(self.median_rotation_error_deg),
            'threshold_m': self.threshold_m,
        }


def _plain(value: float) -> float | None:
    return None if not math.isfinite(value) else round(float(value), 4)


def _median(values: np.ndarray) -> float:
    finite = np.asarray(values, np.float64)
    finite = finite[np.isfinite(finite)]
    return float(np.median(finite)) if finite.size else math.nan


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) of ``inv(truth) @ estimate`` for two (4,4) transforms."""
    error = np.linalg.inv(np.asarray(truth, np.float64)) @ np.asarray(estimate, np.float64)
    cos = np.clip((np.trace(error[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(error[:3, 3])), float(np.degrees(np.arccos(cos)))


def revisit_mask(
    stamps_ns: np.ndarray,
    positions: np.ndarray,
    *,
    exclude_recent_s: float,
    exclude_recent_n: int = 0,
    threshold_m: float = REVISIT_THRESHOLD_M,
    earlier_positions: np.ndarray | None = None,
) -> np.ndarray:
    """(N,) bool: submap q has a submap it may match closer than ``threshold_m`` (planar)."""
    stamps_s = (np.asarray(stamps_ns, np.int64) - int(np.min(stamps_ns, initial=0))) / NS_PER_S
    sizes = metrics.database_sizes(
        stamps_s, exclude_recent_s, exclude_recent_n=int(exclude_recent_n)
    )
    nearest = metrics.nearest_eligible_m(positions, sizes, earlier_positions)
    return nearest < threshold_m


def evaluate_closures(
    stamps_ns: np.ndarray,
    poses: np.ndarray,
    closures: Sequence[Any],
    *,
    exclude_recent_s: float,
    exclude_recent_n: int = 0,
    threshold_m: float = REVISIT_THRESHOLD_M,
    earlier: EarlierSession | None = None,
) -> ClosureEvaluation:
    """Score ``closures`` (with query_stamp_ns / match_stamp_ns, and ``transform`` for the
    pose check) against ground-truth ``poses`` (N, 4, 4) of the submaps stamped ``stamps_ns``.

    With ``earlier``, a closure whose ``match_id`` is below ``len(earlier)`` matched that
    session's entry of that id (a database loaded before the run); the others match the
    current sequence by stamp.
    """
    stamps_ns = np.asarray(stamps_ns, np.int64)
    poses = np.asarray(poses, np.float64)
    if poses.shape != (stamps_ns.size, 4, 4):
        raise BadDataset(f'poses {poses.shape!r} do not match {stamps_ns.size} stamps')
    index = {int(s): i for i, s in enumerate(stamps_ns)}
    earlier_poses = None if earlier is None else np.asarray(earlier.poses, np.float64)
    count = len(closures)
    distances = np.full(count, np.inf)
    translation = np.full(count, np.nan)
    rotation = np.full(count, np.nan)
    found = np.zeros(stamps_ns.size, dtype=bool)
    for k, closure in enumerate(closures):
        q = index.get(int(closure.query_stamp_ns))
        if earlier is not None and int(closure.match_id) < len(earlier):
            match_pose = earlier_poses[int(closure.match_id)]
        else:
            m = index.get(int(closure.match_stamp_ns))
            match_pose = None if m is None else poses[m]
        if q is None or match_pose is None:
            continue  # a submap without ground truth: counted as false
        distances[k] = float(np.linalg.norm(poses[q, :2, 3] - match_pose[:2, 3]))
        if distances[k] < threshold_m:
            found[q] = True
            truth = np.linalg.inv(match_pose) @ poses[q]
            translation[k], rotation[k] = pose_error(closure.transform, truth)
    revisit = revisit_mask(
        stamps_ns,
        poses,
        exclude_recent_s=exclude_recent_s,
        exclude_recent_n=exclude_recent_n,
        threshold_m=threshold_m,
        earlier_positions=earlier_poses,
    )
    found &= revisit
    true = distances < threshold_m
    num_true = int(true.sum())
    num_revisits = int(revisit.sum())
    return ClosureEvaluation(
        num_submaps=int(stamps_ns.size),
        num_closures=count,
        true_closures=num_true,
        false_closures=count - num_true,
        num_revisits=num_revisits,
        found_revisits=int(found.sum()),
        precision=num_true / count if count else math.nan,
        recall=int(found.sum()) / num_revisits if num_revisits else math.nan,
        threshold_m=float(threshold_m),
        closure_distance_m=distances,
        closure_true=true,
        translation_error_m=translation,
        rotation_error_deg=rotation,
        revisit=revisit,
        found=found,
    )


__all__ = [
    'ClosureEvaluation',
    'EarlierSession',
    'evaluate_closures',
    'pose_error',
    'revisit_mask',
]
