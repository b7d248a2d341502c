"""Hyper-parameters of a training run, kept apart from the pipeline's ForestLPRConfig.

The pipeline configuration (preprocess, bev, model) decides what a descriptor *is* and is
stored inside every checkpoint; this section only decides how the weights were found. Both
are written next to the checkpoints as JSON so that a run documents itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from forestlpr_ros.errors import BadConfig

LOSSES = ('triplet', 'multi_similarity', 'infonce')


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise BadConfig(message)


@dataclass
class TrainingConfig:
    """How the weights are trained (paper Sec. 3.5 and the supplement).

    Steps are optimiser steps. With ``loss='triplet'`` (the paper's) a step is
    ``batch_size`` triplets, each one query, one positive and ``negatives`` negatives. With a
    pair loss (``multi_similarity``, ``infonce``) a step is ``batch_size`` places of
    ``views_per_place`` views each (the place's query and ``views_per_place - 1`` of its
    positives), and the loss runs over every pair of the batch. Stage 1 trains the
    extraction block on the single BEV of the whole band (``P`` instead of ``P^w``); stage 2
    the full multi-BEV model end to end, initialised from stage 1. A stage with 0 steps is
    skipped.
    """

    seed: int = 0
    stage1_steps: int = 400
    stage2_steps: int = 200
    batch_size: int = 4
    # stage 2 runs every slice through the backbone (S times the work): 0 = batch_size
    stage2_batch_size: int = 0
    negatives: int = 2
    margin: float = 0.3
    lr_stage1: float = 3e-4
    lr_stage2: float = 1e-4
    weight_decay: float = 0.05
    warmup_steps: int = 20
    grad_clip: float = 1.0
    # positives: voxel IoU of the two clouds in the world frame (paper: o > 0.9)
    positive_iou: float = 0.9
    voxel_size: float = 2.0
    positive_search_radius: float = 8.0
    positive_exclude_s: float = 10.0
    # negatives: further than this from the query (or another environment)
    negative_distance: float = 15.0
    # hard negatives from descriptors refreshed every mining_refresh_steps (0: random only)
    mining_refresh_steps: int = 100
    mining_pool: int = 16
    mining_max_samples: int = 0
    rotation_augmentation: bool = True
    # loss over every pair of P places x K views (batch_size places, views_per_place views)
    loss: Literal['triplet', 'multi_similarity', 'infonce'] = 'triplet'
    views_per_place: int = 2
    temperature: float = 0.07
    ms_alpha: float = 2.0
    ms_beta: float = 50.0
    ms_base: float = 0.5
    # weight of ``1 - cos`` between each place's query and its own BEV turned by another
    # random yaw, one more view per place (0: off). The pair losses leave a turned copy
    # alone once it is nearer than the hardest negative; this term keeps pulling it in.
    turn_consistency: float = 0.0
    # neighbours: two places of one environment between neighbour_distance and
    # negative_distance apart (0: off; such pairs take no part). They share most of a 60 m
    # submap, yet the evaluation counts a match beyond 3 m as false, and most wrong top-1
    # answers lie 8-25 m from the query. With it on, the batch admits places that far from
    # each other (the hard-mined ones then are mostly neighbours) and a ranking term, weight
    # neighbour_weight, asks each anchor's positives to be nearer by neighbour_margin (in
    # cosine) than its neighbours; the pair loss treats neighbours as neither.
    neighbour_distance: float = 0.0
    neighbour_weight: float = 1.0
    neighbour_margin: float = 0.05
    # the places of a pair-loss step drawn from this many environments only (0: any). With
    # places from every world the batch's negatives are almost all other forests, which
    # teaches which forest, not where in it; from one or two worlds (and negative_distance
    # of ~8 m) most negatives are other places of the same forest.
    batch_worlds: int = 0
    # the spectrum head (its projection, bias and token reduction: buffers fitted on the
    # frozen network) trained with the network instead of held as it was fitted
    train_head: bool = False
    # BEV-space augmentation (all off: the shipped recipe). Shifts of up to shift_m metres
    # (the range of positives); a sector of occlusion_deg degrees blanked about the sensor
    # with probability occlusion_probability (a blind sector, people, the robot's body);
    # occupied cells dropped with probability density_dropout, multiplicative noise of std
    # density_noise on the rest; each height slice blended with a neighbour by up to
    # slice_jitter of a slice (a height normalisation a little off).
    shift_m: float = 0.0
    occlusion_probability: float = 0.0
    occlusion_deg: float = 60.0
    density_dropout: float = 0.0
    density_noise: float = 0.0
    slice_jitter: float = 0.0
    # bookkeeping
    checkpoint_every: int = 25
    steps_per_epoch: int = 100
    val_time_window_s: float = 100.0
    val_threshold_m: float = 3.0
    num_workers: int = 1
    threads: int = 0
    # bfloat16 autocast where the hardware has it (AMX / AVX512-BF16 CPUs, Ampere+ GPUs):
    # about 1.5-2x faster training steps on the development CPU; weights stay fp32.
    bf16: bool = True

    def __post_init__(self) -> None:
        _check(self.stage1_steps >= 0 and self.stage2_steps >= 0, 'steps must be >= 0')
        _check(self.stage1_steps + self.stage2_steps > 0, 'at least one stage needs steps')
        _check(self.batch_size >= 1, f'batch_size must be >= 1, got {self.batch_size!r}')
        _check(self.stage2_batch_size >= 0, 'stage2_batch_size must be >= 0')
        _check(self.negatives >= 1, f'negatives must be >= 1, got {self.negatives!r}')
        _check(self.margin >= 0, f'margin must be >= 0, got {self.margin!r}')
        _check(0 < self.positive_iou < 1, f'positive_iou must be in (0, 1): {self.positive_iou!r}')
        _check(self.voxel_size > 0, f'voxel_size must be > 0, got {self.voxel_size!r}')
        _check(
            self.negative_distance > self.positive_search_radius,
            f'negative_distance ({self.negative_distance!r}) must exceed '
            f'positive_search_radius ({self.positive_search_radius!r})',
        )
        _check(self.checkpoint_every >= 1, 'checkpoint_every must be >= 1')
        _check(self.steps_per_epoch >= 1, 'steps_per_epoch must be >= 1')
        _check(self.mining_pool >= self.negatives, 'mining_pool must be >= negatives')
        _check(self.num_workers >= 0, 'num_workers must be >= 0')
        _check(self.loss in LOSSES, f'loss must be one of {LOSSES}, got {self.loss!r}')
        _check(self.views_per_place >= 2, 'views_per_place must be >= 2 (a positive per place)')
        _check(self.temperature > 0, f'temperature must be > 0, got {self.temperature!r}')
        _check(self.ms_alpha > 0 and self.ms_beta > 0, 'ms_alpha and ms_beta must be > 0')
        _check(self.turn_consistency >= 0, 'turn_consistency must be >= 0')
        _check(
            not self.turn_consistency or self.loss != 'triplet',
            'turn_consistency needs a pair loss (multi_similarity or infonce)',
        )
        _check(
            self.neighbour_distance == 0
            or self.positive_search_radius < self.neighbour_distance < self.negative_distance,
            f'neighbour_distance must be 0 (off) or between positive_search_radius '
            f'({self.positive_search_radius!r}) and negative_distance '
            f'({self.negative_distance!r}), got {self.neighbour_distance!r}',
        )
        _check(
            not self.neighbour_distance or self.loss != 'triplet',
            'neighbour_distance needs a pair loss (multi_similarity or infonce)',
        )
        _check(self.neighbour_weight >= 0, 'neighbour_weight must be >= 0')
        _check(self.neighbour_margin >= 0, 'neighbour_margin must be >= 0')
        _check(self.batch_worlds >= 0, f'batch_worlds must be >= 0, got {self.batch_worlds!r}')
        _check(
            not self.batch_worlds or self.loss != 'triplet',
            'batch_worlds needs a pair loss (multi_similarity or infonce)',
        )
        _check(self.shift_m >= 0, f'shift_m must be >= 0, got {self.shift_m!r}')
        for name in ('occlusion_probability', 'density_dropout', 'slice_jitter'):
            value = getattr(self, name)
            _check(0 <= value <= 1, f'{name} must be in [0, 1], got {value!r}')
        _check(0 < self.occlusion_deg <= 360, 'occlusion_deg must be in (0, 360]')
        _check(self.density_noise >= 0, 'density_noise must be >= 0')

    @property
    def pair_loss(self) -> bool:
        """Batches of P places x K views with a loss over every pair (not triplets)."""
        return self.loss != 'triplet'

    @property
    def views_in_batch(self) -> int:
        """Views per place in a pair-loss batch: with ``turn_consistency`` the last one is
        the place's query again, turned by another yaw."""
        return self.views_per_place + (1 if self.turn_consistency else 0)

    @property
    def augments(self) -> bool:
        """Whether any augmentation beyond the z-rotation is on."""
        return bool(
            self.shift_m
            or self.occlusion_probability
            or self.density_dropout
            or self.density_noise
            or self.slice_jitter
        )

    @property
    def total_steps(self) -> int:
        return self.stage1_steps + self.stage2_steps

    def batch_size_of(self, stage: int) -> int:
        return self.stage2_batch_size if stage == 2 and self.stage2_batch_size else self.batch_size

    def stage_of(self, step: int) -> int:
        """1 or 2: the stage that global step ``step`` (0-based) belongs to."""
        return 1 if step < self.stage1_steps else 2
