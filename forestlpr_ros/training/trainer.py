"""The two-stage ForestLPR training loop (paper Sec. 3.5): resumable, validated, DDP-ready.

Stage 1 trains the extraction block on the single BEV of the whole 1-6 m band (the ``single``
variant: ``P`` instead of ``P^w``); stage 2 builds the configured multi-BEV model, copies the
stage-1 weights into it (everything but the interaction's ``W_a``) and trains it end to end.
Both use the loss of ``training.loss`` (the paper's cosine triplet loss, or a loss over every
pair of P places x K views) with hard negatives from refreshed descriptors, random
z-rotations and the configured BEV-space augmentations.

Files in ``out_dir``:

- ``train_state.pt``: model, optimiser, step, mining descriptors, history; written every
  ``checkpoint_every`` steps (atomically) so ``resume=True`` loses at most that many steps.
  A resumed run computes exactly what the uninterrupted run would have (plans depend only on
  the seed, the step and the stored descriptors).
- ``stage1.pt``: the stage-1 model as a regular checkpoint (a ``single`` variant model).
- ``best.pt``: the final stage's checkpoint with the best validation score (mean of intra
  R@1 and inter R@1 on the validation sequences); ``last.pt``: the final weights.
- ``train_config.json``: training and pipeline configuration, data summary;
  ``metrics.json``: per-epoch history (loss, validation, ``wall_s`` since the run began,
  summed over resumed invocations: the learning curve) and the best validation metrics.

Under ``torchrun`` (``WORLD_SIZE`` > 1) every rank takes its share of each step's triplets
and DistributedDataParallel averages the gradients (NCCL on GPUs, gloo on CPUs); rank 0
alone validates and writes files.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import math
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from forestlpr_ros.config import ForestLPRConfig, config_hash, to_dict
from forestlpr_ros.errors import BadCheckpoint, BadConfig
from forestlpr_ros.io.atomic import atomic_write_bytes, atomic_write_text
from forestlpr_ros.training.config import TrainingConfig
from forestlpr_ros.training.data import (
    CachedSequence,
    StepBatches,
    StepPlan,
    TrainingSet,
    decode_bev,
    single_variant_config,
    stage_channels,
)
from forestlpr_ros.training.loss import (
    info_nce_loss,
    multi_similarity_loss,
    neighbour_ranking_loss,
    triplet_loss,
    turn_consistency_loss,
    without_neighbours,
)
from forestlpr_ros.training.mining import (
    autocast,
    bf16_available,
    describe_samples,
    plan_step,
    refresh_descriptors,
)

logger = logging.getLogger(__name__)

STATE_FORMAT = 1


@dataclass
class Distributed:
    """This process's place in a (possibly one-process) run."""

    rank: int = 0
    world_size: int = 1
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device('cpu'))

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_environment(cls) -> Distributed:
        """Set up torch.distributed when launched by ``torchrun`` (WORLD_SIZE > 1)."""
        world_size = int(os.environ.get('WORLD_SIZE', '1'))
        if world_size <= 1:
            device = torch.device('cuda' if torch.cuda.is_available() else 'cpu')
            return cls(0, 1, device)
        import torch.distributed as dist

        local_rank = int(os.environ.get('LOCAL_RANK', '0'))
        if torch.cuda.is_available():
            torch.cuda.set_device(local_rank)
            device = torch.device('cuda', local_rank)
            backend = 'nccl'
        else:
            device = torch.device('cpu')
            backend = 'gloo'
        if not dist.is_initialized():
            dist.init_process_group(backend)
        return cls(dist.get_rank(), dist.get_world_size(), device)


def head_as_parameters(model: torch.nn.Module) -> list[str]:
    """The spectrum head's buffers of ``model`` made parameters under the same names (the
    state dict, and so every checkpoint, stays as it was): a network trained under a fixed
    head moves away from what the head was fitted to. Returns the names made parameters."""
    from forestlpr_ros.model.network import HEAD_TENSORS

    made = []
    for name in HEAD_TENSORS:
        if name in model._buffers:
            tensor = model._buffers.pop(name)
            model.register_parameter(name, torch.nn.Parameter(tensor.detach().clone()))
            made.append(name)
    return made


def _state_dict_bytes(payload: dict[str, Any]) -> bytes:
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    return buffer.getvalue()


def transfer_weights(
    source: torch.nn.Module | dict[str, torch.Tensor], target: torch.nn.Module
) -> list[str]:
    """Copy every parameter of ``source`` (a model or its state dict) whose name exists in
    ``target``.

    The input layer of the ``concat`` variant reads S channels instead of one; its stage-1
    kernel is spread evenly over the S channels. Returns the target keys left as they were.
    """
    source_state = source if isinstance(source, dict) else source.state_dict()
    target_state = target.state_dict()
    left = []
    for key, value in target_state.items():
        if key not in source_state:
            left.append(key)
            continue
        incoming = source_state[key]
        if incoming.shape != value.shape:
            if key == 'input_layer.weight' and incoming.shape[1] == 1:
                incoming = incoming.repeat(1, value.shape[1], 1, 1) / value.shape[1]
            else:
                left.append(key)
                continue
        target_state[key] = incoming.clone()
    target.load_state_dict(target_state)
    return left


def rebuilt(
    source: torch.nn.Module, model_config, num_slices: int, *, complete: bool = False
) -> torch.nn.Module:
    """``source``'s weights in a new network built with other model settings (phases,
    whitening, canonical turn, heading shifts); ``complete`` refuses a target with weights
    left unset."""
    from forestlpr_ros.model.network import build_model

    model = build_model(model_config, num_slices, seed=0)
    left = transfer_weights(source, model)
    if complete and left:
        raise BadCheckpoint(f'weights left unset: {left!r}')
    return model


class Trainer:
    """Runs both stages on ``train_set``, validates on ``val_sequences``, writes ``out_dir``."""

    def __init__(
        self,
        config: ForestLPRConfig,
        training: TrainingConfig,
        train_set: TrainingSet,
        val_sequences: list[CachedSequence],
        out_dir: str | os.PathLike,
        *,
        init_from: str | os.PathLike | None = None,
        progress: bool = True,
        distributed: Distributed | None = None,
        run_info: dict[str, Any] | None = None,
    ) -> None:
        if config.bev.num_slices != train_set.num_slices:
            raise BadConfig(
                f'bev.num_slices={config.bev.num_slices!r} but the cached training data has '
                f'{train_set.num_slices!r} slices'
            )
        self.config = config
        self.training = training
        self.data = train_set
        self.val_sequences = val_sequences
        self.out_dir = Path(out_dir)
        self.init_from = Path(init_from) if init_from else None
        self.progress = progress
        self.dist = distributed or Distributed()
        self.run_info = run_info or {}
        self.history: list[dict[str, Any]] = []
        self.best_score = -math.inf
        self.best_metrics: dict[str, Any] | None = None
        self._stop_requested = False
        self.bf16 = training.bf16 and bf16_available(self.dist.device)

    # -- stages ----------------------------------------------------------------------------

    def stage_config(self, stage: int) -> ForestLPRConfig:
        """Pipeline configuration of a stage's model (stage 1: the ``single`` variant)."""
        if stage == 1 or self.config.model.variant == 'single':
            return single_variant_config(self.config)
        return self.config

    def final_stage(self) -> int:
        return 2 if self.training.stage2_steps > 0 else 1

    def stage_bounds(self, stage: int) -> tuple[int, int]:
        if stage == 1:
            return 0, self.training.stage1_steps
        return self.training.stage1_steps, self.training.total_steps

    def channels(self, stage: int) -> slice:
        band = self.stage_config(stage).bev.num_slices == 1
        return stage_channels(1 if band else 2, self.data.num_slices)

    def build_model(self, stage: int) -> torch.nn.Module:
        from forestlpr_ros.model.network import build_model

        config = self.stage_config(stage)
        model = build_model(config.model, config.bev.num_slices, seed=self.training.seed)
        if self.training.train_head:
            head_as_parameters(model)
        return model

    def learning_rate(self, step: int) -> float:
        stage = self.training.stage_of(step)
        start, end = self.stage_bounds(stage)
        base = self.training.lr_stage1 if stage == 1 else self.training.lr_stage2
        i, n = step - start, max(end - start, 1)
        warmup = min(1.0, (i + 1) / max(self.training.warmup_steps, 1))
        return base * warmup * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * i / n)))

    def _optimizer(self, model: torch.nn.Module) -> torch.optim.Optimizer:
        from forestlpr_ros.model.network import HEAD_TENSORS

        decay, no_decay = [], []
        for name, parameter in model.named_parameters():
            if parameter.ndim <= 1 or name.endswith(
                ('pos_embed', 'cls_token', 'dist_token', *HEAD_TENSORS)
            ):
                no_decay.append(parameter)
            else:
                decay.append(parameter)
        return torch.optim.AdamW(
            [
                {'params': decay, 'weight_decay': self.training.weight_decay},
                {'params': no_decay, 'weight_decay': 0.0},
            ],
            lr=self.learning_rate(0),
        )

    def _initial_model(self, stage: int, previous: torch.nn.Module | None) -> torch.nn.Module:
        model = self.build_model(stage)
        if previous is not None:
            left = transfer_weights(previous, model)
            logger.info('stage %d initialised from stage 1; new parameters: %s', stage, left)
        elif self.init_from is not None:
            self._init_from_file(model, stage)
        return model.to(self.dist.device)

    def _init_from_file(self, model: torch.nn.Module, stage: int) -> None:
        """``--init-from``: a ForestLPR checkpoint (e.g. another run's ``stage1.pt``: every
        tensor whose name and shape fit is copied), another run's ``train_state.pt`` (its
        model at the step it was saved: a run continued on other worlds) or a timm DeiT file
        (backbone only)."""
        from forestlpr_ros.model import checkpoint as checkpoint_module

        try:
            payload = torch.load(self.init_from, map_location='cpu', weights_only=True)
        except Exception as err:  # torch raises several kinds for a torn file
            raise BadCheckpoint(f'cannot read --init-from {str(self.init_from)!r}: {err}') from err
        if isinstance(payload, dict) and payload.get('format') == checkpoint_module.FORMAT:
            source = checkpoint_module.load_checkpoint(self.init_from).model
            left = transfer_weights(source, model)
            logger.info(
                'stage %d initialised from %s; new parameters: %s', stage, self.init_from, left
            )
            return
        if isinstance(payload, dict) and isinstance(payload.get('model'), dict):
            if payload.get('format') != STATE_FORMAT:
                raise BadCheckpoint(
                    f'--init-from {str(self.init_from)!r}: not a training state of this '
                    f'version (format {payload.get("format")!r}, expected {STATE_FORMAT!r})'
                )
            left = transfer_weights(payload['model'], model)
            logger.info(
                'stage %d initialised from the training state %s (step %s); new parameters: %s',
                stage,
                self.init_from,
                payload.get('step'),
                left,
            )
            return
        from forestlpr_ros.model.timm_init import init_from_timm

        report = init_from_timm(model, self.init_from)
        logger.info('stage %d initialised from %s: %s', stage, self.init_from, report.summary())

    # -- files -----------------------------------------------------------------------------

    @property
    def state_path(self) -> Path:
        return self.out_dir / 'train_state.pt'

    def _identity(self) -> str:
        """What a saved state must match to be resumed: the descriptor-relevant sections and
        every training field except those that do not change the result so far. The step
        counts are not part of it: a campaign lengthens a run by resuming it with more steps
        (the learning-rate schedule of the remaining steps follows the new length)."""
        training = {
            k: v
            for k, v in dataclasses.asdict(self.training).items()
            if k
            not in ('num_workers', 'threads', 'checkpoint_every', 'stage1_steps', 'stage2_steps')
        }
        payload = json.dumps(training, sort_keys=True).encode()
        return (
            config_hash(self.config.preprocess, self.config.bev, self.config.model)
            + (hashlib.sha256(payload).hexdigest()[:16])
        )

    def _save_state(
        self,
        step: int,
        stage: int,
        model: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        descriptors: np.ndarray | None,
    ) -> None:
        if not self.dist.is_main:
            return
        payload = {
            'format': STATE_FORMAT,
            'identity': self._identity(),
            'step': step,
            'stage': stage,
            'model': _unwrap(model).state_dict(),
            'optimizer': optimizer.state_dict(),
            'descriptors': None if descriptors is None else torch.from_numpy(descriptors),
            'best_score': self.best_score,
            'history': json.dumps(self.history),
            'best_metrics': json.dumps(self.best_metrics),
        }
        atomic_write_bytes(self.state_path, _state_dict_bytes(payload))

    def _load_state(self) -> dict[str, Any]:
        try:
            state = torch.load(self.state_path, map_location='cpu', weights_only=True)
        except FileNotFoundError as err:
            raise BadCheckpoint(
                f'no training state to resume at {str(self.state_path)!r}'
            ) from err
        except Exception as err:  # torch raises several kinds for a torn file
            raise BadCheckpoint(
                f'training state {str(self.state_path)!r} is unreadable: {err}'
            ) from err
        if state.get('format') != STATE_FORMAT or state.get('identity') != self._identity():
            raise BadCheckpoint(
                f'training state {str(self.state_path)!r} belongs to another configuration '
                f'(identity {state.get("identity")!r}, this run {self._identity()!r})'
            )
        return state

    def _save_model(
        self,
        path: Path,
        model: torch.nn.Module,
        stage: int,
        step: int,
        extra: dict[str, Any] | None = None,
    ) -> None:
        if not self.dist.is_main:
            return
        from forestlpr_ros.model.checkpoint import save_checkpoint

        metadata = {
            'trained_steps': step,
            'stage': stage,
            'training': dataclasses.asdict(self.training),
            'data': self.data.summary(),
            **self.run_info,
            **(extra or {}),
        }
        save_checkpoint(path, _unwrap(model), self.stage_config(stage), metadata)

    def _write_reports(self) -> None:
        if not self.dist.is_main:
            return
        atomic_write_text(
            self.out_dir / 'train_config.json',
            json.dumps(
                {
                    'training': dataclasses.asdict(self.training),
                    'pipeline': to_dict(self.config),
                    'data': self.data.summary(),
                    'validation': [s.label for s in self.val_sequences],
                    **self.run_info,
                },
                indent=1,
            ),
        )
        atomic_write_text(
            self.out_dir / 'metrics.json',
            json.dumps({'best': self.best_metrics, 'history': self.history}, indent=1),
        )

    # -- validation ------------------------------------------------------------------------

    def validate(self, model: torch.nn.Module, stage: int) -> dict[str, Any]:
        """Intra R@1 per validation sequence and inter R@1 per environment; ``score`` is the
        mean of the two means (whichever exist)."""
        return validation_metrics(
            _unwrap(model),
            self.val_sequences,
            self.channels(stage),
            time_window_s=self.training.val_time_window_s,
            threshold_m=self.training.val_threshold_m,
            bf16=self.bf16,
        )

    # -- the loop --------------------------------------------------------------------------

    def request_stop(self, *_: Any) -> None:
        """Finish the current step, save the state and return (SIGTERM / SIGINT handler)."""
        self._stop_requested = True

    def run(self, *, resume: bool = False, stop_after: int | None = None) -> dict[str, Any]:
        """Train to the end (or ``stop_after`` steps of this call); returns a summary."""
        if self.training.threads > 0:
            torch.set_num_threads(self.training.threads)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        handlers = {}
        if self.dist.is_main and _in_main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                handlers[sig] = signal.signal(sig, self.request_stop)
        try:
            return self._run(resume, stop_after)
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)

    def _run(self, resume: bool, stop_after: int | None) -> dict[str, Any]:
        from tqdm import tqdm

        cfg = self.training
        step = 0
        descriptors: np.ndarray | None = None
        state = None
        if resume and self.state_path.exists():
            state = self._load_state()
            step = int(state['step'])
            self.history = json.loads(state['history'])
            self.best_score = float(state['best_score'])
            self.best_metrics = json.loads(state['best_metrics'])
            if state['descriptors'] is not None:
                descriptors = state['descriptors'].numpy()
                if descriptors.shape[0] != len(self.data):
                    # more worlds since the state was saved: mine afresh at the next refresh
                    logger.info(
                        'training set has %d samples, the saved mining descriptors %d: '
                        'negatives are random until the next refresh',
                        len(self.data),
                        descriptors.shape[0],
                    )
                    descriptors = None
            logger.info('resuming at step %d of %d', step, cfg.total_steps)
        elif resume:
            logger.info('nothing to resume in %s; starting afresh', self.out_dir)
        self._write_reports()
        started = time.monotonic()
        # wall seconds of the earlier invocations of a resumed run (the learning curve's x)
        self._wall_before = max((e.get('wall_s', 0.0) for e in self.history), default=0.0)
        self._started = started
        steps_this_run = 0
        model: torch.nn.Module | None = None
        optimizer: torch.optim.Optimizer | None = None
        model_stage = 0
        if step >= cfg.total_steps:
            return self._summary(step, started)
        if state is not None:
            model_stage = int(state['stage'])
            if model_stage > cfg.stage_of(step):
                raise BadCheckpoint(
                    f'training state {str(self.state_path)!r} is in stage 2 at step {step}, '
                    f'but stage1_steps={cfg.stage1_steps} puts that step in stage 1'
                )
            model = self.build_model(model_stage).to(self.dist.device)
            model.load_state_dict(state['model'])
            optimizer = self._optimizer(model)
            optimizer.load_state_dict(state['optimizer'])
        train_model = self._wrap(model) if model is not None else None
        bar = tqdm(
            total=cfg.total_steps,
            initial=step,
            desc='train',
            unit='step',
            disable=not (self.progress and self.dist.is_main),
            dynamic_ncols=True,
            mininterval=1.0 if sys.stderr.isatty() else 30.0,
            file=sys.stderr,
        )
        try:
            while step < cfg.total_steps:
                stage = cfg.stage_of(step)
                start, end = self.stage_bounds(stage)
                if model_stage != stage:
                    previous = model if model_stage == 1 else None
                    model = self._initial_model(stage, previous)
                    optimizer = self._optimizer(model)
                    model_stage = stage
                    train_model = self._wrap(model)
                    descriptors = None
                    if stage == self.final_stage():
                        self.best_score, self.best_metrics = -math.inf, None
                channels = self.channels(stage)
                # The window of steps that share one set of mining descriptors.
                offset = step - start
                refresh = cfg.mining_refresh_steps
                if refresh > 0 and offset % refresh == 0 and (offset > 0 or stage == 2):
                    descriptors = refresh_descriptors(_unwrap(model), self.data, cfg, stage, step)
                window_end = end
                if refresh > 0:
                    window_end = min(end, start + (offset // refresh + 1) * refresh)
                if stop_after is not None:
                    window_end = min(window_end, step + stop_after - steps_this_run)
                plans = [
                    plan_step(self.data, cfg, stage, s, descriptors)
                    for s in range(step, window_end)
                ]
                loader = self._loader(plans, channels)
                for images, labels in loader:
                    loss, stats = self._train_step(train_model, optimizer, images, labels, step)
                    step += 1
                    steps_this_run += 1
                    bar.update()
                    bar.set_postfix(
                        stage=stage, loss=f'{loss:.4f}', active=f'{stats["active"]:.2f}'
                    )
                    self._record(step, stage, loss, stats)
                    epoch_end = (step - start) % cfg.steps_per_epoch == 0 or step == end
                    if epoch_end:
                        self._end_epoch(model, stage, step)
                    if step == cfg.stage1_steps and stage == 1:
                        self._save_model(self.out_dir / 'stage1.pt', model, 1, step)
                    stopping = self._stop_requested or (
                        stop_after is not None and steps_this_run >= stop_after
                    )
                    if step % cfg.checkpoint_every == 0 or step == end or epoch_end or stopping:
                        self._save_state(step, stage, model, optimizer, descriptors)
                    if stopping:
                        self._write_reports()
                        logger.info('stopped at step %d; resume with --resume', step)
                        return self._summary(step, started, stopped=True)
        finally:
            bar.close()
        self._save_model(
            self.out_dir / 'last.pt',
            model,
            self.final_stage(),
            step,
            {'validation': self.history[-1].get('val') if self.history else None},
        )
        if self.best_metrics is None or not (self.out_dir / 'best.pt').exists():
            self._save_model(self.out_dir / 'best.pt', model, self.final_stage(), step)
        self._save_state(step, model_stage, model, optimizer, descriptors)
        self._write_reports()
        return self._summary(step, started)

    def _wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        if self.dist.world_size <= 1:
            return model
        from torch.nn.parallel import DistributedDataParallel

        device_ids = [self.dist.device.index] if self.dist.device.type == 'cuda' else None
        return DistributedDataParallel(model, device_ids=device_ids)

    def _loader(self, plans: list[StepPlan], channels: slice):
        if self.dist.world_size > 1:
            share = slice(self.dist.rank, None, self.dist.world_size)
            plans = [plan.rows(share) for plan in plans]
        dataset = StepBatches(
            self.data, plans, channels, self.training, self.config.bev.resolution
        )
        workers = self.training.num_workers if len(plans) > 1 else 0
        return torch.utils.data.DataLoader(
            dataset,
            worker_init_fn=_ignore_stop_signals if workers else None,
            batch_size=None,
            shuffle=False,
            num_workers=workers,
            multiprocessing_context='fork' if workers else None,
            prefetch_factor=2 if workers else None,
        )

    def _train_step(
        self,
        model: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        images: torch.Tensor,
        labels: torch.Tensor,
        step: int,
    ) -> tuple[float, dict[str, float]]:
        model.train()
        lr = self.learning_rate(step)
        for group in optimizer.param_groups:
            group['lr'] = lr
        images = images.to(self.dist.device, non_blocking=True)
        with autocast(self.dist.device, self.bf16):
            descriptors = model(images)
        descriptors = torch.nn.functional.normalize(descriptors.float(), dim=-1)
        loss, stats = self._loss(descriptors, labels.to(self.dist.device))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.training.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), self.training.grad_clip)
        optimizer.step()
        stats['lr'] = lr
        return float(loss.detach()), stats

    def _loss(
        self, descriptors: torch.Tensor, labels: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """The configured loss of one step's descriptors (M, D)."""
        cfg = self.training
        if cfg.pair_loss:
            pairs = without_neighbours(labels)
            if cfg.loss == 'multi_similarity':
                loss, stats = multi_similarity_loss(
                    descriptors, pairs, alpha=cfg.ms_alpha, beta=cfg.ms_beta, base=cfg.ms_base
                )
            else:
                loss, stats = info_nce_loss(descriptors, pairs, temperature=cfg.temperature)
            if cfg.neighbour_distance:
                ranked, violated = neighbour_ranking_loss(
                    descriptors, labels, margin=cfg.neighbour_margin
                )
                stats['neighbour_violated'] = violated
                loss = loss + cfg.neighbour_weight * ranked
            if cfg.turn_consistency:
                places = descriptors.reshape(-1, cfg.views_in_batch, descriptors.shape[-1])
                turned = turn_consistency_loss(places)
                stats['turn_cos'] = 1.0 - float(turned.detach())
                loss = loss + cfg.turn_consistency * turned
            return loss, stats
        width = 2 + cfg.negatives
        return triplet_loss(descriptors.reshape(-1, width, descriptors.shape[-1]), cfg.margin)

    def _record(self, step: int, stage: int, loss: float, stats: dict[str, float]) -> None:
        if not self.history or self.history[-1].get('closed', True):
            self.history.append(
                {'stage': stage, 'steps': 0, 'loss_sum': 0.0, 'active_sum': 0.0, 'closed': False}
            )
        entry = self.history[-1]
        entry['steps'] += 1
        entry['loss_sum'] += loss
        entry['active_sum'] += stats['active']
        for name in ('turn_cos', 'neighbour_violated'):
            if name in stats:
                entry[f'{name}_sum'] = entry.get(f'{name}_sum', 0.0) + stats[name]
        entry['step'] = step
        entry['lr'] = stats['lr']
        entry['wall_s'] = round(self._wall_before + time.monotonic() - self._started, 1)

    def _end_epoch(self, model: torch.nn.Module, stage: int, step: int) -> None:
        entry = self.history[-1] if self.history else {'steps': 0}
        if entry.get('closed', True):
            return
        entry['closed'] = True
        entry['loss'] = entry['loss_sum'] / max(entry['steps'], 1)
        entry['active'] = entry['active_sum'] / max(entry['steps'], 1)
        for name in ('turn_cos', 'neighbour_violated'):
            if f'{name}_sum' in entry:
                entry[name] = entry[f'{name}_sum'] / max(entry['steps'], 1)
        entry['epoch'] = sum(1 for e in self.history if e.get('stage') == stage)
        if not self.dist.is_main:
            return
        t0 = time.monotonic()
        val = self.validate(model, stage)
        val['seconds'] = round(time.monotonic() - t0, 1)
        entry['val'] = val
        extras = ''.join(
            f' {label} {entry[name]:.3f}'
            for name, label in (('turn_cos', 'turned cos'), ('neighbour_violated', 'neighbours'))
            if name in entry
        )
        logger.info(
            'stage %d step %d: loss %.4f active %.2f%s val %s',
            stage,
            step,
            entry['loss'],
            entry['active'],
            extras,
            {k: val.get(k) for k in ('score', 'intra_r1', 'intra_f1', 'inter_r1')},
        )
        if (
            stage == self.final_stage()
            and val['score'] is not None
            and (val['score'] > self.best_score)
        ):
            self.best_score = val['score']
            self.best_metrics = {'step': step, 'stage': stage, **val}
            self._save_model(self.out_dir / 'best.pt', model, stage, step, {'validation': val})
        self._write_reports()

    def _summary(self, step: int, started: float, stopped: bool = False) -> dict[str, Any]:
        return {
            'step': step,
            'total_steps': self.training.total_steps,
            'stopped': stopped,
            'seconds': round(time.monotonic() - started, 1),
            'best': self.best_metrics,
            'out_dir': str(self.out_dir),
        }


def _unwrap(model: torch.nn.Module | None) -> torch.nn.Module | None:
    return getattr(model, 'module', model)


def _ignore_stop_signals(_worker: int) -> None:
    """DataLoader workers leave SIGTERM / SIGINT to the main process, which finishes its
    step and saves the state before the loader shuts them down."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


@torch.inference_mode()
def _describe_array(
    model: torch.nn.Module,
    images: np.ndarray,
    channels: slice,
    batch_size: int = 16,
    bf16: bool = False,
    keep_tokens: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Cached images (N, S + 1, G, G) uint8 or float16 (a memory map) -> (N, D) float32
    descriptors of ``channels``, eval mode, a batch at a time; with ``keep_tokens`` also
    the (N, Q, R * S, F) float16 tokens their ring spectra read
    (ForestLPR.forward_with_tokens), as a pair."""
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    try:
        out, tokens = [], []
        for i in range(0, images.shape[0], batch_size):
            batch = torch.from_numpy(decode_bev(images[i : i + batch_size, channels])).to(device)
            with autocast(device, bf16):
                if keep_tokens:
                    descriptors, kept = model.forward_with_tokens(batch)
                    tokens.append(kept.to(torch.float16).cpu().numpy())
                else:
                    descriptors = model(batch)
            descriptors = torch.nn.functional.normalize(descriptors.float(), dim=-1)
            out.append(descriptors.cpu().numpy())
    finally:
        model.train(was_training)
    if keep_tokens:
        return np.concatenate(out, axis=0), np.concatenate(tokens, axis=0)
    return np.concatenate(out, axis=0)


def validation_metrics(
    model: torch.nn.Module,
    sequences: list[CachedSequence],
    channels: slice,
    *,
    time_window_s: float,
    threshold_m: float,
    bf16: bool = False,
) -> dict[str, Any]:
    """The Wild-Places protocol on cached sequences: intra R@1 and max F1 per sequence,
    inter R@1 and MRR per environment (every ordered pair of its sequences, top 25);
    ``score`` (what picks ``best.pt``) is the mean of intra mean R@1, intra mean max F1 and
    inter mean R@1 (whichever exist): the three figures the descriptor is judged on. Until
    session 14 it left out the F1, and a run could climb on recall while its F1 fell."""
    descriptors = [_describe_array(model, s.slices, channels, bf16=bf16) for s in sequences]
    return descriptor_metrics(
        sequences, descriptors, time_window_s=time_window_s, threshold_m=threshold_m
    )


def descriptor_metrics(
    sequences: list[CachedSequence],
    descriptors: list[np.ndarray],
    *,
    time_window_s: float,
    threshold_m: float,
) -> dict[str, Any]:
    """:func:`validation_metrics` of descriptors already computed, (N_i, D) unit rows per
    sequence (the spectrum head's fit scores its heads on fixed features this way)."""
    from forestlpr_ros.evaluation import metrics

    if not sequences:
        return {'score': None}
    intra, inter = {}, {}
    for sequence, desc in zip(sequences, descriptors):
        stamps_s = sequence.stamps_ns * 1e-9
        top1, dist = metrics.intra_top1_from_descriptors(desc, stamps_s, time_window_s)
        result = metrics.evaluate_intra(
            sequence.poses,
            stamps_s,
            top1,
            dist,
            time_window_s=time_window_s,
            threshold_m=threshold_m,
        )
        if np.isfinite(result.r1):
            intra[sequence.label] = {'r1': result.r1, 'f1': result.f1}
    for env in sorted({s.env for s in sequences}):
        members = [i for i, s in enumerate(sequences) if s.env == env]
        pairs = []
        for q in members:
            for d in members:
                if q == d:
                    continue
                ranked, _ = metrics.inter_rankings_from_descriptors(descriptors[q], descriptors[d])
                pairs.append(
                    metrics.evaluate_inter_pair(
                        sequences[q].poses, sequences[d].poses, ranked, threshold_m=threshold_m
                    )
                )
        averaged = metrics.average_pairs(pairs)
        if averaged['r1'] is not None:
            inter[env] = {'r1': averaged['r1'], 'mrr': averaged['mrr']}
    intra_r1 = float(np.mean([v['r1'] for v in intra.values()])) if intra else None
    intra_f1 = float(np.nanmean([v['f1'] for v in intra.values()])) if intra else None
    inter_r1 = float(np.mean([v['r1'] for v in inter.values()])) if inter else None
    parts = [v for v in (intra_r1, intra_f1, inter_r1) if v is not None and np.isfinite(v)]
    return {
        'score': float(np.mean(parts)) if parts else None,
        'intra_r1': intra_r1,
        'intra_f1': intra_f1,
        'inter_r1': inter_r1,
        'intra': intra,
        'inter': inter,
    }


__all__ = [
    'Distributed',
    'Trainer',
    'describe_samples',
    'rebuilt',
    'transfer_weights',
    'validation_metrics',
]
