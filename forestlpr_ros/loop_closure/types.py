"""The loop-closure record every consumer (node, replay, evaluation) receives."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class LoopClosure:
    """One loop closure: the new submap (query) was recognised as an older one (match).

    ``distance``: cosine distance 1 - cos of their descriptors, in [0, 2].
    ``verified``: geometric verification ran and accepted it; when verification is disabled
    the record carries ``verified=False``, fitness 0, rmse inf and an identity transform.
    ``transform``: (4,4) float64 T_match_query, p_match = T @ p_query, metres, both in their
    submap frames (sensor at the origin, z up). ``covariance``: (6,6) float64 of that
    transform, order x, y, z, roll, pitch, yaw (ROS PoseWithCovariance), m^2 / rad^2, for a
    small perturbation on the left. ``fitness``: fraction of query points with a match
    point within half the ICP correspondence distance; ``rmse``: their RMS distance (m).
    ``yaw_rad``: the yaw of ``transform``. ``query_run_id`` / ``match_run_id``: the database
    runs (mapping sessions) of the two submaps; they differ for a closure against an earlier
    session, whose stamps a SLAM back end of the current session cannot resolve.
    """

    query_id: int
    match_id: int
    query_stamp_ns: int
    match_stamp_ns: int
    distance: float
    verified: bool
    fitness: float
    rmse: float
    transform: np.ndarray
    covariance: np.ndarray
    yaw_rad: float
    query_run_id: int = 0
    match_run_id: int = 0

    @property
    def same_run(self) -> bool:
        return int(self.query_run_id) == int(self.match_run_id)

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly copy (matrices as nested lists, inf rmse as None)."""
        return {
            'query_id': int(self.query_id),
            'match_id': int(self.match_id),
            'query_stamp_ns': int(self.query_stamp_ns),
            'match_stamp_ns': int(self.match_stamp_ns),
            'distance': float(self.distance),
            'verified': bool(self.verified),
            'fitness': float(self.fitness),
            'rmse': float(self.rmse) if np.isfinite(self.rmse) else None,
            'transform': np.asarray(self.transform, dtype=float).tolist(),
            'covariance': np.asarray(self.covariance, dtype=float).tolist(),
            'yaw_rad': float(self.yaw_rad),
            'query_run_id': int(self.query_run_id),
            'match_run_id': int(self.match_run_id),
        }
