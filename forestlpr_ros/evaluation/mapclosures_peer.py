"""MapClosures (Gupta et al., PRBonn; PyPI ``map-closures``) as a peer under the same protocol.

The real library, not a re-implementation. ``MapClosures`` builds a ground-aligned BEV density
image of each local map, extracts ORB features into a Hamming search tree (HBST) and validates
each database map that shares matches by 2-D RANSAC; its score is the RANSAC inlier count
(higher = better). Every query call also *inserts* the map, ids must increase, and maps within
3 ids of the query are never returned (``no_of_local_maps_to_skip``).

How it is scored here (documented choices):

- We call ``get_top_k_closures(id, points, -1)``, which returns every validated candidate
  (inliers > 2, the library's own minimum) unsorted, and sort it ourselves by inliers
  (descending; ties: lower id first). (The library's own sort uses a comparator with ``>=``,
  which is not a strict weak ordering, so we do not ask it to sort.)
- Intra-sequence: submaps are fed in time order with id = index; a query's candidates are
  filtered to its database window (submaps with ``t <= t_q - T``, the same
  ``metrics.intra_windows``) and the best remaining one is its top-1; with none left the query
  has no candidate (top-1 -1, distance 1). This is the time window applied exactly, rather
  than discarding a query whose single best closure falls inside the window.
- Inlier count -> distance for the shared F1 sweep over [0, 1]:
  ``d = k / (inliers + k)`` with ``k = inliers_threshold`` (5): monotone, no candidate -> 1,
  MapClosures' own acceptance threshold maps to d = 0.5, 45 inliers -> 0.1.
- Inter-sequence, for an ordered pair: a fresh instance; the database sequence is inserted
  (ids 0..N-1), then the query sequence is fed in time order with ids starting at N + 4 (so
  the 3-id skip never hides a database map). Queries are inserted too (the library cannot
  query without inserting), so candidates that are earlier queries are dropped; the ranking
  is the database candidates sorted by inliers, at most 25. A query with fewer than 25
  candidates is padded with -1, so MRR is over a genuine (possibly shorter) top-25 list.
- Points are fed as float64 (N, 3) in the submap frame; MapClosures aligns them to the ground
  itself.

It is slow (a query validates every map sharing descriptors: ~0.8 s at 150 maps on a real
forest), so the harness caches its results per sequence / pair like descriptors.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

logger = logging.getLogger(__name__)

#: Gap between the last database id and the first query id (MapClosures skips |dq| <= 3).
ID_GAP = 4


@dataclass(frozen=True)
class MapClosuresSettings:
    """MapClosures configuration (its authors' settings) plus the inlier-to-distance constant."""

    density_map_resolution: float = 0.5
    density_threshold: float = 0.05
    hamming_distance_threshold: int = 50
    inliers_threshold: int = 5
    top_k: int = 25

    def library_config(self):
        from map_closures.config import MapClosuresConfig

        return MapClosuresConfig(
            density_map_resolution=self.density_map_resolution,
            density_threshold=self.density_threshold,
            hamming_distance_threshold=self.hamming_distance_threshold,
            inliers_threshold=self.inliers_threshold,
        )

    def identity(self) -> dict:
        return {
            'density_map_resolution': self.density_map_resolution,
            'density_threshold': self.density_threshold,
            'hamming_distance_threshold': self.hamming_distance_threshold,
            'inliers_threshold': self.inliers_threshold,
            'top_k': self.top_k,
        }


def inliers_to_distance(inliers: np.ndarray | int, k: float = 5.0) -> np.ndarray:
    """``k / (inliers + k)``: inliers >= 0 -> distance in (0, 1], 0 inliers -> 1."""
    inliers = np.maximum(np.asarray(inliers, np.float64), 0.0)
    return k / (inliers + k)


@dataclass
class MapClosuresRun:
    """A MapClosures instance fed maps in order; ``query`` returns sorted candidates."""

    settings: MapClosuresSettings = field(default_factory=MapClosuresSettings)

    def __post_init__(self) -> None:
        from map_closures.map_closures import MapClosures

        self._closures = MapClosures(self.settings.library_config())
        self._last_id = -1

    def add_and_match(self, map_id: int, points: np.ndarray) -> list[tuple[int, int]]:
        """Insert map ``map_id`` (> every earlier id) and return its candidates as
        ``[(source_id, inliers), ...]`` sorted by inliers descending, then id ascending."""
        return [(source, inliers) for source, inliers, _ in self.add_and_close(map_id, points)]

    def add_and_close(self, map_id: int, points: np.ndarray) -> list[tuple[int, int, np.ndarray]]:
        """:meth:`add_and_match` with each candidate's pose: ``(source_id, inliers,
        T_source_query (4,4))``, p_source = T @ p_query (the library's pose maps the older
        map into the query's frame, so it is inverted here)."""
        if map_id <= self._last_id:
            raise ValueError(f'MapClosures ids must increase: {map_id!r} after {self._last_id!r}')
        self._last_id = map_id
        local_map = np.ascontiguousarray(np.asarray(points, np.float64)[:, :3])
        found = self._closures.get_top_k_closures(map_id, local_map, -1)
        closures = [
            (int(c.source_id), int(c.number_of_inliers), np.linalg.inv(np.asarray(c.pose)))
            for c in found
        ]
        closures.sort(key=lambda item: (-item[1], item[0]))
        return closures


def intra_top1(
    clouds: Iterable[np.ndarray],
    database_sizes: np.ndarray,
    settings: MapClosuresSettings | None = None,
    progress: Callable[[int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Feed a sequence's submaps in time order; return ``(top1_index (N,) int64 (-1 = none),
    distance (N,) float64 in (0, 1], inliers (N,) int64)`` with the window of
    ``database_sizes`` (from ``metrics.intra_windows``) applied to the candidates."""
    settings = settings or MapClosuresSettings()
    run = MapClosuresRun(settings)
    n = len(database_sizes)
    top1 = np.full(n, -1, np.int64)
    inliers = np.zeros(n, np.int64)
    for i, points in enumerate(clouds):
        candidates = run.add_and_match(i, points)
        allowed = [(sid, count) for sid, count in candidates if sid < database_sizes[i]]
        if allowed:
            top1[i], inliers[i] = allowed[0]
        if progress is not None:
            progress(1)
    distance = np.where(top1 >= 0, inliers_to_distance(inliers, settings.inliers_threshold), 1.0)
    return top1, distance, inliers


def inter_rankings(
    database_clouds: Iterable[np.ndarray],
    num_database: int,
    query_clouds: Iterable[np.ndarray],
    num_queries: int,
    settings: MapClosuresSettings | None = None,
    progress: Callable[[int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One ordered pair: insert the database, then query. Returns ``(indices (Q, top_k)
    int64, distances (Q, top_k) float64)``, -1 / 1.0 padded."""
    settings = settings or MapClosuresSettings()
    run = MapClosuresRun(settings)
    for i, points in enumerate(database_clouds):
        run.add_and_match(i, points)
        if progress is not None:
            progress(1)
    k = settings.top_k
    indices = np.full((num_queries, k), -1, np.int64)
    distances = np.ones((num_queries, k), np.float64)
    for j, points in enumerate(query_clouds):
        candidates = run.add_and_match(num_database + ID_GAP + j, points)
        ranked = [(sid, count) for sid, count in candidates if sid < num_database][:k]
        if ranked:
            ids, counts = zip(*ranked)
            indices[j, : len(ids)] = ids
            distances[j, : len(ids)] = inliers_to_distance(counts, settings.inliers_threshold)
        if progress is not None:
            progress(1)
    return indices, distances


__all__ = [
    'ID_GAP',
    'MapClosuresRun',
    'MapClosuresSettings',
    'inliers_to_distance',
    'inter_rankings',
    'intra_top1',
]
