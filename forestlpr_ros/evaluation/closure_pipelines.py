"""Three loop-closure pipelines run online over a sequence, as a robot would run them.

Every submap is handed over in time order and can only close a loop with what came before it:

- ``forestlpr``: :class:`LoopClosureDetector` itself (database search with the time
  exclusion, policy, re-ranking, geometric verification). The work that needs no database
  (:meth:`LoopClosureDetector.prepare`) is cached per submap with the time it took; from the
  search on, :meth:`LoopClosureDetector.process_prepared` runs live, the node's code path.
- ``scancontext``: Scan Context as SC-LIO-SAM runs it: the max-height context of the raw
  submap, ring-key KD-tree over the submaps outside the exclusion window, column-shift
  re-ranking, top-1 accepted below ``SC_DISTANCE_THRESHOLD`` (SC-LIO-SAM's 0.2); then the
  same geometric verification as ``forestlpr`` (same verifier, same candidates rule).
- ``mapclosures``: the MapClosures library's own closures: every validated candidate
  (RANSAC inliers >= its ``inliers_threshold``) of a submap that lies outside the exclusion
  window, the one with the most inliers published with the library's own pose.

Sessions (a database loaded from an earlier run): the earlier sequence runs first as a
mapping run; for ``forestlpr`` its database is saved and loaded into a fresh detector, as
the node does at start; then the later sequence runs, matching the earlier run without time
exclusion and itself with it. Closures carry database entry ids: ``0 .. M-1`` are the
earlier run's submaps.
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from forestlpr_ros.config import ForestLPRConfig, config_hash
from forestlpr_ros.errors import BadPointCloud
from forestlpr_ros.evaluation import metrics, scancontext
from forestlpr_ros.evaluation.mapclosures_peer import (
    ID_GAP,
    MapClosuresRun,
    MapClosuresSettings,
    inliers_to_distance,
)
from forestlpr_ros.io.dataset import Sequence, sequence_identity
from forestlpr_ros.io.stamps import NS_PER_S
from forestlpr_ros.loop_closure.detector import LoopClosureDetector, PreparedSubmap
from forestlpr_ros.loop_closure.types import LoopClosure
from forestlpr_ros.loop_closure.verification import SubmapGeometry

logger = logging.getLogger(__name__)

CLOSURE_METHODS = ('forestlpr', 'scancontext', 'mapclosures')
#: SC-LIO-SAM's Scan Context acceptance distance (20 x 60 contexts).
SC_DISTANCE_THRESHOLD = 0.2


@dataclass
class PreparedSequence:
    """Per submap of one sequence, what needs no database: ForestLPR's descriptor and
    verification geometry, the raw submap's Scan Context and their times (ms). ``ok`` is
    False where preprocessing rejected the submap (the node skips it)."""

    descriptors: np.ndarray  # (N, D) float32
    geometries: list[SubmapGeometry | None]
    contexts: np.ndarray  # (N, R, S) float32
    prepare_ms: np.ndarray  # (N,) preprocessing + BEV + model + geometry
    context_ms: np.ndarray  # (N,)
    ok: np.ndarray  # (N,) bool
    timings_ms: list[dict[str, float]] = field(default_factory=list)

    def prepared(self, index: int) -> PreparedSubmap:
        return PreparedSubmap(
            self.descriptors[index], self.geometries[index], self.timings_ms[index]
        )


@dataclass
class ClosureRun:
    """What one pipeline published over one sequence: closures (with database entry ids),
    the per-submap time (ms) of the submaps it processed and, after an earlier session, the
    index in the earlier sequence of each of its entries (entry ids ``0 .. M-1``)."""

    closures: list[Any]
    ms_per_submap: np.ndarray
    earlier_indices: np.ndarray | None = None
    stage_ms: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class _Closure:
    """A published closure of a peer, in the fields scoring needs."""

    query_id: int
    match_id: int
    query_stamp_ns: int
    match_stamp_ns: int
    transform: np.ndarray
    distance: float


# ---------------------------------------------------------------------------------------------
# the per-submap work, cached


def prepare_sequence(
    sequence: Sequence,
    detector: LoopClosureDetector,
    cache: Any,
    *,
    progress: Callable[[int], None] | None = None,
) -> PreparedSequence:
    """The :class:`PreparedSequence` of ``sequence`` (from ``cache``, a
    ``harness.ResultCache``, when its identity matches: the detector's descriptor identity
    and inference numerics, preprocessing and verification-geometry settings, the sequence's
    files)."""
    geometry_settings = {
        k: getattr(detector.config.verification, k)
        for k in ('voxel_size', 'ground_voxel_size', 'max_points')
    }
    from forestlpr_ros.model.inference_paths import numerics

    description = {
        'identity': detector.identity,
        'numerics': numerics(str(getattr(detector.extractor, 'precision', 'fp32'))),
        'preprocess': config_hash(detector.config.preprocess),
        'geometry': geometry_settings,
        'scancontext': scancontext.ScanContextConfig().__dict__,
        'sequence': sequence_identity(sequence),
    }
    label = f'{sequence.env}__{sequence.name}'
    names = ('descriptors', 'offsets', 'points', 'contexts', 'times')
    arrays = {name: cache.load('closures', f'{label}__{name}', description) for name in names}
    if any(array is None for array in arrays.values()):
        arrays = _compute_prepared(sequence, detector, progress)
        for name in names:
            cache.save('closures', f'{label}__{name}', description, arrays[name])
    elif progress is not None:
        progress(len(sequence))
    offsets, points, times = arrays['offsets'], arrays['points'], arrays['times']
    geometries: list[SubmapGeometry | None] = []
    timings: list[dict[str, float]] = []
    stages = ('preprocess', 'bev', 'model', 'geometry')
    for i in range(len(sequence)):
        a, b = int(offsets[i]), int(offsets[i + 1])
        geometries.append(SubmapGeometry.from_array(points[a:b]) if b > a else None)
        timings.append(dict(zip(stages, map(float, times[i, :4]))))
    return PreparedSequence(
        descriptors=arrays['descriptors'],
        geometries=geometries,
        contexts=arrays['contexts'],
        prepare_ms=times[:, :4].sum(axis=1),
        context_ms=times[:, 4],
        ok=np.diff(offsets) > 0,
        timings_ms=timings,
    )


def _compute_prepared(
    sequence: Sequence, detector: LoopClosureDetector, progress: Callable[[int], None] | None
) -> dict[str, np.ndarray]:
    descriptors = np.zeros((len(sequence), detector.dim), np.float32)
    contexts = []
    times = np.zeros((len(sequence), 5))
    parts, offsets = [], [0]
    for i in range(len(sequence)):
        points = sequence.load_points(i)
        start = time.perf_counter()
        contexts.append(scancontext.scan_context(points))
        times[i, 4] = (time.perf_counter() - start) * 1e3
        try:
            prepared = detector.prepare(points)
        except BadPointCloud as err:
            logger.warning('%s/%s submap %d: %s', sequence.env, sequence.name, i, err)
            offsets.append(offsets[-1])
        else:
            descriptors[i] = prepared.descriptor
            parts.append(prepared.geometry.points)
            offsets.append(offsets[-1] + len(prepared.geometry.points))
            times[i, :4] = [prepared.timings_ms[k] for k in ('preprocess', 'bev', 'model',
                                                             'geometry')]  # fmt: skip
        if progress is not None:
            progress(1)
    return {
        'descriptors': descriptors,
        'offsets': np.asarray(offsets, np.int64),
        'points': np.concatenate(parts) if parts else np.zeros((0, 4), np.float32),
        'contexts': np.stack(contexts).astype(np.float32),
        'times': times,
    }


# ---------------------------------------------------------------------------------------------
# forestlpr


def run_forestlpr(
    detector_factory: Callable[[], LoopClosureDetector],
    sequence: Sequence,
    prepared: PreparedSequence,
    earlier: tuple[Sequence, PreparedSequence] | None = None,
) -> ClosureRun:
    """The detector over ``sequence`` (after a mapping run over ``earlier`` whose database it
    saves and loads, when given); returns what it published for ``sequence``."""
    detector = detector_factory()
    earlier_indices = None
    if earlier is not None:
        _feed_detector(detector, *earlier)
        with tempfile.TemporaryDirectory(prefix='forestlpr_session_') as folder:
            detector.save_database(folder)
            detector = detector_factory()
            detector.load_database(folder)
        earlier_indices = np.flatnonzero(earlier[1].ok)
    closures, stages = _feed_detector(detector, sequence, prepared)
    return ClosureRun(closures, stages.get('total', np.zeros(0)), earlier_indices, stages)


def _feed_detector(
    detector: LoopClosureDetector, sequence: Sequence, prepared: PreparedSequence
) -> tuple[list[LoopClosure], dict[str, np.ndarray]]:
    """Closures and per-stage times (ms, one value per processed submap)."""
    closures: list[LoopClosure] = []
    stages: dict[str, list[float]] = {}
    for i in range(len(sequence)):
        if not prepared.ok[i]:
            continue
        closures += detector.process_prepared(prepared.prepared(i), int(sequence.stamps_ns[i]))
        for stage, value in detector.last_timings_ms.items():
            stages.setdefault(stage, []).append(value)
    return closures, {k: np.asarray(v, np.float64) for k, v in stages.items()}


# ---------------------------------------------------------------------------------------------
# Scan Context + verification


def run_scancontext(
    detector_factory: Callable[[], LoopClosureDetector],
    sequence: Sequence,
    prepared: PreparedSequence,
    earlier: tuple[Sequence, PreparedSequence] | None = None,
    *,
    threshold: float = SC_DISTANCE_THRESHOLD,
) -> ClosureRun:
    """Scan Context retrieval with the detector's exclusion rule and verification."""
    detector = detector_factory()
    entries: list[tuple[int, np.ndarray, SubmapGeometry]] = []  # (stamp, context, geometry)
    earlier_indices = None
    if earlier is not None:
        _feed_scancontext(detector, *earlier, entries, 0, threshold)
        earlier_indices = np.flatnonzero(earlier[1].ok)
    closures, ms = _feed_scancontext(
        detector, sequence, prepared, entries, len(entries), threshold
    )
    return ClosureRun(closures, ms, earlier_indices)


def _feed_scancontext(
    detector: LoopClosureDetector,
    sequence: Sequence,
    prepared: PreparedSequence,
    entries: list[tuple[int, np.ndarray, SubmapGeometry]],
    run_start: int,
    threshold: float,
) -> tuple[list[_Closure], np.ndarray]:
    config = detector.config
    closures: list[_Closure] = []
    ms = []
    stamps_s = sequence.stamps_ns / NS_PER_S
    sizes = metrics.database_sizes(
        stamps_s,
        config.database.exclude_recent_s,
        exclude_recent_n=config.database.exclude_recent_n,
    )
    kept = np.flatnonzero(prepared.ok)
    database = None
    for i in kept:
        start = time.perf_counter()
        # entries of this run that are eligible: the kept submaps of the prefix [0, sizes[i])
        own = int(np.searchsorted(kept, sizes[i]))
        eligible = run_start + own
        if database is None or len(database) != eligible:
            database = scancontext.ScanContextDatabase(
                np.stack([e[1] for e in entries[:eligible]]) if eligible else np.zeros((0, 1, 1))
            )
        ranking = database.query(prepared.contexts[i])
        geometry = prepared.geometries[i]
        if len(ranking.indices) and ranking.distances[0] < threshold:
            candidates = [
                int(c) for c, d in zip(ranking.indices, ranking.distances) if d < threshold
            ][: config.verification.candidates]
            for candidate in candidates:
                result = detector.verifier.verify(geometry, entries[candidate][2])
                if result.accepted:
                    closures.append(
                        _Closure(
                            query_id=len(entries),
                            match_id=candidate,
                            query_stamp_ns=int(sequence.stamps_ns[i]),
                            match_stamp_ns=int(entries[candidate][0]),
                            transform=result.transform,
                            distance=float(ranking.distances[0]),
                        )
                    )
                    break
        entries.append((int(sequence.stamps_ns[i]), prepared.contexts[i], geometry))
        ms.append(
            (time.perf_counter() - start) * 1e3 + prepared.prepare_ms[i] + prepared.context_ms[i]
        )
    return closures, np.asarray(ms, np.float64)


# ---------------------------------------------------------------------------------------------
# MapClosures


def mapclosures_candidates(
    sequence: Sequence,
    cache: Any,
    settings: MapClosuresSettings,
    earlier: Sequence | None = None,
    *,
    progress: Callable[[int], None] | None = None,
) -> np.ndarray:
    """Every validated candidate of every submap of ``sequence`` as MapClosures finds it fed
    in time order (after ``earlier``'s submaps when given, ids ``0 .. M-1``; the sequence's
    ids start at ``M + ID_GAP``): rows (query, source id, inliers, ms, T_match_query (16)),
    float64, cached. ``source`` of the sequence's own submaps is its index + M + ID_GAP."""
    from forestlpr_ros.evaluation.harness import MapClosuresMethod

    description = {
        'identity': MapClosuresMethod(settings).identity(),
        'sequence': sequence_identity(sequence),
        'earlier': None if earlier is None else sequence_identity(earlier),
        'protocol': 'closures',
    }
    label = f'{sequence.env}__{sequence.name}' + (f'__after__{earlier.name}' if earlier else '')
    cached = cache.load('closures_mapclosures', label, description)
    if cached is not None:
        if progress is not None:
            progress(len(sequence) + (len(earlier) if earlier else 0))
        return cached
    run = MapClosuresRun(settings)
    offset = 0
    if earlier is not None:
        for j in range(len(earlier)):
            run.add_and_match(j, earlier.load_points(j))
            if progress is not None:
                progress(1)
        offset = len(earlier) + ID_GAP
    rows = []
    for i in range(len(sequence)):
        points = sequence.load_points(i)
        start = time.perf_counter()
        found = run.add_and_close(offset + i, points)
        ms = (time.perf_counter() - start) * 1e3
        rows.append([i, -1, 0, ms, *np.eye(4).ravel()])  # one row per query: its time
        rows += [[i, source, inliers, ms, *pose.ravel()] for source, inliers, pose in found]
        if progress is not None:
            progress(1)
    array = np.asarray(rows, np.float64)
    cache.save('closures_mapclosures', label, description, array)
    return array


def run_mapclosures(
    sequence: Sequence,
    candidates: np.ndarray,
    config: ForestLPRConfig,
    settings: MapClosuresSettings,
    earlier: Sequence | None = None,
) -> ClosureRun:
    """The library's closures under the detector's exclusion rule: for each submap, its
    validated candidate with the most inliers (>= ``inliers_threshold``) among the submaps it
    may match, published with the library's pose."""
    stamps_s = sequence.stamps_ns / NS_PER_S
    sizes = metrics.database_sizes(
        stamps_s,
        config.database.exclude_recent_s,
        exclude_recent_n=config.database.exclude_recent_n,
    )
    earlier_size = len(earlier) if earlier is not None else 0
    offset = earlier_size + ID_GAP if earlier is not None else 0
    earlier_indices = np.arange(earlier_size) if earlier is not None else None
    closures: list[_Closure] = []
    ms = np.zeros(len(sequence))
    for i in range(len(sequence)):
        rows = candidates[candidates[:, 0] == i]
        ms[i] = rows[0, 3]
        best = None
        for row in rows[1:]:
            source, inliers = int(row[1]), int(row[2])
            if inliers < settings.inliers_threshold:
                continue
            if source < earlier_size:
                match_stamp = int(earlier.stamps_ns[source])
                match_id = source
            elif offset <= source < offset + sizes[i]:
                match_stamp = int(sequence.stamps_ns[source - offset])
                match_id = earlier_size + source - offset
            else:
                continue
            if best is None or inliers > best[1]:
                best = (match_id, inliers, match_stamp, row[4:].reshape(4, 4))
        if best is not None:
            closures.append(
                _Closure(
                    query_id=earlier_size + i,
                    match_id=best[0],
                    query_stamp_ns=int(sequence.stamps_ns[i]),
                    match_stamp_ns=best[2],
                    transform=best[3],
                    distance=float(inliers_to_distance(best[1], settings.inliers_threshold)),
                )
            )
    return ClosureRun(closures, ms, earlier_indices)


def with_rerank(config: ForestLPRConfig, **changes: Any) -> ForestLPRConfig:
    """``config`` with verification fields changed (e.g. ``rerank_top_k=10``)."""
    return replace(config, verification=replace(config.verification, **changes))


# ---------------------------------------------------------------------------------------------
# all of it, scored


@dataclass
class ClosureResult:
    """One method on one sequence (or one later session): what it published, scored."""

    run: ClosureRun
    evaluation: Any  # closures.ClosureEvaluation
    sequence: Sequence
    earlier: Sequence | None = None

    def row(self) -> dict[str, Any]:
        """The JSON row: the issue's keys, then counts and the 95th-percentile time."""
        evaluation = self.evaluation
        summary = evaluation.summary()
        ms = self.run.ms_per_submap
        return {
            'precision': summary['precision'],
            'recall': summary['recall'],
            'closures': evaluation.num_closures,
            'false': evaluation.false_closures,
            'false_distances_m': summary['false_distances_m'],
            'median_translation_error_m': summary['median_translation_error_m'],
            'median_rotation_error_deg': summary['median_rotation_error_deg'],
            'ms_per_submap': round(float(np.median(ms)), 2) if ms.size else None,
            'ms_per_submap_p95': round(float(np.percentile(ms, 95)), 2) if ms.size else None,
            'revisits': evaluation.num_revisits,
            'revisits_found': evaluation.found_revisits,
            'ms_stages': {
                stage: round(float(np.median(values)), 2)
                for stage, values in self.run.stage_ms.items()
                if values.size
            },
        }


@dataclass
class ClosureEvaluations:
    """``results[method][sequence key]`` and ``sessions[method]['<later> after <earlier>']``."""

    results: dict[str, dict[str, ClosureResult]] = field(default_factory=dict)
    sessions: dict[str, dict[str, ClosureResult]] = field(default_factory=dict)
    threshold_m: float = metrics.REVISIT_THRESHOLD_M
    time_window_s: float = 0.0

    def payload(self) -> dict[str, Any]:
        from forestlpr_ros.evaluation.report import column_means

        closures = {m: {k: r.row() for k, r in rows.items()} for m, rows in self.results.items()}
        sessions = {m: {k: r.row() for k, r in rows.items()} for m, rows in self.sessions.items()}
        keys = ('precision', 'recall', 'median_translation_error_m', 'median_rotation_error_deg',
                'ms_per_submap')  # fmt: skip
        out: dict[str, Any] = {
            'closures': closures,
            'closures_mean': column_means(closures, keys),
            'closures_settings': {
                'time_window_s': self.time_window_s,
                'threshold_m': self.threshold_m,
                'scancontext_threshold': SC_DISTANCE_THRESHOLD,
            },
        }
        if sessions:
            out['closures_sessions'] = sessions
            out['closures_sessions_mean'] = column_means(sessions, keys)
        return out


def evaluate_closure_pipelines(
    sequences: dict[str, Sequence],
    methods: list[str],
    detector_factory: Callable[[], LoopClosureDetector],
    cache: Any,
    *,
    threshold_m: float = metrics.REVISIT_THRESHOLD_M,
    sessions: bool = False,
    mapclosures_settings: MapClosuresSettings | None = None,
    progress: Callable[[int, str], Any] | None = None,
) -> ClosureEvaluations:
    """Run each of ``methods`` (of :data:`CLOSURE_METHODS`) online over every sequence and
    score what it published; with ``sessions``, also every later sequence of an environment
    after the one before it (sorted by name) as a second session."""
    from forestlpr_ros.evaluation.closures import EarlierSession, evaluate_closures

    unknown = [m for m in methods if m not in CLOSURE_METHODS]
    if unknown:
        from forestlpr_ros.errors import BadConfig

        raise BadConfig(f'no closure pipeline {unknown[0]!r}; known: {list(CLOSURE_METHODS)!r}')
    settings = mapclosures_settings or MapClosuresSettings()
    detector = detector_factory()
    config = detector.config
    window = config.database.exclude_recent_s
    out = ClosureEvaluations(threshold_m=threshold_m, time_window_s=window)
    prepared: dict[str, PreparedSequence] = {}
    needs_prepared = any(m in ('forestlpr', 'scancontext') for m in methods)

    def bar(total: int, text: str):
        return progress(total, text) if progress is not None else _NoBar()

    if needs_prepared:
        for key, sequence in sequences.items():
            with bar(len(sequence), f'prepare {key}') as b:
                prepared[key] = prepare_sequence(sequence, detector, cache, progress=b.update)
    pairs: list[tuple[str | None, str]] = [(None, key) for key in sequences]
    if sessions:
        by_env: dict[str, list[str]] = {}
        for key, sequence in sequences.items():
            by_env.setdefault(sequence.env, []).append(key)
        for keys in by_env.values():
            keys.sort(key=lambda k: sequences[k].name)
            pairs += list(zip(keys[:-1], keys[1:]))
    for method in methods:
        for earlier_key, key in pairs:
            sequence = sequences[key]
            before = sequences[earlier_key] if earlier_key else None
            label = key if earlier_key is None else f'{key} after {earlier_key}'
            if method == 'mapclosures':
                total = len(sequence) + (len(before) if before is not None else 0)
                with bar(total, f'mapclosures {label}') as b:
                    rows = mapclosures_candidates(
                        sequence, cache, settings, before, progress=b.update
                    )
                run = run_mapclosures(sequence, rows, config, settings, before)
            else:
                earlier = (before, prepared[earlier_key]) if before is not None else None
                runner = run_forestlpr if method == 'forestlpr' else run_scancontext
                with bar(len(sequence), f'{method} {label}'):
                    run = runner(detector_factory, sequence, prepared[key], earlier)
            earlier_session = None
            if before is not None and run.earlier_indices is not None:
                earlier_session = EarlierSession(
                    before.stamps_ns[run.earlier_indices], before.poses[run.earlier_indices]
                )
            evaluation = evaluate_closures(
                sequence.stamps_ns,
                sequence.poses,
                run.closures,
                exclude_recent_s=window,
                exclude_recent_n=config.database.exclude_recent_n,
                threshold_m=threshold_m,
                earlier=earlier_session,
            )
            target = out.results if earlier_key is None else out.sessions
            target.setdefault(method, {})[label] = ClosureResult(run, evaluation, sequence, before)
    return out


class _NoBar:
    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def update(self, count: int = 1) -> None:
        return None
