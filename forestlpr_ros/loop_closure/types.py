"""The loop-closure record every consumer (node, replay, evaluation) receives, and its one
flat row: the ROS ``loop_closures`` layout (forestlpr_ros.ros.messages) and the replay CSV
are both :meth:`LoopClosure.to_row` / :meth:`LoopClosure.from_row`."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from forestlpr_ros.io.stamps import join_ns, split_ns

#: The columns of one closure row, in the order of the ROS layout version 2
#: (``forestlpr_loop_closure_v2``; version 1 is the first 54, without the sessions).
ROW_FIELDS: tuple[str, ...] = (
    *('query_id', 'match_id', 'query_stamp_sec', 'query_stamp_nanosec'),
    *('match_stamp_sec', 'match_stamp_nanosec', 'distance', 'verified', 'fitness', 'rmse'),
    *('yaw_rad', 'x', 'y', 'z', 'qx', 'qy', 'qz', 'qw'),
    *(f'cov_{row}{col}' for row in range(6) for col in range(6)),
    *('query_session', 'match_session'),
)
_COVARIANCE = ROW_FIELDS[18:54]

#: The columns of ``forestlpr replay``'s CSV: the row's stamps in whole nanoseconds, then its
#: ids and its columns from ``distance`` to ``qw`` (no covariance, no sessions).
CSV_COLUMNS: tuple[str, ...] = (
    'query_stamp_ns',
    'match_stamp_ns',
    *ROW_FIELDS[:2],
    *ROW_FIELDS[6:18],
)


@dataclass(frozen=True)
class LoopClosure:
    """One loop closure: the new submap (query) was recognised as an older one (match).

    ``distance``: cosine distance 1 - cos of their descriptors, in [0, 2].
    ``verified``: geometric verification ran and accepted it; when verification is disabled
    the record carries ``verified=False``, fitness 0, rmse inf and an identity transform
    (the defaults). ``transform``: (4,4) float64 T_match_query, p_match = T @ p_query,
    metres, both in their submap frames (sensor at the origin, z up). ``covariance``: (6,6)
    float64 of that transform, order x, y, z, roll, pitch, yaw (ROS PoseWithCovariance),
    m^2 / rad^2, for a small perturbation on the left. ``fitness``: fraction of query points
    with a match point within half the ICP correspondence distance; ``rmse``: their RMS
    distance (m). ``yaw_rad``: the yaw of ``transform``. ``query_run_id`` /
    ``match_run_id``: the database runs (mapping sessions) of the two submaps; they differ
    for a closure against an earlier session, whose stamps a SLAM back end of the current
    session cannot resolve (None: unknown, a version 1 ROS record).
    """

    query_id: int
    match_id: int
    query_stamp_ns: int
    match_stamp_ns: int
    distance: float
    verified: bool = False
    fitness: float = 0.0
    rmse: float = math.inf
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))
    covariance: np.ndarray = field(default_factory=lambda: np.eye(6) * 1e6)
    yaw_rad: float = 0.0
    query_run_id: int | None = 0
    match_run_id: int | None = 0

    @property
    def same_run(self) -> bool:
        return self.query_run_id == self.match_run_id

    @property
    def query_session(self) -> int | None:
        """The query's session (the ROS layout's name for its run id)."""
        return self.query_run_id

    @property
    def match_session(self) -> int | None:
        return self.match_run_id

    def to_row(self) -> dict[str, float]:
        """Every :data:`ROW_FIELDS` column as float64 (ids and stamp parts exact up to
        2**53; the quaternion's sign chosen so that qw >= 0; an unknown session NaN)."""
        from scipy.spatial.transform import Rotation  # here: scipy costs lpr_node 0.4 s

        transform = np.asarray(self.transform, dtype=np.float64).reshape(4, 4)
        quat = Rotation.from_matrix(transform[:3, :3]).as_quat()  # x, y, z, w
        if quat[3] < 0:
            quat = -quat
        covariance = np.asarray(self.covariance, dtype=np.float64).reshape(-1)
        head = (
            self.query_id,
            self.match_id,
            *split_ns(self.query_stamp_ns),
            *split_ns(self.match_stamp_ns),
            self.distance,
            1.0 if self.verified else 0.0,
            math.nan if self.fitness is None else self.fitness,
            math.nan if self.rmse is None else self.rmse,
            self.yaw_rad,
            *transform[:3, 3],
            *quat,
            *covariance,
            math.nan if self.query_run_id is None else self.query_run_id,
            math.nan if self.match_run_id is None else self.match_run_id,
        )
        return {name: float(value) for name, value in zip(ROW_FIELDS, head)}

    @classmethod
    def from_row(cls, row: Mapping[str, Any]) -> LoopClosure:
        """The record of a row: a :data:`ROW_FIELDS` mapping, or a CSV row (stamps in
        ``query_stamp_ns`` / ``match_stamp_ns``); missing sessions are None, a missing
        covariance NaN."""
        from scipy.spatial.transform import Rotation

        def stamp(prefix: str) -> int:
            if f'{prefix}_ns' in row:
                return int(row[f'{prefix}_ns'])
            return join_ns(float(row[f'{prefix}_sec']), float(row[f'{prefix}_nanosec']))

        def session(name: str) -> int | None:
            value = float(row.get(name, math.nan))
            return None if math.isnan(value) else int(value)

        transform = np.eye(4)
        quat = [float(row[name]) for name in ('qx', 'qy', 'qz', 'qw')]
        transform[:3, :3] = Rotation.from_quat(quat).as_matrix()
        transform[:3, 3] = [float(row[name]) for name in ('x', 'y', 'z')]
        covariance = np.array([float(row.get(name, math.nan)) for name in _COVARIANCE])
        return cls(
            query_id=int(float(row['query_id'])),
            match_id=int(float(row['match_id'])),
            query_stamp_ns=stamp('query_stamp'),
            match_stamp_ns=stamp('match_stamp'),
            distance=float(row['distance']),
            verified=float(row['verified']) >= 0.5,
            fitness=float(row['fitness']),
            rmse=float(row['rmse']),
            transform=transform,
            covariance=covariance.reshape(6, 6),
            yaw_rad=float(row['yaw_rad']),
            query_run_id=session('query_session'),
            match_run_id=session('match_session'),
        )

    def csv_row(self) -> dict[str, str | int]:
        """The :data:`CSV_COLUMNS` of :meth:`to_row`, as ``forestlpr replay`` writes them."""
        row = self.to_row()
        out: dict[str, str | int] = {
            'query_stamp_ns': int(self.query_stamp_ns),
            'match_stamp_ns': int(self.match_stamp_ns),
            'query_id': int(self.query_id),
            'match_id': int(self.match_id),
            'verified': int(bool(self.verified)),
        }
        for name in CSV_COLUMNS:
            if name not in out:
                out[name] = f'{row[name]:.9f}' if name.startswith('q') else f'{row[name]:.6f}'
        return {name: out[name] for name in CSV_COLUMNS}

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


#: The verification's own parts in ``last_timings_ms``, summed over the candidates verified:
#: the BEV alignment (yaw and shift), the registration, and the checks after it (fitness,
#: covariance, fitness-peak contrast).
VERIFY_PARTS = ('verify_bev', 'verify_icp', 'verify_checks')
