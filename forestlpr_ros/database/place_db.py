"""The place database: descriptors of past submaps, searched with a recency exclusion.

Each entry is one submap: an L2-normalised descriptor (D,) float32, its stamp (int ns), the
mapping run it belongs to, and optionally its pose (4,4) float64 world_T_submap and the
per-entry points (P,C) float32 (e.g. the voxel-downsampled geometry verification needs).
Ids are 0, 1, 2, ... in insertion order; within one run, stamps must not decrease, so the
entries a query may match (older than it by >= T seconds and >= K submaps) are a prefix of
that run, which faiss searches directly through an id-range selector: exclusion never leaves
fewer than k results when k eligible entries exist.

Distances are cosine distances, 1 - cos, in [0, 2] (0 = identical).

On disk (``save(dir)`` / ``load(dir)``): numbered snapshots behind an atomically replaced
``CURRENT``, every file fsynced and recorded with its sha256, earlier maps kept as backups
(forestlpr_ros.database.snapshot). No pickle anywhere.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import faiss
import numpy as np

from forestlpr_ros.config import DatabaseConfig, to_dict
from forestlpr_ros.database.snapshot import read_snapshot, write_snapshot
from forestlpr_ros.errors import BadDatabase

logger = logging.getLogger(__name__)


Scope = Literal['all', 'same_run', 'other_runs']
_SCOPES = ('all', 'same_run', 'other_runs')


@dataclass(frozen=True)
class Match:
    """One search result: entry ``id``, cosine distance 1 - cos, its stamp (ns) and run."""

    id: int
    distance: float
    stamp_ns: int
    run_id: int = 0


class _Growable:
    """An append-only numpy array with amortised O(1) appends; ``view`` is the filled part."""

    def __init__(self, dtype: np.dtype | type, tail: tuple[int, ...] = (), fill: float = 0):
        self._data = np.full((16, *tail), fill, dtype=dtype)
        self._fill = fill
        self.size = 0

    def append(self, value: np.ndarray | float | int) -> None:
        self.extend(np.asarray(value, dtype=self._data.dtype)[None])

    def extend(self, values: np.ndarray) -> None:
        need = self.size + len(values)
        if need > len(self._data):
            capacity = max(need, 2 * len(self._data))
            grown = np.full((capacity, *self._data.shape[1:]), self._fill, self._data.dtype)
            grown[: self.size] = self._data[: self.size]
            self._data = grown
        self._data[self.size : need] = values
        self.size = need

    @property
    def view(self) -> np.ndarray:
        return self._data[: self.size]


@dataclass
class _Run:
    """The entries of one mapping run, in insertion (= time) order."""

    ids: _Growable
    stamps: _Growable

    @classmethod
    def empty(cls) -> _Run:
        return cls(_Growable(np.int64), _Growable(np.int64))


def _id_ranges(ids: np.ndarray) -> list[tuple[int, int]]:
    """Sorted ids -> half-open ranges of consecutive ids (O(1) when they are consecutive)."""
    if ids[-1] - ids[0] + 1 == len(ids):
        return [(int(ids[0]), int(ids[-1]) + 1)]
    breaks = np.flatnonzero(np.diff(ids) != 1)
    starts = np.concatenate([[ids[0]], ids[breaks + 1]])
    stops = np.concatenate([ids[breaks], [ids[-1]]]) + 1
    return [(int(a), int(b)) for a, b in zip(starts, stops)]


def _normalise(descriptors: np.ndarray, dim: int) -> np.ndarray:
    """(B, dim) float32 rows scaled to unit L2 norm; zero, NaN or wrong-sized rows are errors."""
    array = np.asarray(descriptors, dtype=np.float32)
    if array.ndim == 1:
        array = array[None]
    if array.ndim != 2 or array.shape[1] != dim:
        raise BadDatabase(
            f'descriptor shape {np.shape(descriptors)!r} does not match the database '
            f'dimension {dim!r}'
        )
    if not np.all(np.isfinite(array)):
        raise BadDatabase('descriptor contains NaN or inf')
    norms = np.linalg.norm(array, axis=1, keepdims=True)
    if np.any(norms < 1e-12):
        raise BadDatabase('descriptor has zero norm and cannot be normalised')
    return np.ascontiguousarray(array / norms, dtype=np.float32)


def _check_pose(pose: np.ndarray | None) -> np.ndarray | None:
    if pose is None:
        return None
    array = np.asarray(pose, dtype=np.float64)
    if array.shape != (4, 4) or not np.all(np.isfinite(array)):
        raise BadDatabase(f'pose must be a finite (4, 4) matrix, got shape {array.shape!r}')
    return array


def _check_points(points: np.ndarray | None, columns: int | None) -> np.ndarray | None:
    if points is None:
        return None
    array = np.ascontiguousarray(points, dtype=np.float32)
    if array.ndim != 2 or array.shape[1] < 3 or columns not in (None, array.shape[1]):
        want = '(P, C >= 3)' if columns is None else f'(P, {columns})'
        raise BadDatabase(f'points must have shape {want}, got {array.shape!r}')
    return array


class PlaceDatabase:
    """Descriptors of past submaps with time/submap exclusion, multi-run, saved atomically.

    ``dim``: descriptor length D. ``identity``: the descriptor identity string (model
    configuration + weights, see ``forestlpr_ros.model.checkpoint.descriptor_identity``);
    a saved database only loads for the same identity.
    """

    def __init__(self, dim: int, identity: str, config: DatabaseConfig | None = None):
        if not isinstance(dim, (int, np.integer)) or dim < 1:
            raise BadDatabase(f'descriptor dimension must be a positive integer, got {dim!r}')
        if not isinstance(identity, str):
            raise BadDatabase(f'identity must be a string, got {identity!r}')
        self._dim = int(dim)
        self._identity = identity
        self.config = config if config is not None else DatabaseConfig()
        if self.config.threads > 0:
            faiss.omp_set_num_threads(self.config.threads)
        self._index: faiss.Index = faiss.IndexFlatIP(self._dim)
        self._kind = 'flat'
        if self.config.index == 'hnsw':
            self._index = self._new_hnsw()
            self._kind = 'hnsw'
        self._stamps = _Growable(np.int64)
        self._entry_runs = _Growable(np.int64)
        self._runs: dict[int, _Run] = {}
        self._poses: dict[int, np.ndarray] = {}
        self._points: dict[int, np.ndarray] = {}

    # -- properties ---------------------------------------------------------------------

    @property
    def dim(self) -> int:
        return self._dim

    @property
    def identity(self) -> str:
        return self._identity

    @property
    def index_kind(self) -> str:
        """The faiss index in use now: 'flat', 'ivf' (once trained) or 'hnsw'."""
        return self._kind

    def __len__(self) -> int:
        return self._stamps.size

    @property
    def run_ids(self) -> list[int]:
        """The distinct run ids present, ascending."""
        return sorted(self._runs)

    @property
    def stamps_ns(self) -> np.ndarray:
        """(N,) int64 stamps of all entries, by id (read-only view)."""
        view = self._stamps.view
        view.flags.writeable = False
        return view

    @property
    def entry_run_ids(self) -> np.ndarray:
        """(N,) int64 run id of every entry, by id (read-only view)."""
        view = self._entry_runs.view
        view.flags.writeable = False
        return view

    def last_stamp_ns(self, run_id: int = 0) -> int | None:
        """The newest stamp of run ``run_id`` (ns), None when the run has no entries."""
        run = self._runs.get(int(run_id))
        return int(run.stamps.view[-1]) if run is not None and run.stamps.size else None

    def stamp_ns(self, entry_id: int) -> int:
        return int(self._stamps.view[self._check_id(entry_id)])

    def run_id(self, entry_id: int) -> int:
        return int(self._entry_runs.view[self._check_id(entry_id)])

    def pose(self, entry_id: int) -> np.ndarray | None:
        """(4,4) float64 world_T_submap of the entry, or None when it was added without."""
        pose = self._poses.get(self._check_id(entry_id))
        return None if pose is None else pose.copy()

    def points(self, entry_id: int) -> np.ndarray | None:
        """(P,C) float32 points stored with the entry (e.g. verification geometry), or None."""
        return self._points.get(self._check_id(entry_id))

    def descriptor(self, entry_id: int) -> np.ndarray:
        """(D,) float32 unit descriptor of the entry."""
        return self._index.reconstruct(self._check_id(entry_id))

    def _check_id(self, entry_id: int) -> int:
        if not 0 <= int(entry_id) < len(self):
            raise BadDatabase(f'no entry with id {entry_id!r} (database holds {len(self)})')
        return int(entry_id)

    # -- adding -------------------------------------------------------------------------

    def add(
        self,
        descriptor: np.ndarray,
        stamp_ns: int,
        run_id: int = 0,
        pose: np.ndarray | None = None,
        *,
        points: np.ndarray | None = None,
    ) -> int:
        """Append one submap; returns its id. Stamps must not decrease within a run."""
        ids = self.add_batch(
            _normalise(descriptor, self._dim),
            np.array([stamp_ns], dtype=np.int64),
            run_id,
            poses=None if pose is None else [pose],
            points=None if points is None else [points],
        )
        return int(ids[0])

    def add_batch(
        self,
        descriptors: np.ndarray,
        stamps_ns: np.ndarray,
        run_id: int = 0,
        *,
        poses: list[np.ndarray | None] | np.ndarray | None = None,
        points: list[np.ndarray | None] | None = None,
    ) -> np.ndarray:
        """Append B submaps of one run at once: (B,D) descriptors, (B,) int ns stamps.

        Returns their ids (B,) int64. Much faster than B calls of :meth:`add` for bulk loads.
        """
        vectors = _normalise(descriptors, self._dim)
        stamps = np.asarray(stamps_ns)
        if stamps.shape != (len(vectors),) or not np.issubdtype(stamps.dtype, np.integer):
            raise BadDatabase(
                f'stamps must be {len(vectors)} integer nanoseconds, got {stamps_ns!r}'
            )
        stamps = stamps.astype(np.int64)
        run_id = int(run_id)
        run = self._runs.get(run_id)
        last = run.stamps.view[-1] if run is not None and run.stamps.size else None
        if np.any(np.diff(stamps) < 0) or (last is not None and stamps[0] < last):
            raise BadDatabase(
                f'stamps of run {run_id!r} must not decrease: got {stamps[0]!r} after '
                f'{last!r}; add entries in time order (or use a new run id)'
            )
        checked_poses = [_check_pose(p) for p in poses] if poses is not None else []
        columns = self._point_columns()
        checked_points = [_check_points(p, columns) for p in points] if points is not None else []
        if len({p.shape[1] for p in checked_points if p is not None}) > 1:
            raise BadDatabase('points of one database must all have the same columns')
        for extra, name in ((checked_poses, 'poses'), (checked_points, 'points')):
            if extra and len(extra) != len(vectors):
                raise BadDatabase(f'{name} must have one item per descriptor ({len(vectors)})')

        first = len(self)
        ids = np.arange(first, first + len(vectors), dtype=np.int64)
        self._index.add(vectors)
        self._stamps.extend(stamps)
        self._entry_runs.extend(np.full(len(vectors), run_id, np.int64))
        if run is None:
            run = self._runs[run_id] = _Run.empty()
        run.ids.extend(ids)
        run.stamps.extend(stamps)
        for entry_id, pose in zip(ids, checked_poses):
            if pose is not None:
                self._poses[int(entry_id)] = pose
        for entry_id, cloud in zip(ids, checked_points):
            if cloud is not None:
                self._points[int(entry_id)] = cloud
        if self.config.index == 'ivf' and self._kind == 'flat':
            if len(self) >= self.config.ivf_train_size:
                self._train_ivf()
        return ids

    def _point_columns(self) -> int | None:
        """Columns of the stored per-entry points (fixed by the first entry that has any)."""
        for cloud in self._points.values():
            return cloud.shape[1]
        return None

    def _new_hnsw(self) -> faiss.Index:
        index = faiss.IndexHNSWFlat(self._dim, self.config.hnsw_m, faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efSearch = self.config.hnsw_ef_search
        return index

    def _flat_vectors(self) -> np.ndarray:
        """(N, D) float32 view of the vectors held by the flat index (no copy)."""
        flat = faiss.downcast_index(self._index)
        return faiss.rev_swig_ptr(flat.get_xb(), len(self) * self._dim).reshape(-1, self._dim)

    def _train_ivf(self) -> None:
        """Replace the exact flat index by an inverted file trained on the entries so far.

        A one-off cost (k-means over ``ivf_train_size`` vectors) paid when the database
        first reaches that size; searches before it are exact.
        """
        vectors = self._flat_vectors()
        nlist = min(self.config.ivf_nlist, max(1, len(vectors) // 39))
        logger.info('training an IVF index with %d lists on %d entries', nlist, len(vectors))
        quantizer = faiss.IndexFlatIP(self._dim)
        index = faiss.IndexIVFFlat(quantizer, self._dim, nlist, faiss.METRIC_INNER_PRODUCT)
        rng = np.random.default_rng(0)
        sample_size = min(len(vectors), 64 * nlist)
        sample = vectors[np.sort(rng.choice(len(vectors), sample_size, replace=False))]
        index.train(np.ascontiguousarray(sample))
        for start in range(0, len(vectors), 65536):
            index.add(np.ascontiguousarray(vectors[start : start + 65536]))
        index.nprobe = min(self.config.ivf_nprobe, nlist)
        index.make_direct_map()  # id -> list position, so descriptor(id) works (8 B/entry)
        self._index = index
        self._kind = 'ivf'

    # -- searching ----------------------------------------------------------------------

    def _own_prefix(self, run: _Run, stamp_ns: int) -> int:
        """How many leading entries of the query's own run are eligible (time and count)."""
        stamps = run.stamps.view
        exclude_ns = int(round(self.config.exclude_recent_s * 1e9))
        eligible = int(np.searchsorted(stamps, stamp_ns - exclude_ns, side='right'))
        if self.config.exclude_recent_n > 0:
            position = int(np.searchsorted(stamps, stamp_ns, side='left'))
            eligible = min(eligible, max(0, position - self.config.exclude_recent_n + 1))
        return eligible

    def eligible_ranges(
        self, stamp_ns: int, run_id: int = 0, scope: Scope | None = None
    ) -> list[tuple[int, int]]:
        """Half-open id ranges [a, b) a query at ``stamp_ns`` of run ``run_id`` may match.

        Own run: entries >= exclude_recent_s seconds and >= exclude_recent_n submaps older
        than the query (the query's position is the number of its run's entries stamped
        strictly before it). Other runs: every entry. ``scope`` (default from the config)
        restricts to 'same_run' or 'other_runs'.
        """
        scope = scope or self.config.search_scope
        if scope not in _SCOPES:
            raise BadDatabase(f'search scope must be one of {_SCOPES!r}, got {scope!r}')
        ranges: list[tuple[int, int]] = []
        for rid, run in self._runs.items():
            if (rid == int(run_id) and scope == 'other_runs') or (
                rid != int(run_id) and scope == 'same_run'
            ):
                continue
            count = self._own_prefix(run, int(stamp_ns)) if rid == int(run_id) else run.ids.size
            if count:
                ranges.extend(_id_ranges(run.ids.view[:count]))
        ranges.sort()
        merged: list[tuple[int, int]] = []
        for start, stop in ranges:
            if merged and start <= merged[-1][1]:
                merged[-1] = (merged[-1][0], max(merged[-1][1], stop))
            else:
                merged.append((start, stop))
        return merged

    def eligible_count(self, stamp_ns: int, run_id: int = 0, scope: Scope | None = None) -> int:
        return sum(b - a for a, b in self.eligible_ranges(stamp_ns, run_id, scope))

    def search(
        self,
        descriptor: np.ndarray,
        stamp_ns: int,
        k: int | None = None,
        *,
        run_id: int = 0,
        scope: Scope | None = None,
    ) -> list[Match]:
        """The k nearest eligible entries (see :meth:`eligible_ranges`), nearest first.

        ``descriptor`` (D,) is normalised here. Returns min(k, eligible) matches: with the
        exact index always, with an approximate one by widening the search until it finds
        that many (ultimately exhaustive over the eligible entries).
        """
        k = int(k if k is not None else self.config.top_k)
        if k < 1:
            raise BadDatabase(f'k must be >= 1, got {k!r}')
        query = _normalise(descriptor, self._dim)
        ranges = self.eligible_ranges(stamp_ns, run_id, scope)
        eligible = sum(b - a for a, b in ranges)
        wanted = min(k, eligible)
        if wanted == 0:
            return []
        if len(ranges) == 1:
            selector = faiss.IDSelectorRange(*ranges[0])
        else:
            selector = faiss.IDSelectorBatch(np.concatenate([np.arange(a, b) for a, b in ranges]))
        scores, ids = self._search_selected(query, wanted, selector, ranges)
        stamps = self._stamps.view
        runs = self._entry_runs.view
        return [
            Match(int(i), float(1.0 - s), int(stamps[i]), int(runs[i]))
            for s, i in zip(scores, ids)
        ]

    def _search_selected(
        self,
        query: np.ndarray,
        wanted: int,
        selector: faiss.IDSelector,
        ranges: list[tuple[int, int]],
    ) -> tuple[np.ndarray, np.ndarray]:
        """(scores, ids) of the ``wanted`` best selected entries, widening approximate search."""
        if self._kind == 'flat':
            params = faiss.SearchParameters(sel=selector)
            scores, ids = self._index.search(query, wanted, params=params)
            return scores[0], ids[0]
        if self._kind == 'ivf':
            nlist = faiss.extract_index_ivf(self._index).nlist
            nprobe = min(self.config.ivf_nprobe, nlist)
            while True:
                params = faiss.SearchParametersIVF(sel=selector, nprobe=nprobe)
                scores, ids = self._index.search(query, wanted, params=params)
                found = ids[0] >= 0
                if found.sum() >= wanted or nprobe >= nlist:
                    return scores[0][found], ids[0][found]
                nprobe = min(nlist, nprobe * 4)
        ef = max(self.config.hnsw_ef_search, wanted)
        for _ in range(3):
            params = faiss.SearchParametersHNSW(sel=selector, efSearch=ef)
            scores, ids = self._index.search(query, wanted, params=params)
            found = ids[0] >= 0
            if found.sum() >= wanted:
                return scores[0][found], ids[0][found]
            ef *= 8
        return self._exhaustive(query, wanted, ranges)

    def _exhaustive(
        self, query: np.ndarray, wanted: int, ranges: list[tuple[int, int]]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Exact search over the eligible entries by reconstructing them (HNSW fallback)."""
        ids = np.concatenate([np.arange(a, b, dtype=np.int64) for a, b in ranges])
        vectors = self._index.reconstruct_batch(ids)
        scores = vectors @ query[0]
        order = np.argsort(-scores, kind='stable')[:wanted]
        return scores[order], ids[order]

    # -- persistence --------------------------------------------------------------------

    def save(self, directory: str | os.PathLike) -> Path:
        """Write a new snapshot into ``directory`` atomically (forestlpr_ros.database.snapshot);
        returns the snapshot folder."""
        pose_ids = np.array(sorted(self._poses), dtype=np.int64)
        poses = np.array([self._poses[i] for i in pose_ids], dtype=np.float64).reshape(-1, 4, 4)
        point_ids = np.array(sorted(self._points), dtype=np.int64)
        clouds = [self._points[i] for i in point_ids]
        offsets = np.concatenate([[0], np.cumsum([len(c) for c in clouds])]).astype(np.int64)
        points = (
            np.concatenate(clouds).astype(np.float32) if clouds else np.zeros((0, 3), np.float32)
        )
        arrays = {
            'stamps.npy': self._stamps.view,
            'run_ids.npy': self._entry_runs.view,
            'pose_ids.npy': pose_ids,
            'poses.npy': poses,
            'point_ids.npy': point_ids,
            'point_offsets.npy': offsets,
            'points.npy': points,
        }
        meta = {
            'dim': self._dim,
            'identity': self._identity,
            'count': len(self),
            'run_ids': self.run_ids,
            'index_kind': self._kind,
            'config': to_dict(self.config),
        }
        final = write_snapshot(directory, meta, arrays, self._index)
        logger.info('saved %d entries to %s', len(self), final)
        return final

    @classmethod
    def load(
        cls,
        directory: str | os.PathLike,
        expected_identity: str | None = None,
        config: DatabaseConfig | None = None,
    ) -> PlaceDatabase:
        """Load the current snapshot of ``directory`` (or a snapshot folder itself).

        Raises BadDatabase when it is missing, truncated, corrupt, of another format version,
        inconsistent, or built with another descriptor identity than ``expected_identity``
        (when given). ``config`` sets the search settings (exclusion, nprobe, ...); the saved
        index kind is kept.
        """
        folder, meta, arrays, index = read_snapshot(directory, expected_identity)
        count = int(meta['count'])
        dim = int(meta['dim'])
        stamps, run_ids = arrays['stamps.npy'], arrays['run_ids.npy']
        pose_ids, poses = arrays['pose_ids.npy'], arrays['poses.npy']
        point_ids, offsets, points = (
            arrays['point_ids.npy'],
            arrays['point_offsets.npy'],
            arrays['points.npy'],
        )
        consistent = (
            index.d == dim
            and index.ntotal == count
            and stamps.shape == (count,)
            and run_ids.shape == (count,)
            and poses.shape == (len(pose_ids), 4, 4)
            and offsets.shape == (len(point_ids) + 1,)
            and np.issubdtype(stamps.dtype, np.integer)
            and np.issubdtype(run_ids.dtype, np.integer)
            and np.issubdtype(pose_ids.dtype, np.integer)
            and np.issubdtype(point_ids.dtype, np.integer)
            and np.issubdtype(offsets.dtype, np.integer)
            and points.dtype == np.float32
            and poses.dtype == np.float64
            and points.ndim == 2
            and points.shape[1] >= 3
            and (len(offsets) == 0 or (offsets[0] == 0 and offsets[-1] == len(points)))
            and np.all(np.diff(offsets) >= 0)
            and np.all((pose_ids >= 0) & (pose_ids < count))
            and np.all((point_ids >= 0) & (point_ids < count))
        )
        if not consistent:
            raise BadDatabase(f'database {str(folder)!r} is inconsistent (sizes do not agree)')

        database = cls(dim, meta['identity'], config)
        database._index = index
        database._kind = meta.get('index_kind', 'flat')
        # ``index`` owns the C++ object; the downcast views below must not outlive it.
        if database._kind == 'ivf':
            ivf = faiss.extract_index_ivf(index)
            ivf.nprobe = min(database.config.ivf_nprobe, ivf.nlist)
            if ivf.direct_map.type == faiss.DirectMap.NoMap:
                ivf.make_direct_map()
        elif database._kind == 'hnsw':
            faiss.downcast_index(index).hnsw.efSearch = database.config.hnsw_ef_search
        database._stamps.extend(stamps.astype(np.int64))
        database._entry_runs.extend(run_ids.astype(np.int64))
        for rid in np.unique(run_ids):
            ids = np.flatnonzero(run_ids == rid)
            run = database._runs[int(rid)] = _Run.empty()
            run.ids.extend(ids)
            run.stamps.extend(stamps[ids])
            if np.any(np.diff(stamps[ids]) < 0):
                raise BadDatabase(f'database {str(folder)!r}: stamps of run {rid!r} decrease')
        database._poses = {int(i): poses[n] for n, i in enumerate(pose_ids)}
        database._points = {
            int(i): points[offsets[n] : offsets[n + 1]] for n, i in enumerate(point_ids)
        }
        logger.info('loaded %d entries (runs %s) from %s', count, database.run_ids, folder)
        return database
