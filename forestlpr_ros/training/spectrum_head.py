"""Fit a checkpoint's ring-spectrum head: the spectra projected on a few learned axes.

The ring spectra of the tokens (``model.ring_spectrum``) tell apart places of one forest a
few metres apart, where the pooled descriptor sees the same trees, but raw they are 2688
values per submap: five times the pooled descriptor, as slow to search and as large to
store. The network was trained on other worlds as negatives: what it knows is which forest,
not where in it. This fits a linear map of the spectra to ``--dim`` unit values on the
network's frozen features, with every other place of the same world more than
``--negative-m`` away as a negative:

1. the checkpoint describes every submap of the training worlds once (the pooled
   descriptor and the raw spectra, with its heading copies);
2. each step takes ``--batch-size`` submaps of ``--worlds-per-step`` training worlds and
   ``--others`` of the rest; pairs of one world within ``--positive-m`` are positives, of
   other worlds or more than ``--negative-m`` apart negatives; the loss is a supervised
   contrastive one (temperature ``--temperature``) on the whole descriptor, plus
   ``--threshold-weight`` times a loss that puts one learnt similarity between every
   positive pair and every anchor's hardest negative (max F1 sweeps one threshold over all
   queries); the pooled part fixed, the map starting from the spectra's leading principal
   axes;
3. every ``--validate-every`` steps the descriptor is scored on the validation worlds (the
   training's ``score``); the best map is kept.

Only training and validation worlds are read; held-out worlds stay held out. The result is
the same network with ``model.ring_spectrum`` w and ``model.ring_spectrum_dim`` set and the
map in its buffers: a new checkpoint (new descriptor identity), its D the pooled
descriptor's plus ``--dim``.

    python -m forestlpr_ros.training.spectrum_head \\
        --checkpoint forestlpr_ros/weights/forestlpr_cpu.pt \\
        --dataset results/sim_data/train/venman_s101 ... --val-dataset results/sim_data/val211 \\
        --cache-dir results/sim_data/.bev_cache --out results/train/head/spectrum.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from forestlpr_ros.errors import BadDataset
from forestlpr_ros.schema import check_section, require, setting
from forestlpr_ros.training import tool


@dataclasses.dataclass(frozen=True)
class HeadSettings:
    """What :func:`fit_head` trains with (the command's flags, same names)."""

    WHERE: ClassVar[str] = 'spectrum_head'

    dim: int = setting(256, '[1, 16384]', 'learned axes the spectra are projected on')
    weight: float = setting(0.7, '(0, 1)', "the spectra's weight w in the descriptor")
    steps: int = setting(1500, '[0, 1000000]', 'optimiser steps')
    lr: float = setting(3e-4, '(0, 1]', 'AdamW learning rate')
    weight_decay: float = setting(1e-4, '[0, 1]', 'AdamW weight decay')
    temperature: float = setting(0.05, '(0, 10]', "the contrastive loss's temperature")
    threshold_weight: float = setting(
        1.0, '[0, 100]', 'weight of the global-threshold loss (training.loss.threshold_loss)'
    )
    threshold_temperature: float = setting(
        0.05, '(0, 10]', "the global-threshold loss's temperature"
    )
    positive_m: float = setting(3.0, '(0, 100]', 'pairs of one world this near: positives (m)')
    negative_m: float = setting(8.0, '(0, 1000]', 'pairs of one world this far: negatives (m)')
    batch_size: int = setting(192, '[2, 100000]', 'submaps of each chosen world per step')
    worlds_per_step: int = setting(1, '[1, 1000]', 'worlds whose submaps fill a step')
    others: int = setting(64, '[0, 100000]', 'submaps of the other worlds per step')
    validate_every: int = setting(100, '[1, 1000000]', 'steps between validations')
    turned_copies: int = setting(
        0, '[0, 64]', 'copies of every training BEV turned by a random yaw (positives of it)'
    )
    learn_reduce: bool = setting(
        False,
        '',
        "fit the head's own reduction of the tokens too (model.ring_spectrum_reduce); the "
        'features then hold every token: ~0.5 MB per submap of the cpu preset',
    )
    seed: int = setting(0, '[0, 4294967295]', 'random seed (batches, turns)')

    def __post_init__(self) -> None:
        check_section(self)
        require(
            self.negative_m >= self.positive_m,
            f'spectrum_head.negative_m ({self.negative_m!r}) must be at least positive_m '
            f'({self.positive_m!r})',
        )


@dataclasses.dataclass
class Features:
    """Frozen features of cached sequences: the pooled descriptor (N, D) and the raw ring
    spectra (N, K), unit rows, with each submap's world, x-y position and sequence; with
    ``tokens`` (N, Q, R * S, F) float16 the tokens the spectra read
    (ForestLPR.forward_with_tokens)."""

    pooled: np.ndarray
    spectra: np.ndarray
    worlds: np.ndarray
    positions: np.ndarray
    lengths: list[int]
    tokens: np.ndarray | None = None


def describing_config(model_config: Any) -> Any:
    """The model configuration that describes a submap as [pooled, raw spectra] (weight 1/2,
    so that both parts come back unscaled by sqrt(2))."""
    return model_config.without_spectrum_head(ring_spectrum=0.5)


def extract_features(
    model: Any,
    sequences: list[Any],
    channels: slice,
    turns: list[np.ndarray] | None = None,
    *,
    keep_tokens: bool = False,
) -> Features:
    """:class:`Features` of ``sequences`` by ``model`` (built with :func:`describing_config`);
    with ``turns`` (per sequence, (N,) radians) of their BEVs turned by those yaws; with
    ``keep_tokens`` their tokens too."""
    from forestlpr_ros.training.trainer import _describe_array
    from forestlpr_ros.training.whitening import describe_turned

    if keep_tokens and turns is not None:
        raise BadDataset('the tokens are kept for unturned BEVs only')
    pooled_dim = model.config.output_dim
    pooled, spectra, worlds, positions, tokens = [], [], [], [], []
    names = {env: k for k, env in enumerate(sorted({s.env for s in sequences}))}
    for k, sequence in enumerate(sequences):
        if keep_tokens:
            described, kept = _describe_array(model, sequence.slices, channels, keep_tokens=True)
            tokens.append(kept)
        elif turns is None:
            described = _describe_array(model, sequence.slices, channels)
        else:
            described = describe_turned(model, sequence.slices, channels, turns[k])
        described = described * math.sqrt(2.0)
        pooled.append(described[:, :pooled_dim])
        spectra.append(described[:, pooled_dim:])
        worlds.append(np.full(len(sequence), names[sequence.env]))
        positions.append(sequence.poses[:, :2, 3])
    return Features(
        np.concatenate(pooled).astype(np.float32),
        np.concatenate(spectra).astype(np.float32),
        np.concatenate(worlds),
        np.concatenate(positions),
        [len(s) for s in sequences],
        np.concatenate(tokens) if keep_tokens else None,
    )


def concatenated(parts: list[Features]) -> Features:
    """One :class:`Features` of several (a training set and its turned copies)."""
    with_tokens = all(p.tokens is not None for p in parts)
    return Features(
        np.concatenate([p.pooled for p in parts]),
        np.concatenate([p.spectra for p in parts]),
        np.concatenate([p.worlds for p in parts]),
        np.concatenate([p.positions for p in parts]),
        [n for p in parts for n in p.lengths],
        np.concatenate([p.tokens for p in parts]) if with_tokens else None,
    )


def pair_labels(worlds: np.ndarray, positions: np.ndarray, positive_m: float, negative_m: float):
    """(M, M) int labels of a batch: 1 same world within ``positive_m`` (not the diagonal),
    -1 another world or more than ``negative_m`` apart, 0 neither."""
    same = worlds[:, None] == worlds[None, :]
    gaps = np.linalg.norm(positions[:, None] - positions[None, :], axis=-1)
    labels = np.zeros(same.shape, np.int64)
    labels[~same | (gaps > negative_m)] = -1
    labels[same & (gaps <= positive_m)] = 1
    np.fill_diagonal(labels, 0)
    return labels


def combined(pooled: Any, spectra: Any, projection: Any, bias: Any, weight: float) -> Any:
    """The descriptor the network's forward gives with the head (see
    ForestLPR.project_spectrum): pooled times sqrt(1 - w) beside the projected spectra."""
    import torch
    import torch.nn.functional as F

    projected = F.normalize(spectra @ projection.T + bias, dim=-1)
    return torch.cat([pooled * math.sqrt(1.0 - weight), projected * math.sqrt(weight)], dim=-1)


def fit_head(
    train: Features,
    settings: HeadSettings,
    score: Callable[[Any, Any, Any], dict[str, Any]],
    log: Callable[[str], None] = lambda _: None,
    *,
    token_spectra: Callable[[Any, Any], Any] | None = None,
    reduction: tuple[Any, Any] | None = None,
    start: tuple[Any, Any] | None = None,
) -> dict[str, Any]:
    """Train the map on ``train``; ``score(projection, bias, reduction)`` is the validation
    (its ``score`` picks the best map; ``reduction`` None unless learnt). Returns the best
    ``projection`` (dim, K), ``bias`` (dim,), ``reduction``, its ``step`` and
    ``validation``, and the ``curve``. With ``settings.learn_reduce`` the tokens' reduction
    (weight (E, F), bias (E,)) is learnt too, from ``reduction``; ``token_spectra(tokens,
    reduction)`` gives the raw spectra of ``train.tokens`` rows (ForestLPR.token_spectra).
    ``start``: the (projection, bias) to continue from (an earlier fit's, with
    ``reduction`` its reduction) instead of the spectra's principal axes."""
    import torch

    from forestlpr_ros.training.loss import supervised_contrastive_loss, threshold_loss

    worlds = np.unique(train.worlds)
    if len(worlds) < 2:
        raise BadDataset('the spectrum head needs at least two training worlds')
    if settings.worlds_per_step >= len(worlds):
        raise BadDataset(
            f'worlds_per_step {settings.worlds_per_step!r} leaves no other world of '
            f'{len(worlds)!r}'
        )
    if settings.learn_reduce and (
        train.tokens is None or token_spectra is None or reduction is None
    ):
        raise BadDataset('learning the reduction needs the tokens, token_spectra and a start')
    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    spectra = torch.from_numpy(train.spectra)
    pooled = torch.from_numpy(train.pooled)
    if start is None:
        mean = spectra.double().mean(dim=0)
        _, _, axes = torch.linalg.svd(spectra.double() - mean, full_matrices=False)
        if settings.dim > axes.shape[0]:
            raise BadDataset(
                f'dim {settings.dim!r} exceeds the {axes.shape[0]!r} principal axes of the spectra'
            )
        projection = torch.nn.Parameter(axes[: settings.dim].float().clone())
        bias = torch.nn.Parameter(-(mean.float() @ projection.detach().T))
    else:
        wanted = (settings.dim, spectra.shape[1])
        if tuple(start[0].shape) != wanted:
            raise BadDataset(
                f'the head to start from has {tuple(start[0].shape)!r} axes, the fit {wanted!r}'
            )
        projection = torch.nn.Parameter(start[0].detach().float().clone())
        bias = torch.nn.Parameter(start[1].detach().float().clone())
    threshold = torch.nn.Parameter(torch.tensor(0.5))
    learnt = [projection, bias] + ([threshold] if settings.threshold_weight else [])
    reduce_state = None
    if settings.learn_reduce:
        reduce_state = tuple(torch.nn.Parameter(p.detach().float().clone()) for p in reduction)
        learnt += list(reduce_state)
    optimiser = torch.optim.AdamW(learnt, lr=settings.lr, weight_decay=settings.weight_decay)
    members = {w: np.flatnonzero(train.worlds == w) for w in worlds}

    def current() -> tuple[Any, Any, Any]:
        reduced = None if reduce_state is None else tuple(p.detach() for p in reduce_state)
        return projection.detach(), bias.detach(), reduced

    def validate(step: int) -> dict[str, Any]:
        with torch.no_grad():
            result = score(*current())
        entry = {'step': step, 'minutes': round((time.perf_counter() - started) / 60.0, 3)}
        entry.update({k: result.get(k) for k in ('score', 'intra_r1', 'intra_f1', 'inter_r1')})
        curve.append(entry)
        figures = ', '.join(
            f'{name} {entry[key]:.3f}'
            for name, key in (
                ('intra R@1', 'intra_r1'),
                ('F1', 'intra_f1'),
                ('inter R@1', 'inter_r1'),
            )
            if entry[key] is not None
        )
        shown = 'none' if entry['score'] is None else f'{entry["score"]:.4f}'
        log(f'step {step}: score {shown} ({figures})')
        return entry

    started = time.perf_counter()
    curve: list[dict[str, Any]] = []
    best = validate(0)

    def kept() -> tuple[Any, Any, Any]:
        projected, biased, reduced = current()
        return (
            projected.clone(),
            biased.clone(),
            None if reduced is None else tuple(p.clone() for p in reduced),
        )

    best_state = kept()
    for step in range(1, settings.steps + 1):
        chosen = rng.choice(worlds, settings.worlds_per_step, replace=False)
        own = [
            rng.choice(members[w], min(settings.batch_size, len(members[w])), replace=False)
            for w in chosen
        ]
        rest = np.flatnonzero(~np.isin(train.worlds, chosen))
        other = rng.choice(rest, min(settings.others, len(rest)), replace=False)
        picked = np.concatenate([*own, other])
        labels = torch.from_numpy(
            pair_labels(
                train.worlds[picked],
                train.positions[picked],
                settings.positive_m,
                settings.negative_m,
            )
        )
        if reduce_state is None:
            batch_spectra = spectra[picked]
        else:
            tokens = torch.from_numpy(train.tokens[picked]).float()
            batch_spectra = token_spectra(tokens, reduce_state)
        descriptors = combined(pooled[picked], batch_spectra, projection, bias, settings.weight)
        loss = supervised_contrastive_loss(descriptors, labels, settings.temperature)
        if settings.threshold_weight:
            loss = loss + settings.threshold_weight * threshold_loss(
                descriptors, labels, threshold, settings.threshold_temperature
            )
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if step % settings.validate_every == 0 or step == settings.steps:
            entry = validate(step)
            entry['loss'] = float(loss.detach())
            entry['threshold'] = float(threshold.detach())
            if entry['score'] is not None and (
                best['score'] is None or entry['score'] > best['score']
            ):
                best = entry
                best_state = kept()
    return {
        'projection': best_state[0],
        'bias': best_state[1],
        'reduction': best_state[2],
        'step': best['step'],
        'validation': best,
        'curve': curve,
    }


def spectrum_head_checkpoint(
    checkpoint: str | Path,
    datasets: list[str],
    val_datasets: list[str],
    cache_dir: str,
    out: str | Path,
    settings: HeadSettings,
    *,
    time_window_s: float = 30.0,
    threshold_m: float = 3.0,
    progress: bool = False,
    log: Callable[[str], None] = lambda _: None,
    start_from_head: bool = False,
) -> dict[str, Any]:
    """Fit the head of ``checkpoint`` on ``datasets``, validated on ``val_datasets``; save
    the result to ``out`` (atomically); returns what was fitted (also in its metadata).

    ``start_from_head``: continue from the head ``checkpoint`` already has (its axes and,
    with ``learn_reduce``, its reduction; the optimiser starts afresh), so that a fit can
    go on for more steps in a later run; step 0's validation is then that head's."""
    import torch

    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.training.data import load_cached_dataset
    from forestlpr_ros.training.heldout import cache_config, checkpoint_channels
    from forestlpr_ros.training.trainer import descriptor_metrics, rebuilt

    loaded = load_checkpoint(checkpoint)
    config = loaded.config
    if config.model.pooling != 'rings':
        raise BadDataset("the spectrum head needs a model with pooling 'rings'")
    start = _fitted_head(loaded.model, settings) if start_from_head else None
    base = cache_config(config)
    channels = checkpoint_channels(config, base)
    model = rebuilt(loaded.model, describing_config(config.model), config.bev.num_slices)

    def features_of(paths: list[str]) -> tuple[list[Any], Features]:
        sequences = load_cached_dataset(paths, base, cache_dir, voxel_size=2.0, progress=progress)
        if not sequences:
            raise BadDataset(f'no sequences under {paths!r}')
        features = extract_features(model, sequences, channels, keep_tokens=settings.learn_reduce)
        return sequences, features

    log('describing the training worlds')
    train_sequences, train = features_of(datasets)
    rng = np.random.default_rng(settings.seed)
    copies = []
    for _ in range(settings.turned_copies):
        turns = [rng.uniform(-np.pi, np.pi, len(s)) for s in train_sequences]
        copies.append(extract_features(model, train_sequences, channels, turns))
    train = concatenated([train, *copies])
    log(f'{len(train.pooled)} training descriptors ({settings.turned_copies} turned copies)')
    val_sequences, val = features_of(val_datasets)
    val_pooled, val_spectra = torch.from_numpy(val.pooled), torch.from_numpy(val.spectra)

    def spectra_of(tokens: np.ndarray, reduction: Any) -> Any:
        parts = [
            model.token_spectra(torch.from_numpy(tokens[i : i + 256]).float(), reduction)
            for i in range(0, len(tokens), 256)
        ]
        return torch.cat(parts)

    def score(projection: Any, bias: Any, reduction: Any) -> dict[str, Any]:
        spectra = val_spectra if reduction is None else spectra_of(val.tokens, reduction)
        described = combined(val_pooled, spectra, projection, bias, settings.weight).numpy()
        parts = np.split(described, np.cumsum(val.lengths)[:-1])
        return descriptor_metrics(
            val_sequences, parts, time_window_s=time_window_s, threshold_m=threshold_m
        )

    pooling = model.ring_pooling.reduce
    reduction = (pooling.weight.detach(), pooling.bias.detach())
    if start is not None and start[2] is not None:
        reduction = start[2]
    fit = fit_head(
        train,
        settings,
        score,
        log,
        token_spectra=model.token_spectra,
        reduction=reduction,
        start=None if start is None else start[:2],
    )
    head_config = dataclasses.replace(
        config.model,
        ring_spectrum=settings.weight,
        ring_spectrum_dim=settings.dim,
        ring_spectrum_reduce=settings.learn_reduce,
    )
    result = rebuilt(loaded.model, head_config, config.bev.num_slices)
    with torch.no_grad():
        result.spectrum_projection.copy_(fit['projection'])
        result.spectrum_bias.copy_(fit['bias'])
        if fit['reduction'] is not None:
            result.spectrum_reduce_weight.copy_(fit['reduction'][0])
            result.spectrum_reduce_bias.copy_(fit['reduction'][1])
    fitted = {
        'started_from_head': bool(start_from_head),
        'submaps': int(sum(len(s) for s in train_sequences)),
        'descriptors': int(len(train.pooled)),
        'worlds': int(len(np.unique(train.worlds))),
        'validation_submaps': int(len(val.pooled)),
        'settings': dataclasses.asdict(settings),
        'step': fit['step'],
        'validation': fit['validation'],
        'curve': fit['curve'],
    }
    return tool.save_fit(out, loaded, checkpoint, result, head_config, 'spectrum_head', fitted)


def _fitted_head(model: Any, settings: HeadSettings) -> tuple[Any, Any, tuple[Any, Any] | None]:
    """(projection, bias, its reduction or None) of the head ``model`` carries, to continue
    a fit of the same shape from; checked before the slow describing (BadDataset where it
    has none or another one)."""
    config = model.config
    if not config.ring_spectrum_dim or config.ring_spectrum_dim != settings.dim:
        raise BadDataset(
            f'--start-from-head: the checkpoint has no head of {settings.dim!r} axes '
            f'(model.ring_spectrum_dim {config.ring_spectrum_dim!r})'
        )
    if config.ring_spectrum_reduce != settings.learn_reduce:
        raise BadDataset(
            '--start-from-head: the checkpoint head '
            + ('learnt' if config.ring_spectrum_reduce else 'did not learn')
            + ' its reduction; pass the same --learn-reduce setting'
        )
    reduction = None
    if config.ring_spectrum_reduce:
        reduction = (model.spectrum_reduce_weight.detach(), model.spectrum_reduce_bias.detach())
    return model.spectrum_projection.detach(), model.spectrum_bias.detach(), reduction


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    tool.add_fit_options(parser)
    parser.add_argument('--val-dataset', action='append', required=True, metavar='DIR')
    for field in dataclasses.fields(HeadSettings):
        flag = '--' + field.name.replace('_', '-')
        if isinstance(field.default, bool):
            kind = {'action': argparse.BooleanOptionalAction}
        else:
            kind = {'type': type(field.default)}
        parser.add_argument(flag, default=field.default, help=field.metadata['doc'], **kind)
    parser.add_argument('--time-window-s', type=float, default=30.0)
    tool.add_threads_option(parser)
    parser.add_argument('--json', action='store_true', help='print the fit (with its curve)')
    parser.add_argument(
        '--start-from-head',
        action='store_true',
        help="continue from the checkpoint's own head (a longer fit in a later run)",
    )
    args = parser.parse_args(argv)
    tool.use_threads(args.threads)

    def fit() -> dict[str, Any]:
        settings = HeadSettings(
            **{f.name: getattr(args, f.name) for f in dataclasses.fields(HeadSettings)}
        )
        return spectrum_head_checkpoint(
            args.checkpoint,
            args.dataset,
            args.val_dataset,
            args.cache_dir,
            args.out,
            settings,
            time_window_s=args.time_window_s,
            progress=tool.progress_wanted(),
            log=tool.log_to_stderr,
            start_from_head=args.start_from_head,
        )

    def report(fitted: dict[str, Any]) -> None:
        best = fitted['validation']
        print(f'best step {fitted["step"]}: validation score {best["score"]:.4f} -> {args.out}')

    return tool.run_tool(fit, tool.print_result if args.json else report)


if __name__ == '__main__':
    sys.exit(main())
