"""The evaluation harness: datasets -> per-method outputs (cached) -> Wild-Places metrics.

One pass over each sequence's submaps computes the outputs of every requested method that is
not cached yet (a submap is read, and preprocessed, once for all of them):

- ``forestlpr`` (or ``forestlpr:<label>`` for several checkpoints / the ablation): the model's
  L2-normalised global descriptor of the preprocessed cloud's BEV slices, (N, D) float32;
  retrieval by cosine distance. Preprocessing and BEV use the checkpoint's own configuration
  (a model is tied to the input it was trained on).
- ``scancontext``: max-height Scan Context of the raw submap, (N, 20, 60) float32.
- ``scancontext_star``: density Scan Context of the preprocessed cloud, (N, 20, 60).
- ``mapclosures``: no per-submap output; its intra-sequence top-1 per sequence and its
  inter-sequence rankings per ordered pair are computed by the library and cached instead.

Cache: ``<cache_dir>/<method>/<env>__<seq>__<key>.npy`` with a ``.json`` beside it, written
atomically. ``key`` hashes the method's identity (checkpoint digest and configuration hash for
the model; the grid / library settings for the peers), the sequence's identity (stamps, cloud
file names, sizes and mtimes) and, for MapClosures results, the protocol settings they depend
on. A submap that cannot be preprocessed gets an all-zero output (distance 1 to everything)
and a warning, so it still counts as a query and a database entry.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import time
from collections.abc import Callable
from collections.abc import Sequence as SequenceType
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from forestlpr_ros.config import ForestLPRConfig, PreprocessConfig, config_hash
from forestlpr_ros.errors import BadCheckpoint, BadConfig, BadDataset, BadPointCloud
from forestlpr_ros.evaluation import metrics, scancontext
from forestlpr_ros.evaluation.mapclosures_peer import MapClosuresSettings
from forestlpr_ros.io.atomic import atomic_open, atomic_write_text
from forestlpr_ros.io.dataset import (
    Sequence,
    SequenceInfo,
    find_sequences,
    load_sequence,
    sequence_identity,
)

logger = logging.getLogger(__name__)

METHOD_NAMES = ('forestlpr', 'scancontext', 'scancontext_star', 'mapclosures')
CACHE_VERSION = 1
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
# methods


class Method:
    """A place-recognition method under evaluation. ``kind`` decides how it retrieves:
    'descriptor' (cosine on (N, D)), 'scancontext' (ring key + re-ranking on (N, R, S)) or
    'mapclosures' (the library on raw points)."""

    name: str
    kind: str
    preprocess_config: PreprocessConfig | None = None

    @property
    def cache_name(self) -> str:
        """Cache folder: the method family, not the row label (``forestlpr:paper`` and
        ``forestlpr`` share descriptors when their identities agree)."""
        return self.name.split(':', 1)[0]

    def identity(self) -> dict[str, Any]:
        raise NotImplementedError

    def describe(self, points: np.ndarray, preprocessed: np.ndarray | None) -> np.ndarray:
        raise NotImplementedError

    def describe_batch(
        self, points: list[np.ndarray], preprocessed: list[np.ndarray | None]
    ) -> list[np.ndarray]:
        """Outputs of several submaps; a submap whose preprocessing failed (None where the
        method needs it) gets :meth:`empty_output`."""
        needs = self.preprocess_config is not None
        return [
            self.empty_output() if needs and pre is None else self.describe(p, pre)
            for p, pre in zip(points, preprocessed)
        ]

    def empty_output(self) -> np.ndarray:
        raise NotImplementedError


class ForestLPRMethod(Method):
    """The model from a checkpoint: preprocessing -> BEV slices -> descriptor."""

    kind = 'descriptor'

    def __init__(self, checkpoint_path: str | Path, name: str = 'forestlpr') -> None:
        from forestlpr_ros.model.checkpoint import load_checkpoint
        from forestlpr_ros.model.inference import DescriptorExtractor

        self.name = name
        self.checkpoint_path = Path(checkpoint_path)
        if not self.checkpoint_path.is_file():
            raise BadCheckpoint(f'checkpoint {str(self.checkpoint_path)!r} does not exist')
        loaded = load_checkpoint(self.checkpoint_path)
        self.config: ForestLPRConfig = loaded.config
        self.metadata = dict(getattr(loaded, 'metadata', {}) or {})
        self.extractor = DescriptorExtractor(loaded.model, loaded.config)
        self.preprocess_config = self.config.preprocess
        self.variant = self.config.model.variant
        # config hash of preprocess + bev + model and the weights' digest (model.checkpoint)
        self._identity = loaded.identity

    def identity(self) -> dict[str, Any]:
        return {'descriptor_identity': self._identity}

    def describe(self, points: np.ndarray, preprocessed: np.ndarray | None) -> np.ndarray:
        return self.describe_batch([points], [preprocessed])[0]

    def describe_batch(
        self, points: list[np.ndarray], preprocessed: list[np.ndarray | None]
    ) -> list[np.ndarray]:
        from forestlpr_ros.bev import bev_slices

        slices = [bev_slices(pre, self.config.bev) for pre in preprocessed if pre is not None]
        described = iter(np.asarray(self.extractor.describe_batch(slices), np.float32))
        return [self.empty_output() if pre is None else next(described) for pre in preprocessed]

    def empty_output(self) -> np.ndarray:
        return np.zeros(self.extractor.dim, np.float32)


class ScanContextMethod(Method):
    """Max-height Scan Context on the raw submap (Wild-Places reference settings)."""

    kind = 'scancontext'
    name = 'scancontext'

    def __init__(self, config: scancontext.ScanContextConfig | None = None) -> None:
        self.config = config or scancontext.ScanContextConfig()

    def identity(self) -> dict[str, Any]:
        return {'grid': asdict(self.config), 'variant': 'max_height'}

    def describe(self, points: np.ndarray, preprocessed: np.ndarray | None) -> np.ndarray:
        return scancontext.scan_context(points, self.config)

    def empty_output(self) -> np.ndarray:
        return np.zeros((self.config.num_rings, self.config.num_sectors), np.float32)


class ScanContextStarMethod(ScanContextMethod):
    """The paper's Scan-Context*: density Scan Context of the preprocessed cloud."""

    name = 'scancontext_star'

    def __init__(
        self,
        preprocess_config: PreprocessConfig,
        config: scancontext.ScanContextConfig | None = None,
    ) -> None:
        grid = config or scancontext.ScanContextConfig(
            max_range=preprocess_config.crop_radius, sensor_height=0.0
        )
        super().__init__(grid)
        self.preprocess_config = preprocess_config

    def identity(self) -> dict[str, Any]:
        return {
            'grid': asdict(self.config),
            'variant': 'density',
            'preprocess': config_hash(self.preprocess_config),
        }

    def describe(self, points: np.ndarray, preprocessed: np.ndarray | None) -> np.ndarray:
        return scancontext.density_scan_context(preprocessed, self.config)


class MapClosuresMethod(Method):
    """The PyPI MapClosures library on the raw submaps."""

    kind = 'mapclosures'
    name = 'mapclosures'

    def __init__(self, settings: MapClosuresSettings | None = None) -> None:
        self.settings = settings or MapClosuresSettings()

    def identity(self) -> dict[str, Any]:
        from importlib.metadata import PackageNotFoundError, version

        try:
            library = version('map-closures')
        except PackageNotFoundError:
            library = 'unknown'
        return {'settings': self.settings.identity(), 'library': library}


def resolve_checkpoints(paths: SequenceType[str | Path] | None) -> list[Path]:
    """``--checkpoint`` values -> checkpoint files; nothing given -> the shipped weights.

    A folder stands for the ``*.pt`` files in it (sorted) or, where it holds none, for the
    ``best.pt`` (else ``last.pt``) of each of its sub-folders: one training run per variant
    (``runs/ablation/{paper,single,...}/best.pt``). Raises BadCheckpoint if nothing is found.
    """
    if not paths:
        from forestlpr_ros.model.checkpoint import default_checkpoint_path

        default = Path(default_checkpoint_path())
        if not default.is_file():
            raise BadCheckpoint(
                f'no --checkpoint given and the shipped weights {str(default)!r} do not exist '
                'yet; train a model (forestlpr train) or pass --checkpoint FILE'
            )
        return [default]
    files: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            found = sorted(path.glob('*.pt'))
            if not found:
                for run in sorted(p for p in path.iterdir() if p.is_dir()):
                    pick = next(
                        (run / n for n in ('best.pt', 'last.pt') if (run / n).is_file()), None
                    )
                    if pick is not None:
                        found.append(pick)
            if not found:
                raise BadCheckpoint(
                    f'checkpoint folder {str(path)!r} holds no *.pt file and no run folder '
                    'with best.pt or last.pt'
                )
            files += found
        elif path.is_file():
            files.append(path)
        else:
            raise BadCheckpoint(f'checkpoint {str(path)!r} does not exist')
    return files


def checkpoint_labels(variants: SequenceType[str], paths: SequenceType[Path]) -> list[str]:
    """Row labels of several checkpoints: the model variant where unique, else the file stem
    where unique, else the parent folder's name (``<run>/best.pt``) plus the stem."""
    labels = []
    stems = [p.stem for p in paths]
    for variant, path in zip(variants, paths):
        if list(variants).count(variant) == 1:
            labels.append(variant)
        elif stems.count(path.stem) == 1:
            labels.append(path.stem)
        else:
            labels.append(f'{path.parent.name}/{path.stem}')
    return labels


def build_methods(
    names: SequenceType[str],
    checkpoints: SequenceType[Path],
    *,
    preprocess_config: PreprocessConfig | None = None,
    label_by_variant: bool = False,
) -> list[Method]:
    """Methods by name. ``forestlpr`` expands to one method per checkpoint, named
    ``forestlpr`` for a single one and ``forestlpr:<variant or file stem>`` otherwise (or
    always with ``label_by_variant``, the ablation). Scan-Context* uses the first checkpoint's
    preprocessing when the model is evaluated too (same input for both), else
    ``preprocess_config``."""
    unknown = [n for n in names if n not in METHOD_NAMES]
    if unknown:
        raise BadConfig(f'unknown method {unknown[0]!r}; known: {list(METHOD_NAMES)!r}')
    methods: list[Method] = []
    models: list[ForestLPRMethod] = []
    if 'forestlpr' in names:
        loaded = [ForestLPRMethod(path) for path in checkpoints]
        if label_by_variant or len(checkpoints) > 1:
            labels = checkpoint_labels([m.variant for m in loaded], list(checkpoints))
            for method, label in zip(loaded, labels):
                method.name = f'forestlpr:{label}'
        models = loaded
    preprocess = models[0].preprocess_config if models else preprocess_config
    for name in names:
        if name == 'forestlpr':
            methods += models
        elif name == 'scancontext':
            methods.append(ScanContextMethod())
        elif name == 'scancontext_star':
            methods.append(ScanContextStarMethod(preprocess or PreprocessConfig()))
        elif name == 'mapclosures':
            methods.append(MapClosuresMethod())
    return methods


# ---------------------------------------------------------------------------------------------
# cache


def _key(payload: Any) -> str:
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


class ResultCache:
    """``.npy`` arrays with a ``.json`` description, keyed by content; ``root=None`` disables."""

    def __init__(self, root: str | Path | None) -> None:
        self.root = Path(root) if root is not None else None
        self.hits = 0
        self.misses = 0

    def _paths(self, method: str, label: str, key: str) -> tuple[Path, Path]:
        folder = self.root / method.replace(':', '_').replace('/', '_')
        stem = f'{label}__{key}'.replace('/', '_')
        return folder / f'{stem}.npy', folder / f'{stem}.json'

    def load(self, method: str, label: str, description: dict[str, Any]) -> np.ndarray | None:
        if self.root is None:
            return None
        key = _key(description)
        array_path, meta_path = self._paths(method, label, key)
        try:
            meta = json.loads(meta_path.read_text())
            if meta.get('key') != key or meta.get('version') != CACHE_VERSION:
                raise ValueError('stale')
            array = np.load(array_path, allow_pickle=False)
        except (OSError, ValueError) as err:
            if not isinstance(err, FileNotFoundError):
                logger.debug('cache miss for %s %s: %s', method, label, err)
            self.misses += 1
            return None
        self.hits += 1
        return array

    def save(
        self, method: str, label: str, description: dict[str, Any], array: np.ndarray
    ) -> None:
        if self.root is None:
            return
        key = _key(description)
        array_path, meta_path = self._paths(method, label, key)
        try:
            buffer = io.BytesIO()
            np.save(buffer, np.asarray(array), allow_pickle=False)
            with atomic_open(array_path) as handle:
                handle.write(buffer.getvalue())
            meta = {
                'version': CACHE_VERSION,
                'key': key,
                'method': method,
                'label': label,
                'shape': list(np.shape(array)),
                'dtype': str(np.asarray(array).dtype),
                'created': time.strftime('%Y-%m-%dT%H:%M:%S'),
                'description': description,
            }
            atomic_write_text(meta_path, json.dumps(meta, indent=1, default=str))
        except OSError as err:
            logger.warning('could not write the cache under %s: %s', self.root, err)


# ---------------------------------------------------------------------------------------------
# per-sequence outputs


def progress_bar(total: int, desc: str, enabled: bool):
    """A progress bar on stderr; into a log file (not a terminal) an update every 30 s."""
    import sys

    from tqdm import tqdm

    interactive = sys.stderr.isatty()
    return tqdm(
        total=total,
        desc=desc,
        unit='submap',
        disable=not enabled,
        mininterval=0.1 if interactive else 30.0,
    )


def _label(sequence: Sequence) -> str:
    return f'{sequence.env}__{sequence.name}'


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
        if method.kind == 'mapclosures':
            continue
        description = {
            'method': method.cache_name,
            'identity': method.identity(),
            'sequence': identity,
        }
        cached = cache.load(method.cache_name, _label(sequence), description)
        if cached is not None and len(cached) == len(sequence):
            outputs[method.name] = cached
        else:
            todo.append((method, description))
    if not todo:
        return outputs
    preprocessors: dict[str, Any] = {}
    for method, _ in todo:
        if method.preprocess_config is not None:
            key = config_hash(method.preprocess_config)
            if key not in preprocessors:
                from forestlpr_ros.preprocessing import Preprocessor

                preprocessors[key] = Preprocessor(method.preprocess_config)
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
        cache.save(method.cache_name, _label(sequence), description, array)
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


def _intra_top1(
    method: Method,
    sequence: Sequence,
    outputs: dict[str, np.ndarray],
    stamps_s: np.ndarray,
    settings: EvaluationSettings,
    cache: ResultCache,
    progress: bool,
) -> tuple[np.ndarray, np.ndarray]:
    _, sizes = metrics.intra_windows(
        stamps_s, settings.time_window_s, reference_window=settings.reference_window
    )
    if method.kind == 'descriptor':
        return metrics.intra_top1_from_descriptors(
            outputs[method.name],
            stamps_s,
            settings.time_window_s,
            reference_window=settings.reference_window,
        )
    if method.kind == 'scancontext':
        top1, distance, _ = scancontext.intra_top1(outputs[method.name], sizes, settings.top_k)
        return top1, distance
    from forestlpr_ros.evaluation import mapclosures_peer

    description = {
        'method': method.name,
        'identity': method.identity(),
        'sequence': sequence_identity(sequence),
        'protocol': 'intra',
        'time_window_s': settings.time_window_s,
        'reference_window': settings.reference_window,
    }
    cached = cache.load(method.cache_name, _label(sequence) + '__intra', description)
    if cached is None:
        with progress_bar(len(sequence), f'mapclosures {sequence.name}', progress) as bar:
            top1, distance, inliers = mapclosures_peer.intra_top1(
                (sequence.load_points(i) for i in range(len(sequence))),
                sizes,
                method.settings,
                progress=bar.update,
            )
        cached = np.stack([top1, distance, inliers]).astype(np.float64)
        cache.save(method.cache_name, _label(sequence) + '__intra', description, cached)
    return cached[0].astype(np.int64), cached[1]


def _inter_ranking(
    method: Method,
    database: Sequence,
    query: Sequence,
    outputs: dict[str, dict[str, np.ndarray]],
    db_key: str,
    q_key: str,
    settings: EvaluationSettings,
    cache: ResultCache,
    progress: bool,
) -> np.ndarray:
    if method.kind == 'descriptor':
        indices, _ = metrics.inter_rankings_from_descriptors(
            outputs[q_key][method.name], outputs[db_key][method.name], settings.top_k
        )
        return indices
    if method.kind == 'scancontext':
        indices, _ = scancontext.inter_rankings(
            outputs[q_key][method.name], outputs[db_key][method.name], settings.top_k
        )
        return indices
    from forestlpr_ros.evaluation import mapclosures_peer

    mc_settings = MapClosuresSettings(**{**method.settings.identity(), 'top_k': settings.top_k})
    description = {
        'method': method.name,
        'identity': method.identity(),
        'database': sequence_identity(database),
        'query': sequence_identity(query),
        'protocol': 'inter',
        'top_k': settings.top_k,
    }
    label = f'{_label(database)}__vs__{query.name}'
    cached = cache.load(method.cache_name, label, description)
    if cached is None:
        total = len(database) + len(query)
        with progress_bar(total, f'mapclosures {query.name} in {database.name}', progress) as bar:
            indices, distances = mapclosures_peer.inter_rankings(
                (database.load_points(i) for i in range(len(database))),
                len(database),
                (query.load_points(i) for i in range(len(query))),
                len(query),
                mc_settings,
                progress=bar.update,
            )
        cached = np.stack([indices, distances]).astype(np.float64)
        cache.save(method.cache_name, label, description, cached)
    return cached[0].astype(np.int64)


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
    outputs: dict[str, dict[str, np.ndarray]] = {}
    started = time.perf_counter()
    for key, sequence in sequences.items():
        outputs[key] = sequence_outputs(sequence, methods, cache, progress=progress)
    result.timings_s['describe'] = time.perf_counter() - started

    if settings.intra:
        started = time.perf_counter()
        for key, sequence in sequences.items():
            stamps_s = (sequence.stamps_ns - sequence.stamps_ns[0]) / 1e9
            duration = float(stamps_s[-1]) if len(stamps_s) else 0.0
            if duration < settings.time_window_s:
                say(
                    f'{key}: {duration:.0f} s long, shorter than the {settings.time_window_s:g} s '
                    'time window: no intra-sequence queries (try --time-window-s)'
                )
            for method in methods:
                top1, distance = _intra_top1(
                    method, sequence, outputs[key], stamps_s, settings, cache, progress
                )
                scored = metrics.evaluate_intra(
                    sequence.poses,
                    stamps_s,
                    top1,
                    distance,
                    time_window_s=settings.time_window_s,
                    threshold_m=settings.threshold_m,
                    reference_window=settings.reference_window,
                )
                result.intra.setdefault(method.name, {})[key] = scored
                curve = metrics.intra_recall_vs_threshold(
                    sequence.poses,
                    stamps_s,
                    top1,
                    time_window_s=settings.time_window_s,
                    thresholds_m=settings.distance_thresholds_m,
                    reference_window=settings.reference_window,
                )
                result.r1_vs_distance.setdefault(method.name, {})[key] = [_num(v) for v in curve]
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
                        database, query = sequences[db_key], sequences[q_key]
                        indices = _inter_ranking(
                            method,
                            database,
                            query,
                            outputs,
                            db_key,
                            q_key,
                            settings,
                            cache,
                            progress,
                        )
                        scored = metrics.evaluate_inter_pair(
                            query.poses,
                            database.poses,
                            indices,
                            threshold_m=settings.threshold_m,
                            top_k=settings.top_k,
                        )
                        pairs.append((db_key, q_key, scored))
                result.inter_pairs.setdefault(method.name, {})[env] = pairs
        result.timings_s['inter'] = time.perf_counter() - started
    return result


def default_cache_dir(dataset: str | Path, out_dir: str | Path) -> Path:
    """``<dataset>/.cache/forestlpr`` if writable, else ``<out>/.cache``."""
    preferred = Path(dataset) / '.cache' / 'forestlpr'
    try:
        preferred.mkdir(parents=True, exist_ok=True)
        probe = preferred / '.write_test'
        probe.write_bytes(b'')
        probe.unlink()
        return preferred
    except OSError:
        return Path(out_dir) / '.cache'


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
    'resolve_checkpoints',
    'select_sequences',
    'sequence_identity',
    'sequence_outputs',
]
