"""The place-recognition methods the evaluation compares, each retrieving in its own way.

- :class:`ForestLPRMethod` (``forestlpr``, or ``forestlpr:<label>`` for several checkpoints
  / the ablation): the model's L2-normalised global descriptor of the front end's BEV slices,
  (N, D) float32; retrieval by cosine distance. Preprocessing and BEV use the checkpoint's
  own configuration (a model is tied to the input it was trained on).
- :class:`ScanContextMethod` (``scancontext``): max-height Scan Context of the raw submap,
  (N, 20, 60) float32; ring key + column-shift re-ranking.
- :class:`ScanContextStarMethod` (``scancontext_star``): density Scan Context of the
  preprocessed cloud, (N, 20, 60).
- :class:`MapClosuresMethod` (``mapclosures``): no per-submap output; its intra-sequence
  top-1 per sequence and its inter-sequence rankings per ordered pair are computed by the
  library and cached instead.

Each method answers the protocol's two questions itself (:meth:`Method.intra_top1`,
:meth:`Method.inter_ranking`), so the protocol (forestlpr_ros.evaluation.harness) never asks
which kind of method it holds.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from collections.abc import Sequence as SequenceType
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from forestlpr_ros.config import ForestLPRConfig, PreprocessConfig, config_hash
from forestlpr_ros.errors import BadCheckpoint, BadConfig
from forestlpr_ros.evaluation import metrics, scancontext
from forestlpr_ros.evaluation.cache import ResultCache, sequence_label
from forestlpr_ros.evaluation.mapclosures_peer import MapClosuresSettings
from forestlpr_ros.io.dataset import Sequence, sequence_identity

METHOD_NAMES = ('forestlpr', 'scancontext', 'scancontext_star', 'mapclosures')


def progress_bar(total: int, desc: str, enabled: bool):
    """A progress bar on stderr; into a log file (not a terminal) an update every 30 s."""
    from tqdm import tqdm

    interactive = sys.stderr.isatty()
    return tqdm(
        total=total,
        desc=desc,
        unit='submap',
        disable=not enabled,
        mininterval=0.1 if interactive else 30.0,
    )


@dataclass(frozen=True)
class SequenceView:
    """One sequence as retrieval sees it: its per-submap outputs by method name, stamps
    (s from the first) and each query's database prefix size (0: not a query), computed once
    per sequence for every method."""

    sequence: Sequence
    outputs: dict[str, np.ndarray]
    stamps_s: np.ndarray
    sizes: np.ndarray


@dataclass(frozen=True)
class Retrieval:
    """What a method's retrieval may depend on besides the sequences: the protocol's
    window settings, the inter-sequence top-k, the cache and the progress bars."""

    time_window_s: float
    reference_window: bool
    top_k: int
    cache: ResultCache
    progress: bool


class Method:
    """A place-recognition method under evaluation.

    Per-submap methods (``per_submap``) :meth:`describe` each submap once (cached by the
    protocol); every method answers :meth:`intra_top1` and :meth:`inter_ranking`."""

    name: str
    preprocess_config: PreprocessConfig | None = None
    per_submap: bool = True
    #: (query outputs, database outputs, k) -> (indices, distances) (Q, k), per-submap methods
    rank_outputs: Callable[..., tuple[np.ndarray, np.ndarray]]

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

    def intra_top1(
        self, view: SequenceView, retrieval: Retrieval
    ) -> tuple[np.ndarray, np.ndarray]:
        """(top1_index (N,) int64, top1_distance (N,)) of every query against its own
        database prefix (-1 where there is no candidate)."""
        raise NotImplementedError

    def inter_ranking(
        self, database: SequenceView, query: SequenceView, retrieval: Retrieval
    ) -> np.ndarray:
        """(Q, top_k) int64 database indices, best first, for every query submap; a
        per-submap method ranks its outputs with :attr:`rank_outputs`."""
        indices, _ = self.rank_outputs(
            query.outputs[self.name], database.outputs[self.name], retrieval.top_k
        )
        return indices


class ForestLPRMethod(Method):
    """The model from a checkpoint: the front end's BEV slices -> descriptor."""

    rank_outputs = staticmethod(metrics.inter_rankings_from_descriptors)

    def __init__(
        self, checkpoint_path: str | Path, name: str = 'forestlpr', precision: str = 'auto'
    ) -> None:
        from forestlpr_ros.frontend import Frontend
        from forestlpr_ros.model.checkpoint import load_checkpoint
        from forestlpr_ros.model.inference import DescriptorExtractor

        self.name = name
        self.checkpoint_path = Path(checkpoint_path)
        if not self.checkpoint_path.is_file():
            raise BadCheckpoint(f'checkpoint {str(self.checkpoint_path)!r} does not exist')
        loaded = load_checkpoint(self.checkpoint_path)
        self.config: ForestLPRConfig = loaded.config
        self.metadata = dict(getattr(loaded, 'metadata', {}) or {})
        self.extractor = DescriptorExtractor(loaded.model, loaded.config, precision=precision)
        self.frontend = Frontend(self.config)
        self.preprocess_config = self.config.preprocess
        self.variant = self.config.model.variant
        # config hash of preprocess + bev + model and the weights' digest (model.checkpoint)
        self._identity = loaded.identity

    def identity(self) -> dict[str, Any]:
        from forestlpr_ros.model.inference_paths import numerics

        return {
            'descriptor_identity': self._identity,
            'numerics': numerics(self.extractor.precision),
        }

    def describe(self, points: np.ndarray, preprocessed: np.ndarray | None) -> np.ndarray:
        return self.describe_batch([points], [preprocessed])[0]

    def describe_batch(
        self, points: list[np.ndarray], preprocessed: list[np.ndarray | None]
    ) -> list[np.ndarray]:
        slices = [self.frontend.rasterise(pre) for pre in preprocessed if pre is not None]
        described = iter(np.asarray(self.extractor.describe_batch(slices), np.float32))
        return [self.empty_output() if pre is None else next(described) for pre in preprocessed]

    def empty_output(self) -> np.ndarray:
        return np.zeros(self.extractor.dim, np.float32)

    def intra_top1(
        self, view: SequenceView, retrieval: Retrieval
    ) -> tuple[np.ndarray, np.ndarray]:
        return metrics.intra_top1_from_descriptors(
            view.outputs[self.name],
            view.stamps_s,
            retrieval.time_window_s,
            reference_window=retrieval.reference_window,
        )


class ScanContextMethod(Method):
    """Max-height Scan Context on the raw submap (Wild-Places reference settings)."""

    name = 'scancontext'
    rank_outputs = staticmethod(scancontext.inter_rankings)

    def __init__(self, config: scancontext.ScanContextConfig | None = None) -> None:
        self.config = config or scancontext.ScanContextConfig()

    def identity(self) -> dict[str, Any]:
        return {'grid': asdict(self.config), 'variant': 'max_height'}

    def describe(self, points: np.ndarray, preprocessed: np.ndarray | None) -> np.ndarray:
        return scancontext.scan_context(points, self.config)

    def empty_output(self) -> np.ndarray:
        return np.zeros((self.config.num_rings, self.config.num_sectors), np.float32)

    def intra_top1(
        self, view: SequenceView, retrieval: Retrieval
    ) -> tuple[np.ndarray, np.ndarray]:
        top1, distance, _ = scancontext.intra_top1(
            view.outputs[self.name], view.sizes, retrieval.top_k
        )
        return top1, distance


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
    """The PyPI MapClosures library on the raw submaps, run per sequence (and pair) and
    cached with the protocol settings its answers depend on."""

    name = 'mapclosures'
    per_submap = False

    def __init__(self, settings: MapClosuresSettings | None = None) -> None:
        self.settings = settings or MapClosuresSettings()

    def identity(self) -> dict[str, Any]:
        from importlib.metadata import PackageNotFoundError, version

        try:
            library = version('map-closures')
        except PackageNotFoundError:
            library = 'unknown'
        return {'settings': self.settings.identity(), 'library': library}

    def intra_top1(
        self, view: SequenceView, retrieval: Retrieval
    ) -> tuple[np.ndarray, np.ndarray]:
        from forestlpr_ros.evaluation import mapclosures_peer

        sequence = view.sequence
        description = {
            'method': self.name,
            'identity': self.identity(),
            'sequence': sequence_identity(sequence),
            'protocol': 'intra',
            'time_window_s': retrieval.time_window_s,
            'reference_window': retrieval.reference_window,
        }
        label = sequence_label(sequence) + '__intra'
        cached = retrieval.cache.load(self.cache_name, label, description)
        if cached is None:
            bar = progress_bar(len(sequence), f'mapclosures {sequence.name}', retrieval.progress)
            with bar:
                top1, distance, inliers = mapclosures_peer.intra_top1(
                    (sequence.load_points(i) for i in range(len(sequence))),
                    view.sizes,
                    self.settings,
                    progress=bar.update,
                )
            cached = np.stack([top1, distance, inliers]).astype(np.float64)
            retrieval.cache.save(self.cache_name, label, description, cached)
        return cached[0].astype(np.int64), cached[1]

    def inter_ranking(
        self, database: SequenceView, query: SequenceView, retrieval: Retrieval
    ) -> np.ndarray:
        from forestlpr_ros.evaluation import mapclosures_peer

        settings = MapClosuresSettings(**{**self.settings.identity(), 'top_k': retrieval.top_k})
        db, q = database.sequence, query.sequence
        description = {
            'method': self.name,
            'identity': self.identity(),
            'database': sequence_identity(db),
            'query': sequence_identity(q),
            'protocol': 'inter',
            'top_k': retrieval.top_k,
        }
        label = f'{sequence_label(db)}__vs__{q.name}'
        cached = retrieval.cache.load(self.cache_name, label, description)
        if cached is None:
            total = len(db) + len(q)
            bar = progress_bar(total, f'mapclosures {q.name} in {db.name}', retrieval.progress)
            with bar:
                indices, distances = mapclosures_peer.inter_rankings(
                    (db.load_points(i) for i in range(len(db))),
                    len(db),
                    (q.load_points(i) for i in range(len(q))),
                    len(q),
                    settings,
                    progress=bar.update,
                )
            cached = np.stack([indices, distances]).astype(np.float64)
            retrieval.cache.save(self.cache_name, label, description, cached)
        return cached[0].astype(np.int64)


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
    precision: str = 'auto',
) -> list[Method]:
    """Methods by name. ``forestlpr`` expands to one method per checkpoint, named
    ``forestlpr`` for a single one and ``forestlpr:<variant or file stem>`` otherwise (or
    always with ``label_by_variant``, the ablation). Scan-Context* uses the first checkpoint's
    preprocessing when the model is evaluated too (same input for both), else
    ``preprocess_config``. ``precision``: the models' inference path (``auto``: the one the
    node would choose on this CPU)."""
    unknown = [n for n in names if n not in METHOD_NAMES]
    if unknown:
        raise BadConfig(f'unknown method {unknown[0]!r}; known: {list(METHOD_NAMES)!r}')
    methods: list[Method] = []
    models: list[ForestLPRMethod] = []
    if 'forestlpr' in names:
        loaded = [ForestLPRMethod(path, precision=precision) for path in checkpoints]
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
