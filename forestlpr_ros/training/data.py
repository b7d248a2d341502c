"""Training data: BEV tensors cached on disk, samples, positives, negatives, augmentation.

The expensive part of a training sample is its preprocessing (denoise, CSF ground
segmentation, height normalisation) and BEV rasterisation, so it is done once per dataset and
configuration and cached as ``.npy`` memory maps::

    <cache_dir>/<key>/<env>__<seq>/slices.npy     (N, S + 1, G, G) uint8, value / 255
                                  /meta.npz       stamps_ns (N,), poses (N, 4, 4), valid (N,)
                                  /voxels_<v>.npz keys (K,) int64 sorted per submap,
                                                  offsets (N + 1,) int64, for voxel size v m

Channels ``0..S-1`` are the model's BEV slices (``bev_slices`` with ``config.bev``); channel
``S`` is the single BEV of the whole band (``bev.num_slices = 1``), stage 1's input and the
``single`` ablation's. ``key`` hashes the preprocess and bev sections and the sequence's
identity (name, submap count, first and last stamp), so a changed configuration or dataset
never reads stale tensors. The images are stored as uint8 (a step of 1/255; 86 KB per
submap, half of float16), so that the 32+ worlds of a training campaign fit on disk and in
the page cache; :func:`decode_bev` turns them back into float32. A sequence folder appears
only once complete (it is written under a temporary name and renamed). The voxel sets (for
the overlap of positives) need no preprocessing; another voxel size only adds a
``voxels_<v>.npz``.

Positives follow the paper: voxel IoU of the two clouds aligned with ground-truth poses above
``positive_iou`` (IoU, not ``min``). Negatives are submaps further than
``negative_distance`` metres away, or from another environment.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import multiprocessing
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from forestlpr_ros.config import BevConfig, ForestLPRConfig, config_hash
from forestlpr_ros.errors import BadDataset, ForestLPRError
from forestlpr_ros.io.dataset import sequence_identity
from forestlpr_ros.training.augment import transform_images
from forestlpr_ros.training.config import TrainingConfig
from forestlpr_ros.training.loss import NEIGHBOUR
from forestlpr_ros.training.overlap import submap_voxel_keys, voxel_iou

logger = logging.getLogger(__name__)

CACHE_FORMAT = 2  # 2: uint8 images (1: float16)


def encode_bev(images: np.ndarray) -> np.ndarray:
    """BEV images in [0, 1] -> uint8 (round to the nearest 1/255)."""
    return np.clip(np.rint(np.asarray(images, np.float32) * 255.0), 0, 255).astype(np.uint8)


def decode_bev(images: np.ndarray) -> np.ndarray:
    """Cached images (uint8, or float16 / float32 in [0, 1]) -> float32 in [0, 1]."""
    if images.dtype == np.uint8:
        return images.astype(np.float32) * np.float32(1.0 / 255.0)
    return np.asarray(images, np.float32)


def band_bev_config(bev: BevConfig) -> BevConfig:
    """The single BEV of the whole band: one slice spanning all of ``bev``'s slices."""
    return dataclasses.replace(bev, num_slices=1, slice_height=bev.slice_height * bev.num_slices)


def single_variant_config(config: ForestLPRConfig) -> ForestLPRConfig:
    """``config`` for the ``single`` variant: model.variant single, one band slice."""
    model = dataclasses.replace(config.model, variant='single')
    return dataclasses.replace(config, model=model, bev=band_bev_config(config.bev))


@dataclass
class CachedSequence:
    """One sequence's cached tensors; ``slices`` is a read-only memory map."""

    env: str
    name: str
    stamps_ns: np.ndarray  # (N,) int64
    poses: np.ndarray  # (N, 4, 4) float64 world_T_submap
    valid: np.ndarray  # (N,) bool: preprocessing succeeded
    slices: np.ndarray  # (N, S + 1, G, G) uint8 (value / 255) or float16 in [0, 1]
    voxels: np.ndarray  # (K,) int64
    voxel_offsets: np.ndarray  # (N + 1,) int64

    def __len__(self) -> int:
        return int(self.stamps_ns.size)

    @property
    def label(self) -> str:
        return f'{self.env}/{self.name}'

    def keys(self, i: int) -> np.ndarray:
        return self.voxels[self.voxel_offsets[i] : self.voxel_offsets[i + 1]]


# ---------------------------------------------------------------------------------------------
# building the cache (worker processes)

_WORKER: dict[str, Any] = {}


def _worker_init(config: ForestLPRConfig, voxel_size: float) -> None:
    from forestlpr_ros.frontend import Frontend

    torch.set_num_threads(1)
    _WORKER['frontend'] = Frontend(config)
    _WORKER['config'] = config
    _WORKER['voxel_size'] = voxel_size


def _voxelise_submap(task: tuple[int, np.ndarray]) -> tuple[int, np.ndarray]:
    """(index, pose) -> (index, voxel keys) of the raw submap in the world frame."""
    index, pose = task
    config: ForestLPRConfig = _WORKER['config']
    points = _WORKER['sequence'].load_points(index)
    return index, submap_voxel_keys(
        points, pose, _WORKER['voxel_size'], crop_radius=config.preprocess.crop_radius
    )


def _process_submap(task: tuple[int, np.ndarray]) -> tuple[int, np.ndarray, np.ndarray, bool]:
    """(index, pose) -> (index, slices (S+1, G, G) uint8, voxel keys, valid)."""
    from forestlpr_ros.bev import bev_slices

    index, pose = task
    config: ForestLPRConfig = _WORKER['config']
    sequence = _WORKER['sequence']
    points = sequence.load_points(index)
    count = config.bev.num_slices
    grid = config.bev.grid_cells
    keys = submap_voxel_keys(
        points, pose, _WORKER['voxel_size'], crop_radius=config.preprocess.crop_radius
    )
    try:
        seen = _WORKER['frontend'].run(points)
        band = bev_slices(seen.result.points, band_bev_config(config.bev))
    except ForestLPRError as err:
        logger.warning('submap %d of %s skipped: %s', index, sequence.name, err)
        return index, np.zeros((count + 1, grid, grid), np.uint8), keys, False
    stacked = encode_bev(np.concatenate([seen.slices, band], axis=0))
    return index, stacked, keys, True


def sequence_cache_key(sequence: Any, config: ForestLPRConfig) -> str:
    """Hash of what the cached tensors of ``sequence`` depend on."""
    identity = {
        'format': CACHE_FORMAT,
        'config': config_hash(config.preprocess, config.bev),
        'sequence': sequence_identity(sequence),
    }
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16]


def _voxel_file(folder: Path, voxel_size: float) -> Path:
    return folder / f'voxels_{voxel_size:g}.npz'


def _run_tasks(function, tasks, config, voxel_size, workers, bar):
    """Yield ``function(task)`` results (any order) from ``workers`` forked processes."""
    if workers > 1:
        context = multiprocessing.get_context('fork')
        with context.Pool(workers, _worker_init, (config, voxel_size)) as pool:
            for result in pool.imap_unordered(function, tasks, 4):
                bar.update()
                yield result
    else:
        threads = torch.get_num_threads()
        _worker_init(config, voxel_size)
        torch.set_num_threads(threads)
        for task in tasks:
            result = function(task)
            bar.update()
            yield result


def _save_voxels(path: Path, keys: list[np.ndarray]) -> None:
    from forestlpr_ros.io.atomic import atomic_open

    offsets = np.zeros(len(keys) + 1, np.int64)
    offsets[1:] = np.cumsum([k.size for k in keys])
    with atomic_open(path) as handle:
        np.savez(
            handle, keys=np.concatenate(keys) if keys else np.zeros(0, np.int64), offsets=offsets
        )


def _open_cached(folder: Path, env: str, name: str, voxel_size: float) -> CachedSequence:
    meta = np.load(folder / 'meta.npz')
    voxels = np.load(_voxel_file(folder, voxel_size))
    return CachedSequence(
        env=env,
        name=name,
        stamps_ns=meta['stamps_ns'].astype(np.int64),
        poses=meta['poses'].astype(np.float64),
        valid=meta['valid'].astype(bool),
        slices=np.load(folder / 'slices.npy', mmap_mode='r'),
        voxels=voxels['keys'],
        voxel_offsets=voxels['offsets'],
    )


def cache_sequence(
    sequence: Any,
    config: ForestLPRConfig,
    cache_dir: str | os.PathLike,
    *,
    voxel_size: float,
    workers: int = 1,
    progress: bool = True,
) -> CachedSequence:
    """Cached tensors of one ``forestlpr_ros.io.dataset.Sequence``, built if missing.

    ``workers`` processes preprocess submaps in parallel (fork start method, one torch thread
    each). The result is written to a temporary folder and renamed, so an interrupted build
    leaves no half cache behind.
    """
    from tqdm import tqdm

    key = sequence_cache_key(sequence, config)
    folder = Path(cache_dir) / key / f'{sequence.env}__{sequence.name}'
    count = len(sequence.stamps_ns)
    poses = np.asarray(sequence.poses, np.float64)
    tasks = [(i, poses[i]) for i in range(count)]
    label = f'{sequence.env}/{sequence.name}'
    _WORKER['sequence'] = sequence
    try:
        if (folder / 'meta.npz').exists():
            if not _voxel_file(folder, voxel_size).exists():
                keys: list[np.ndarray] = [np.zeros(0, np.int64)] * count
                with tqdm(total=count, desc=f'voxels {label}', disable=not progress) as bar:
                    for index, voxel in _run_tasks(
                        _voxelise_submap, tasks, config, voxel_size, workers, bar
                    ):
                        keys[index] = voxel
                _save_voxels(_voxel_file(folder, voxel_size), keys)
            return _open_cached(folder, sequence.env, sequence.name, voxel_size)
        if count == 0:
            raise BadDataset(f'sequence {label} has no submaps')
        partial = folder.with_name(folder.name + f'.partial-{os.getpid()}')
        shutil.rmtree(partial, ignore_errors=True)
        partial.mkdir(parents=True)
        grid = config.bev.grid_cells
        slices = np.lib.format.open_memmap(
            partial / 'slices.npy',
            mode='w+',
            dtype=np.uint8,
            shape=(count, config.bev.num_slices + 1, grid, grid),
        )
        keys = [np.zeros(0, np.int64)] * count
        valid = np.zeros(count, bool)
        with tqdm(total=count, desc=f'cache {label}', disable=not progress, unit='submap') as bar:
            for index, stacked, voxel, ok in _run_tasks(
                _process_submap, tasks, config, voxel_size, workers, bar
            ):
                slices[index], keys[index], valid[index] = stacked, voxel, ok
    finally:
        _WORKER.pop('sequence', None)
    slices.flush()
    del slices
    _save_voxels(_voxel_file(partial, voxel_size), keys)
    np.savez(
        partial / 'meta.npz',
        stamps_ns=np.asarray(sequence.stamps_ns, np.int64),
        poses=poses,
        valid=valid,
    )
    (partial / 'info.json').write_text(
        json.dumps(
            {
                'env': sequence.env,
                'name': sequence.name,
                'count': count,
                'key': key,
                'valid': int(valid.sum()),
            },
            indent=1,
        )
    )
    if folder.exists():  # another process finished first
        shutil.rmtree(partial, ignore_errors=True)
    else:
        os.replace(partial, folder)
    return _open_cached(folder, sequence.env, sequence.name, voxel_size)


def load_cached_dataset(
    roots: str | os.PathLike | list[str | os.PathLike],
    config: ForestLPRConfig,
    cache_dir: str | os.PathLike,
    *,
    voxel_size: float,
    sequences: list[str] | None = None,
    workers: int = 1,
    progress: bool = True,
) -> list[CachedSequence]:
    """All sequences under ``roots`` (Wild-Places layout), cached; ``sequences`` filters by
    name or ``env/name``.

    With several roots the environments are told apart by their root too (``<root>:<env>``):
    two simulated worlds both called ``venman`` are different places, and positives and
    inter-sequence pairs must never mix them.
    """
    from forestlpr_ros.io.dataset import find_sequences, load_sequence

    roots = [roots] if isinstance(roots, (str, os.PathLike)) else list(roots)
    out = []
    for root in roots:
        for info in find_sequences(root):
            sequence = load_sequence(info)
            if (
                sequences
                and sequence.name not in sequences
                and (f'{sequence.env}/{sequence.name}' not in sequences)
            ):
                continue
            cached = cache_sequence(
                sequence,
                config,
                cache_dir,
                voxel_size=voxel_size,
                workers=workers,
                progress=progress,
            )
            if len(roots) > 1:
                cached.env = f'{Path(root).name}:{cached.env}'
            out.append(cached)
    if not out:
        raise BadDataset(
            f'no sequences found under {[str(r) for r in roots]!r} (filter {sequences!r})'
        )
    return out


# ---------------------------------------------------------------------------------------------
# samples, positives and negatives


class TrainingSet:
    """All valid submaps of the training sequences as one indexed set of samples.

    ``positions`` (N, 3) world metres, ``env_ids`` (N,), ``seq_ids`` (N,), ``stamps_s`` (N,),
    ``positives[i]`` (P_i,) int64 sample indices with voxel IoU > ``positive_iou``,
    ``queries`` (Q,) the samples that have at least one positive.
    """

    def __init__(self, sequences: list[CachedSequence], config: TrainingConfig) -> None:
        from scipy.spatial import cKDTree

        self.sequences = sequences
        self.config = config
        rows = [(s, i) for s, seq in enumerate(sequences) for i in np.flatnonzero(seq.valid)]
        if not rows:
            raise BadDataset('no valid training submaps')
        self.seq_ids = np.array([s for s, _ in rows], np.int64)
        self.local_ids = np.array([i for _, i in rows], np.int64)
        self.positions = np.stack([sequences[s].poses[i][:3, 3] for s, i in rows])
        self.stamps_s = np.array([sequences[s].stamps_ns[i] * 1e-9 for s, i in rows])
        envs = sorted({seq.env for seq in sequences})
        self.env_names = envs
        self.env_ids = np.array([envs.index(sequences[s].env) for s, _ in rows], np.int64)
        self.num_slices = int(sequences[0].slices.shape[1] - 1)
        self.positives: list[np.ndarray] = [np.zeros(0, np.int64)] * len(rows)
        ious: list[float] = []
        gaps: list[float] = []
        for env in range(len(envs)):
            members = np.flatnonzero(self.env_ids == env)
            tree = cKDTree(self.positions[members, :2])
            near = tree.query_ball_point(
                self.positions[members, :2], config.positive_search_radius
            )
            for a, neighbours in zip(members, near):
                keys_a = self._keys(a)
                far, close = [], []
                for b in members[np.asarray(neighbours, np.int64)]:
                    if b == a:
                        continue
                    iou = voxel_iou(keys_a, self._keys(b))
                    gaps.append(np.linalg.norm(self.positions[a, :2] - self.positions[b, :2]))
                    ious.append(iou)
                    if iou <= config.positive_iou:
                        continue
                    same_time = self.seq_ids[a] == self.seq_ids[b] and (
                        abs(self.stamps_s[a] - self.stamps_s[b]) < config.positive_exclude_s
                    )
                    (close if same_time else far).append(b)
                # Prefer revisits (another pass, another season); the temporal neighbours
                # are near-copies and teach little, so they are the fallback only.
                chosen = far if far else close
                self.positives[a] = np.array(sorted(chosen), np.int64)
        self.queries = np.array([i for i, p in enumerate(self.positives) if p.size], np.int64)
        self.neighbour_ious = np.array(ious, np.float64)
        self.neighbour_distances = np.array(gaps, np.float64)
        if self.queries.size == 0:
            raise BadDataset(
                f'no training query has a positive with voxel IoU > {config.positive_iou!r} '
                f'(voxel size {config.voxel_size!r} m); lower training.positive_iou or raise '
                'training.voxel_size'
            )
        logger.info(
            'training set: %d samples, %d queries with positives, %d environments',
            len(rows),
            self.queries.size,
            len(envs),
        )

    def __len__(self) -> int:
        return int(self.seq_ids.size)

    def _keys(self, sample: int) -> np.ndarray:
        return self.sequences[self.seq_ids[sample]].keys(self.local_ids[sample])

    def negative_mask(self, sample: int) -> np.ndarray:
        """(N,) bool: samples that are negatives of ``sample``."""
        other_env = self.env_ids != self.env_ids[sample]
        distance = np.linalg.norm(self.positions[:, :2] - self.positions[sample, :2], axis=1)
        return other_env | (distance > self.config.negative_distance)

    def apart_mask(self, sample: int) -> np.ndarray:
        """(N,) bool: samples that may share a pair-loss batch with ``sample`` as another
        place: its negatives and, with ``neighbour_distance`` on, its neighbours."""
        if not self.config.neighbour_distance:
            return self.negative_mask(sample)
        return self.negative_mask(sample) | self.neighbour_mask(sample)

    def neighbour_mask(self, sample: int) -> np.ndarray:
        """(N,) bool: samples of ``sample``'s environment more than ``neighbour_distance``
        and at most ``negative_distance`` away (none when ``neighbour_distance`` is 0)."""
        if not self.config.neighbour_distance:
            return np.zeros(len(self), bool)
        same_env = self.env_ids == self.env_ids[sample]
        distance = np.linalg.norm(self.positions[:, :2] - self.positions[sample, :2], axis=1)
        return (
            same_env
            & (distance > self.config.neighbour_distance)
            & (distance <= self.config.negative_distance)
        )

    def slices(self, sample: int, channels: slice) -> np.ndarray:
        """Cached BEV images of ``sample`` as stored: (C, G, G) uint8 or float16."""
        return self.sequences[self.seq_ids[sample]].slices[self.local_ids[sample], channels]

    def images(self, samples: np.ndarray, channels: slice) -> np.ndarray:
        """BEV images of ``samples`` (M,): (M, C, G, G) float32 in [0, 1]."""
        return decode_bev(np.stack([self.slices(int(i), channels) for i in samples]))

    def is_positive(self, a: int, b: int) -> bool:
        """Whether ``b`` is one of ``a``'s positives or ``a`` one of ``b``'s."""
        return bool(np.isin(b, self.positives[a]).item() or np.isin(a, self.positives[b]).item())

    def summary(self) -> dict[str, Any]:
        """Counts, and how voxel IoU falls with distance (to judge the positive threshold)."""
        counts = np.array([p.size for p in self.positives])
        by_distance = {}
        edges = (0.0, 1.0, 2.0, 3.0, 5.0, self.config.positive_search_radius)
        for low, high in zip(edges[:-1], edges[1:]):
            inside = (self.neighbour_distances >= low) & (self.neighbour_distances < high)
            if np.any(inside):
                ious = self.neighbour_ious[inside]
                by_distance[f'{low:g}-{high:g} m'] = {
                    'pairs': int(inside.sum()),
                    'median_iou': round(float(np.median(ious)), 3),
                    'positive_fraction': round(float(np.mean(ious > self.config.positive_iou)), 3),
                }
        return {
            'samples': len(self),
            'queries': int(self.queries.size),
            'environments': self.env_names,
            'sequences': [s.label for s in self.sequences],
            'mean_positives_per_query': float(counts[counts > 0].mean()),
            'iou_by_distance': by_distance,
        }


def stage_channels(stage: int, num_slices: int) -> slice:
    """Which cached channels a stage's model reads: the band (stage 1) or the slices."""
    return slice(num_slices, num_slices + 1) if stage == 1 else slice(0, num_slices)


def rotate_images(images: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Rotate BEV images about their centre (the sensor) by ``angles`` radians.

    images (M, C, G, G) float32, angles (M,) -> (M, C, G, G); bilinear, zeros outside. A
    rotation of the image is a rotation of the submap about z, since the grid is centred on
    the sensor; the 60 m disc the preprocessing keeps fits inside the square at every angle.
    """
    return transform_images(images, angles)


@dataclass
class StepPlan:
    """What one optimiser step trains on.

    ``indices`` (R, W) int64 samples: a triplet per row (query, positive, negatives) or, with
    ``places``, a place per row (its query, then ``W - 1`` of its positives); ``angles``
    (R, W) the z-rotations; ``seeds`` (R, W) the seed of each image's other augmentations.
    """

    indices: np.ndarray
    angles: np.ndarray
    seeds: np.ndarray
    places: bool = False

    def rows(self, part: slice) -> StepPlan:
        """The plan of some rows (a rank's share of a distributed step)."""
        return StepPlan(self.indices[part], self.angles[part], self.seeds[part], self.places)


def pair_labels(data: TrainingSet, indices: np.ndarray) -> np.ndarray:
    """(M, M) int8 labels of the flattened P x K ``indices``: 1 positive pair (same place:
    the place's query and a positive, or two samples positive to each other), -1 negative
    pair (``data.negative_mask``), -2 neighbours (``data.neighbour_mask``, another place not
    far enough to be a negative), 0 neither (the diagonal, a neighbour below the overlap
    rule)."""
    places, views = indices.shape
    flat = indices.reshape(-1)
    group = np.repeat(np.arange(places), views)
    labels = np.zeros((flat.size, flat.size), np.int8)
    for i, sample in enumerate(flat):
        labels[i, data.negative_mask(int(sample))[flat]] = -1
        labels[i, data.neighbour_mask(int(sample))[flat] & (group != group[i])] = NEIGHBOUR
        for j in np.flatnonzero(group == group[i]):
            if j == i:
                continue
            anchor_pair = i % views == 0 or j % views == 0
            if anchor_pair or flat[i] == flat[j] or data.is_positive(int(flat[i]), int(flat[j])):
                labels[i, j] = 1
    return labels


class StepBatches(torch.utils.data.Dataset):
    """Step plans -> image tensors, so that loading runs in DataLoader worker processes.

    Item ``n`` is ``(images (R * W, C, G, G) float32 in [0, 1], labels)``, the plan's
    images augmented; ``labels`` is :func:`pair_labels` (M, M) for a plan of places and an
    empty tensor for triplets.
    """

    def __init__(
        self,
        data: TrainingSet,
        plans: list[StepPlan],
        channels: slice,
        config: TrainingConfig,
        cell_m: float,
    ) -> None:
        self.data = data
        self.plans = plans
        self.channels = channels
        self.config = config
        self.cell_m = cell_m

    def __len__(self) -> int:
        return len(self.plans)

    def __getitem__(self, item: int) -> tuple[torch.Tensor, torch.Tensor]:
        from forestlpr_ros.training.augment import augment_batch

        plan = self.plans[item]
        images = self.data.images(plan.indices.reshape(-1), self.channels)
        tensor = augment_batch(
            images, plan.angles.reshape(-1), plan.seeds.reshape(-1), self.config, self.cell_m
        )
        if plan.places:
            labels = torch.from_numpy(pair_labels(self.data, plan.indices))
        else:
            labels = torch.zeros(0, dtype=torch.int8)
        return tensor, labels
