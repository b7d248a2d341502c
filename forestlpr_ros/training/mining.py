"""Hard-negative mining from periodically refreshed descriptors, and the step plans.

Every ``mining_refresh_steps`` the current model describes the training samples (eval mode,
no augmentation); until the next refresh each query's negatives are drawn from the
``mining_pool`` negatives closest to it in descriptor space. Before the first refresh (or
with refresh 0) negatives are drawn uniformly.

A step's plan depends only on ``(seed, stage, step)`` and the stored descriptors, never on
how the run got there, which is what makes ``--resume`` reproduce an uninterrupted run.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from forestlpr_ros.training.config import TrainingConfig
from forestlpr_ros.training.data import StepPlan, TrainingSet, stage_channels


def bf16_available(device: torch.device) -> bool:
    """Whether bfloat16 autocast is fast on ``device`` (AMX / AVX512-BF16 CPU, bf16 GPU)."""
    if device.type == 'cuda':
        return torch.cuda.is_bf16_supported()
    is_amx = getattr(torch.cpu, '_is_amx_tile_supported', None)
    return (
        bool(is_amx and is_amx())
        or 'bf16' in str(getattr(torch.backends.cpu, 'get_cpu_capability', lambda: '')()).lower()
    )


def autocast(device: torch.device, enabled: bool) -> torch.autocast:
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=enabled)


@torch.inference_mode()
def describe_samples(
    model: torch.nn.Module,
    data: TrainingSet,
    samples: np.ndarray,
    channels: slice,
    batch_size: int = 16,
    bf16: bool = False,
) -> np.ndarray:
    """Descriptors of ``samples`` (M,) with ``model`` in eval mode: (M, D) float32."""
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    out = []
    try:
        for start in range(0, samples.size, batch_size):
            chunk = samples[start : start + batch_size]
            images = data.images(chunk, channels)
            with autocast(device, bf16):
                descriptors = model(torch.from_numpy(images).to(device))
            out.append(torch.nn.functional.normalize(descriptors.float(), dim=-1).cpu().numpy())
    finally:
        model.train(was_training)
    return np.concatenate(out, axis=0) if out else np.zeros((0, 0), np.float32)


def refresh_descriptors(
    model: torch.nn.Module, data: TrainingSet, config: TrainingConfig, stage: int, step: int
) -> np.ndarray:
    """(N, D) float32 descriptors of the training set, NaN rows for samples not described
    (when ``mining_max_samples`` limits the refresh to a deterministic random subset)."""
    samples = np.arange(len(data))
    if 0 < config.mining_max_samples < len(data):
        rng = np.random.default_rng([config.seed, stage, step, 1])
        samples = np.sort(rng.choice(samples, config.mining_max_samples, replace=False))
    channels = stage_channels(stage, data.num_slices)
    device = next(model.parameters()).device
    bf16 = config.bf16 and bf16_available(device)
    described = describe_samples(model, data, samples, channels, bf16=bf16)
    out = np.full((len(data), described.shape[1]), np.nan, np.float32)
    out[samples] = described
    return out


def plan_step(
    data: TrainingSet,
    config: TrainingConfig,
    stage: int,
    step: int,
    descriptors: np.ndarray | None,
) -> StepPlan:
    """The plan of global step ``step``: triplets, or places with a pair loss."""
    if config.pair_loss:
        return plan_places(data, config, stage, step, descriptors)
    return plan_triplets(data, config, stage, step, descriptors)


def _angles_and_seeds(
    rng: np.random.Generator, config: TrainingConfig, shape: tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray]:
    if config.rotation_augmentation:
        angles = rng.uniform(-math.pi, math.pi, shape).astype(np.float32)
    else:
        angles = np.zeros(shape, np.float32)
    seeds = rng.integers(0, 2**62, shape, dtype=np.int64)
    return angles, seeds


def _hardest(
    candidates: np.ndarray, descriptors: np.ndarray | None, anchor: int, pool: int, least: int
) -> np.ndarray | None:
    """The ``pool`` candidates most similar to ``anchor`` in descriptor space, or None where
    there are no descriptors (before the first refresh) or fewer than ``least`` described."""
    if descriptors is None or not np.all(np.isfinite(descriptors[anchor])):
        return None
    described = candidates[np.isfinite(descriptors[candidates, 0])]
    if described.size < least:
        return None
    similarity = descriptors[described] @ descriptors[anchor]
    return described[np.argsort(-similarity, kind='stable')[:pool]]


def plan_triplets(
    data: TrainingSet,
    config: TrainingConfig,
    stage: int,
    step: int,
    descriptors: np.ndarray | None,
) -> StepPlan:
    """The triplets of global step ``step``: indices (B, 2 + k) int64, angles, seeds.

    Row = query, one of its positives (uniform), ``k`` negatives: hard ones (uniform among
    the ``mining_pool`` most similar negatives) when ``descriptors`` (N, D) are given,
    otherwise uniform among all negatives. Angles are the z-rotations, uniform in (-pi, pi).
    """
    rng = np.random.default_rng([config.seed, stage, step])
    k = config.negatives
    batch = config.batch_size_of(stage)
    queries = rng.choice(data.queries, batch, replace=data.queries.size < batch)
    rows = np.zeros((batch, 2 + k), np.int64)
    for r, query in enumerate(queries):
        rows[r, 0] = query
        rows[r, 1] = rng.choice(data.positives[query])
        negatives = np.flatnonzero(data.negative_mask(int(query)))
        hard = _hardest(negatives, descriptors, int(query), config.mining_pool, k)
        pool = negatives if hard is None else hard
        rows[r, 2:] = rng.choice(pool, k, replace=pool.size < k)
    angles, seeds = _angles_and_seeds(rng, config, rows.shape)
    return StepPlan(rows, angles, seeds)


def _batch_world_mask(data: TrainingSet, worlds: int, rng: np.random.Generator) -> np.ndarray:
    """(N,) bool: the samples of ``worlds`` environments drawn among those with queries
    (all samples when ``worlds`` is 0 or covers every such environment)."""
    candidates = np.unique(data.env_ids[data.queries])
    if not worlds or worlds >= candidates.size:
        return np.ones(len(data), bool)
    return np.isin(data.env_ids, rng.choice(candidates, worlds, replace=False))


def plan_places(
    data: TrainingSet,
    config: TrainingConfig,
    stage: int,
    step: int,
    descriptors: np.ndarray | None,
) -> StepPlan:
    """P places x K views for a loss over every pair: indices (P, K), angles, seeds.

    Each row is a place: a query and ``K - 1`` of its positives (uniform, repeated where it
    has fewer). Every place is a negative (or, with ``neighbour_distance``, a neighbour) of
    all places before it, so the batch's places are distinct. Once descriptors exist, every
    second place is drawn among the ``mining_pool`` queries most similar to the previous
    place: the batch then holds hard negative pairs for every anchor's loss, not only random
    ones. With ``batch_worlds`` k the places come from k environments drawn for the step
    (most of the batch's negatives then lie in the same forest; other environments fill in
    once those hold no place apart from the batch's). With
    ``turn_consistency`` a last column repeats each place's query (its own turn and
    augmentation seed).
    """
    rng = np.random.default_rng([config.seed, stage, step, 4])
    places = config.batch_size_of(stage)
    views = config.views_per_place
    rows = np.zeros((places, views), np.int64)
    worlds = _batch_world_mask(data, config.batch_worlds, rng)
    allowed = np.ones(len(data), bool)
    for r in range(places):
        candidates = data.queries[(allowed & worlds)[data.queries]]
        if candidates.size == 0:
            candidates = data.queries[allowed[data.queries]]
        if candidates.size == 0:
            candidates = data.queries
        if r % 2 == 1:
            hard = _hardest(candidates, descriptors, int(rows[r - 1, 0]), config.mining_pool, 1)
            if hard is not None:
                candidates = hard
        anchor = int(rng.choice(candidates))
        positives = data.positives[anchor]
        rows[r, 0] = anchor
        rows[r, 1:] = rng.choice(positives, views - 1, replace=positives.size < views - 1)
        allowed &= data.apart_mask(anchor)
    if config.turn_consistency:
        rows = np.concatenate([rows, rows[:, :1]], axis=1)
    angles, seeds = _angles_and_seeds(rng, config, rows.shape)
    return StepPlan(rows, angles, seeds, places=True)
