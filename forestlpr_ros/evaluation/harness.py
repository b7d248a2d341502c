"""The evaluation protocol: datasets -> per-method outputs (cached) -> Wild-Places metrics.

One pass over each sequence's submaps computes the outputs of every requested per-submap
method that is not cached yet (a submap is read, and preprocessed, once for all of them); the
methods (forestlpr_ros.evaluation.methods) then answer the intra-sequence top-1 and the
inter-sequence rankings each in their own way, and this module scores them. What a query may
match (its database prefix) and which queries are revisits are computed once per sequence
and shared by every method.

Cache (forestlpr_ros.evaluation.cache): ``<cache_dir>/<method>/<env>__<seq>__<key>.npy``
with a ``.json`` beside it, written atomically. ``key`` hashes the method's identity
(checkpoint digest and configuration hash for the model; the grid / library settings for the
peers), the sequence's identity (stamps, cloud file names, sizes and mtimes) and, for
MapClosures results, the protocol settings they depend on. A submap that cannot be
preprocessed gets an all-zero output (distance 1 to everything) and a warning, so it still
counts as a query and a database entry.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from collections.abc import Sequence as SequenceType
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from forestlpr_ros.config import config_hash
from forestlpr_ros.errors import BadConfig, BadDataset, BadPointCloud
from forestlpr_ros.evaluation import metrics
from forestlpr_ros.evaluation.cache import ResultCache, default_cache_dir, sequence_label
from forestlpr_ros.evaluation.methods import (
    METHOD_NAMES,
    ForestLPRMethod,
    MapClosuresMethod,
    Method,
    Retrieval,
    ScanContextMethod,
    ScanContextStarMethod,
    SequenceView,
    build_methods,
    checkpoint_labels,
    progress_bar,
    resolve_checkpoints,
)
from forestlpr_ros.io.dataset import (
    Sequence,
    SequenceInfo,
    find_sequences,
    load_sequence,
    sequence_identity,
)

logger = logging.getLogger(__name__)

#: Submaps read (and the model run) per step: model batches, bounded memory.
BATCH_SUBMAPS = 8


@dataclass(frozen=True)
class EvaluationSettings:
    """The protocol's parameters (docs/design.md §3)."""

    time_window_s: float = 600.0
    threshold_m: float = metrics.REVISIT_THRESHOLD_M
    top_k: int = metrics.INTER_TOP_K
    reference_window: bool = False
    distance_thresholds_m: tuple[float, ...] = tuple(float(d) for d in range(1, 11))
    intra: bool = True
    inter: bool = True

    def __post_init__(self) -> None:
        if self.time_window_s < 0:
            raise BadConfig(f'time window must be >= 0 s, got {self.time_window_s!r}')
        if self.threshold_m <= 0:
            raise BadConfig(f'distance threshold must be > 0 m, got {self.threshold_m!r}')
        if self.top_k < 1:
            raise BadConfig(f'top_k must be >= 1, got {self.top_k!r}')


# ---------------------------------------------------------------------------------------------
# per-sequence outputs


def sequence_outputs(
    sequence: Sequence,
    methods: SequenceType[Method],
    cache: ResultCache,
    *,
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """Per-submap outputs of the per-submap methods (not MapClosures), cached. One pass over
    the submaps for the missing ones; each distinct preprocessing runs once per submap."""
    identity = sequence_identity(sequence)
    outputs: dict[str, np.ndarray] = {}
    todo: list[tuple[Method, dict[str, Any]]] = []
    for method in methods:
        if not method.per_submap:
            continue
        description = {
            'method': method.cache_name,
            'identity': method.identity(),
            'sequence': identity,
        }
        cached = cache.load(method.cache_name, sequence_label(sequence), description)
        if cached is not None and len(cached) == len(sequence):
            outputs[method.name] = cached
        else:
            todo.append((method, description))
    if not todo:
        return outputs
    from forestlpr_ros.preprocessing import Preprocessor

    preprocessors: dict[str, Preprocessor] = {}
    for method, _ in todo:
        if method.preprocess_config is not None:
            key = config_hash(method.preprocess_config)
            preprocessors.setdefault(key, Preprocessor(method.preprocess_config))
    rows: dict[str, list[np.ndarray]] = {method.name: [] for method, _ in todo}
    failures = 0
    with progress_bar(len(sequence), f'{sequence.env}/{sequence.name}', progress) as bar:
        for start in range(0, len(sequence), BATCH_SUBMAPS):
            indices = range(start, min(start + BATCH_SUBMAPS, len(sequence)))
            clouds = [sequence.load_points(index) for index in indices]
            pre: dict[str, list[np.ndarray | None]] = {}
            for key, preprocessor in preprocessors.items():
                pre[key] = []
                for index, points in zip(indices, clouds):
                    try:
                        pre[key].append(preprocessor.run(points).points)
                    except BadPointCloud as err:
                        logger.debug('submap %d of %s: %s', index, sequence.name, err)
                        pre[key].append(None)
            for method, _ in todo:
                if method.preprocess_config is not None:
                    inputs = pre[config_hash(method.preprocess_config)]
                else:
                    inputs = [None] * len(clouds)
                rows[method.name] += method.describe_batch(clouds, inputs)
            failures += sum(
                any(items[i] is None for items in pre.values()) for i in range(len(clouds))
            )
            bar.update(len(clouds))
    if failures:
        logger.warning(
            '%s/%s: %d of %d submaps could not be preprocessed; they get empty descriptors',
            sequence.env,
            sequence.name,
            failures,
            len(sequence),
        )
    for method, description in todo:
        array = np.stack(rows[method.name]).astype(np.float32)
        outputs[method.name] = array
        cache.save(method.cache_name, sequence_label(sequence), description, array)
    return outputs


# ---------------------------------------------------------------------------------------------
# evaluation


@dataclass
class Evaluation:
    """Everything an evaluation produced: scores and the per-query details behind them."""

    settings: EvaluationSettings
    methods: list[str]
    sequences: dict[str, Sequence]
    intra: dict[str, dict[str, metrics.IntraMetrics]] = field(default_factory=dict)
    inter_pairs: dict[str, dict[str, list[tuple[str, str, metrics.InterPairMetrics]]]] = field(
        default_factory=dict
    )
    r1_vs_distance: dict[str, dict[str, list[float | None]]] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)

    def positions(self, seq_key: str) -> np.ndarray:
        return metrics.planar_positions(self.sequences[seq_key].poses)

    def payload(self) -> dict[str, Any]:
        """The JSON form: ``intra`` / ``inter`` exactly as the issue specifies, plus extras."""
        intra = {
            method: {seq: {'r1': _num(m.r1), 'f1': _num(m.f1)} for seq, m in rows.items()}
            for method, rows in self.intra.items()
        }
        inter = {}
        inter_pairs = {}
        for method, envs in self.inter_pairs.items():
            inter[method] = {}
            inter_pairs[method] = {}
            for env, pairs in envs.items():
                mean = metrics.average_pairs([p for _, _, p in pairs])
                inter[method][env] = {'r1': mean['r1'], 'mrr': mean['mrr']}
                inter_pairs[method][env] = [
                    {
                        'database': db,
                        'query': q,
                        'r1': _num(p.r1),
                        'mrr': _num(p.mrr),
                        'num_evaluated': p.num_evaluated,
                    }
                    for db, q, p in pairs
                ]
        from forestlpr_ros.evaluation.report import column_means

        counts = {}
        for rows in self.intra.values():
            for seq, m in rows.items():
                counts[seq] = {
                    'num_submaps': m.num_submaps,
                    'num_queries': m.num_queries,
                    'num_revisits': m.num_revisits,
                }
        return {
            'intra': intra,
            'inter': inter,
            'mean': {
                'intra': column_means(intra, ('f1', 'r1')),
                'inter': column_means(inter, ('r1', 'mrr')),
            },
            'r1_vs_distance': {
                'thresholds_m': list(self.settings.distance_thresholds_m),
                'intra': self.r1_vs_distance,
            },
            'operating_point': {
                method: metrics.operating_point(list(rows.values()))
                for method, rows in self.intra.items()
            },
            'inter_pairs': inter_pairs,
            'counts': {'intra': counts},
            'settings': asdict(self.settings),
            'timings_s': self.timings_s,
        }


def _num(value: float) -> float | None:
    return None if value is None or not np.isfinite(value) else float(value)


def sequence_key(info: SequenceInfo, infos: SequenceType[SequenceInfo]) -> str:
    """The sequence's column name: its name, or ``env/name`` where names repeat."""
    same = [i for i in infos if i.name == info.name]
    return info.name if len(same) == 1 else f'{info.env}/{info.name}'


def select_sequences(root: str | Path, wanted: SequenceType[str] | None) -> list[SequenceInfo]:
    """The dataset's sequences, or those named in ``wanted`` (by ``name`` or ``env/name``)."""
    infos = find_sequences(root)
    if not wanted:
        return infos
    chosen = []
    for name in wanted:
        match = [i for i in infos if name in (i.name, f'{i.env}/{i.name}')]
        if not match:
            known = [f'{i.env}/{i.name}' for i in infos]
            raise BadDataset(f'no sequence {name!r} in {str(root)!r}; found {known!r}')
        chosen += [m for m in match if m not in chosen]
    return chosen


def evaluate(
    infos: SequenceType[SequenceInfo],
    methods: SequenceType[Method],
    settings: EvaluationSettings | None = None,
    *,
    cache: ResultCache | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> Evaluation:
    """Run every method on every sequence under the intra- and inter-sequence protocols.

    Intra on each sequence; inter on every ordered pair of the sequences of each environment
    (environments with fewer than two selected sequences are skipped). Outputs are cached.
    """
    settings = settings or EvaluationSettings()
    cache = cache or ResultCache(None)
    say = log or logger.info
    keys = {sequence_key(info, infos): info for info in infos}
    sequences = {key: load_sequence(info) for key, info in keys.items()}
    result = Evaluation(settings=settings, methods=[m.name for m in methods], sequences=sequences)
    retrieval = Retrieval(
        time_window_s=settings.time_window_s,
        reference_window=settings.reference_window,
        top_k=settings.top_k,
        cache=cache,
        progress=progress,
    )
    views: dict[str, SequenceView] = {}
    started = time.perf_counter()
    for key, sequence in sequences.items():
        outputs = sequence_outputs(sequence, methods, cache, progress=progress)
        stamps_s = (sequence.stamps_ns - sequence.stamps_ns[0]) / 1e9
        _, sizes = metrics.intra_windows(
            stamps_s, settings.time_window_s, reference_window=settings.reference_window
        )
        views[key] = SequenceView(sequence, outputs, stamps_s, sizes)
    result.timings_s['describe'] = time.perf_counter() - started

    if settings.intra:
        started = time.perf_counter()
        for key, view in views.items():
            _score_intra(result, key, view, methods, retrieval, say)
        result.timings_s['intra'] = time.perf_counter() - started

    if settings.inter:
        started = time.perf_counter()
        envs: dict[str, list[str]] = {}
        for key, sequence in sequences.items():
            envs.setdefault(sequence.env, []).append(key)
        for env, members in envs.items():
            if len(members) < 2:
                continue
            for method in methods:
                pairs = []
                for db_key in members:
                    for q_key in members:
                        if db_key == q_key:
                            continue
                        database, query = views[db_key], views[q_key]
                        indices = method.inter_ranking(database, query, retrieval)
                        scored = metrics.evaluate_inter_pair(
                            query.sequence.poses,
                            database.sequence.poses,
                            indices,
                            threshold_m=settings.threshold_m,
                            top_k=settings.top_k,
                        )
                        pairs.append((db_key, q_key, scored))
                result.inter_pairs.setdefault(method.name, {})[env] = pairs
        result.timings_s['inter'] = time.perf_counter() - started
    return result


def _score_intra(
    result: Evaluation,
    key: str,
    view: SequenceView,
    methods: SequenceType[Method],
    retrieval: Retrieval,
    say: Callable[[str], None],
) -> None:
    """Every method's intra-sequence scores on one sequence; which queries are revisits
    (the nearest eligible submap's distance) is computed once for all of them."""
    settings = result.settings
    stamps_s, poses = view.stamps_s, view.sequence.poses
    duration = float(stamps_s[-1]) if len(stamps_s) else 0.0
    if duration < settings.time_window_s:
        say(
            f'{key}: {duration:.0f} s long, shorter than the {settings.time_window_s:g} s '
            'time window: no intra-sequence queries (try --time-window-s)'
        )
    protocol = {
        'time_window_s': settings.time_window_s,
        'reference_window': settings.reference_window,
        'nearest_m': metrics.nearest_eligible_m(poses, view.sizes),
    }
    for method in methods:
        top1, distance = method.intra_top1(view, retrieval)
        result.intra.setdefault(method.name, {})[key] = metrics.evaluate_intra(
            poses, stamps_s, top1, distance, threshold_m=settings.threshold_m, **protocol
        )
        curve = metrics.intra_recall_vs_threshold(
            poses, stamps_s, top1, thresholds_m=settings.distance_thresholds_m, **protocol
        )
        result.r1_vs_distance.setdefault(method.name, {})[key] = [_num(v) for v in curve]


__all__ = [
    'METHOD_NAMES',
    'Evaluation',
    'EvaluationSettings',
    'ForestLPRMethod',
    'MapClosuresMethod',
    'Method',
    'ResultCache',
    'ScanContextMethod',
    'ScanContextStarMethod',
    'build_methods',
    'checkpoint_labels',
    'default_cache_dir',
    'evaluate',
    'progress_bar',
    'resolve_checkpoints',
    'select_sequences',
    'sequence_identity',
    'sequence_outputs',
]
