"""Distil a yaw-averaged teacher into one forward pass.

The ``cpu`` preset's polar stem cuts the disc into 12 sectors of 30 degrees: a turn by whole
sectors shifts the tokens cyclically (invariant by construction), a turn inside a sector moves
content across token borders and changes the descriptor (cosine ~0.5 to the unturned one).
Averaging the descriptors of P copies turned by k / P of a sector (``model.yaw_phases`` P)
fixes much of that and scores better held out, but costs P forward passes per submap.

Here the average is taught to the network itself: the *teacher* is a checkpoint run with P
phases (its descriptor before the whitening, computed once per cached training BEV and kept
in ``--out``), the *student* starts as the same network with one phase and sees each BEV
turned by a uniformly random yaw; the loss is ``1 - cos(student(turned), teacher(BEV))``.
No labels are read: the teacher's embedding is the target, so what separates places is kept
while the turn inside a sector is trained out. The result is unwhitened; fit its whitening
with :mod:`forestlpr_ros.training.whitening` as for any checkpoint.

With ``--shift-m S`` the teacher also averages over translations: its descriptor is the mean
of the BEV's and of four copies shifted by ``S`` metres along +-x and +-y (5 P passes per
BEV), and the student's input is moved by up to ``--student-shift-m`` metres (default ``S``)
in a random direction besides its turn. Revisits lie up to 3 m apart, and the polar stem's
inner rings change with every metre the sensor moves; the average teaches the one pass what
stays the same within that range. ``--canonical-yaw K`` gives the student
``model.canonical_yaw`` K (its input turned to a canonical phase first). ``--whitened``
distils in the checkpoint's whitened space instead: the teacher averages its whitened
descriptors (over the shifts; its phases are averaged before the whitening, as always) and
the student keeps the same fixed whitening, so it is ready to use without a refit. The
whitening stretches the directions that vary least between revisits, which are also those a
small shift moves; an average taken before it loses most of its benefit after a refit.

``--blocks 1,2,3,4,7,12`` makes the student smaller: the teacher's network with only those
transformer blocks (1-based; every block of ``model.levels`` among them, the levels renumbered
to their new places), so a pass costs about their share of the depth. ``--mimic`` has the
teacher describe the student's own input each step (the same turn and move) instead of the
plain BEV once: the student learns to stand in for the teacher on every input, including the
moved copies ``model.heading_shifts`` averages, rather than an average over inputs. Together
they compress the network; the teacher's whitening is kept with ``--whitened``.

    python -m forestlpr_ros.training.distill --checkpoint forestlpr_ros/weights/forestlpr_cpu.pt \\
        --dataset results/sim_data/train/venman_s101 ... --cache-dir results/sim_data/.bev_cache \\
        --out results/train/distill --phases 4 --steps 600 [--shift-m 1.0] [--resume]

Every ``--save-every`` steps the student (``last.pt``, a normal checkpoint) and the optimiser
state (``state.pt``) are written atomically; ``--resume`` continues from them, drawing the
same batches (each step's draws depend only on ``(seed, step)``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from forestlpr_ros.errors import BadCheckpoint, BadDataset
from forestlpr_ros.io.atomic import atomic_open, atomic_write_text
from forestlpr_ros.training import tool

TARGETS_FILE = 'targets.npy'
TARGETS_META = 'targets.json'
STATE_FILE = 'state.pt'
STUDENT_FILE = 'last.pt'
# turns of the fixed probe set: none, inside the first sector, and past it
PROBE_DEGREES = (0.0, 7.5, 15.0, 52.5)


def _networks(model_config, phases: int, whitened: bool):
    """The teacher's and the student's model configurations: P phases and one, both without
    the whitening, or both with the checkpoint's (``whitened``); the teacher keeps the
    checkpoint's ``model.heading_shifts`` (its average), the student runs one pass."""
    keep = model_config.whitening and whitened
    teacher = dataclasses.replace(model_config, whitening=keep, yaw_phases=phases)
    return teacher, dataclasses.replace(
        teacher, yaw_phases=1, heading_shifts=(), heading_centre=True
    )


def kept_blocks(model_config, blocks: tuple[int, ...]):
    """``model_config`` with only the transformer ``blocks`` (1-based, increasing) of its
    backbone; each of its ``levels`` must be kept and is renumbered to its new place."""
    blocks = tuple(int(b) for b in blocks)
    if (
        not blocks
        or list(blocks) != sorted(set(blocks))
        or blocks[0] < 1
        or blocks[-1] > model_config.depth
    ):
        raise BadDataset(
            f'blocks must be increasing numbers in [1, {model_config.depth}], got {blocks!r}'
        )
    missing = [level for level in model_config.levels if level not in blocks]
    if missing:
        raise BadDataset(f'blocks {blocks!r} leave out the levels {missing!r}')
    levels = tuple(blocks.index(level) + 1 for level in model_config.levels)
    return dataclasses.replace(model_config, depth=len(blocks), levels=levels)


def block_weights(state: dict, blocks: tuple[int, ...]) -> dict:
    """A state dict with the backbone's ``blocks`` (1-based) renumbered 0, 1, ... and the
    other blocks left out; every other entry as it is."""
    prefix = 'backbone.blocks.'
    renumbered = {f'{prefix}{block - 1}.': f'{prefix}{i}.' for i, block in enumerate(blocks)}
    out = {}
    for key, value in state.items():
        if not key.startswith(prefix):
            out[key] = value
            continue
        head = prefix + key[len(prefix) :].split('.', 1)[0] + '.'
        if head in renumbered:
            out[renumbered[head] + key[len(head) :]] = value
    return out


def shift_offsets(shift_m: float, bev_size_m: float) -> list[tuple[float, float]]:
    """The teacher's translations in ``transform_images`` units (half the BEV's width): none,
    then +-``shift_m`` along x and y (only the first when ``shift_m`` is 0)."""
    if shift_m <= 0:
        return [(0.0, 0.0)]
    d = shift_m / (bev_size_m / 2.0)
    return [(0.0, 0.0), (d, 0.0), (-d, 0.0), (0.0, d), (0.0, -d)]


def shift_averaged(model, offsets: list[tuple[float, float]]):
    """``model`` wrapped to return the normalised mean of its unit descriptors over the BEVs
    moved by each of ``offsets`` (the model itself when there is only the zero offset)."""
    if len(offsets) == 1 and offsets[0] == (0.0, 0.0):
        return model
    from forestlpr_ros.model.network import ShiftAveraged

    return ShiftAveraged(model, offsets)


def teacher_targets(
    model, images: list[np.ndarray], channels: slice, batch_size: int = 16, progress=None
) -> np.ndarray:
    """(N, D) float32 unit descriptors of the cached images (a list of (N_i, S + 1, G, G)
    arrays) by ``model`` (its own ``yaw_phases``; see :func:`shift_averaged`)."""
    from forestlpr_ros.training.trainer import _describe_array

    out = []
    for block in images:
        out.append(_describe_array(model, block, channels, batch_size=batch_size))
        if progress is not None:
            progress(len(block))
    return np.concatenate(out, axis=0)


def _cached_targets(out, meta, build_teacher, offsets, images, channels, log) -> np.ndarray:
    """The teacher's descriptors of the plain BEVs, read from ``out`` when its meta matches,
    else computed (one pass over the cache) and written there."""
    targets_path, meta_path = out / TARGETS_FILE, out / TARGETS_META
    if meta_path.exists() and json.loads(meta_path.read_text()) == meta and targets_path.exists():
        targets = np.load(targets_path, allow_pickle=False)
        log(f'teacher targets: {targets.shape[0]} submaps read from {targets_path}')
        return targets
    count = sum(len(block) for block in images)
    started, done = time.monotonic(), [0]

    def progress(n: int) -> None:
        done[0] += n
        log(f'teacher: {done[0]}/{count} submaps, {time.monotonic() - started:.0f} s')

    targets = teacher_targets(
        shift_averaged(build_teacher(), offsets), images, channels, progress=progress
    )
    with atomic_open(targets_path) as handle:
        np.save(handle, targets)
    atomic_write_text(meta_path, json.dumps(meta))
    return targets


def learning_rate(step: int, steps: int, peak: float, warmup: int) -> float:
    """Linear warm-up over ``warmup`` steps, then a cosine decay to zero at ``steps``."""
    if step < warmup:
        return peak * (step + 1) / warmup
    progress = (step - warmup) / max(steps - warmup, 1)
    return peak * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def distill(
    checkpoint: str | Path,
    sequences: list,
    out: str | Path,
    *,
    phases: int = 4,
    shift_m: float = 0.0,
    student_shift_m: float | None = None,
    canonical_yaw: int | None = None,
    whitened: bool = False,
    blocks: tuple[int, ...] | None = None,
    mimic: bool = False,
    steps: int = 600,
    batch_size: int = 16,
    lr: float = 5e-5,
    warmup: int = 20,
    weight_decay: float = 0.01,
    save_every: int = 25,
    probe_every: int = 50,
    probe_count: int = 48,
    seed: int = 0,
    resume: bool = False,
    log=print,
) -> dict[str, Any]:
    """Run the distillation (module docstring) on the cached training ``sequences``
    (:func:`forestlpr_ros.training.data.load_cached_dataset`); returns the last step's
    summary."""
    if phases < 1 or shift_m < 0:
        raise BadDataset(f'need phases >= 1 and shift_m >= 0, got {phases!r}, {shift_m!r}')
    if student_shift_m is None:
        student_shift_m = shift_m
    if student_shift_m < 0:
        raise BadDataset(f'student_shift_m must be >= 0, got {student_shift_m!r}')
    if steps < 1 or batch_size < 1 or not lr > 0:
        raise BadDataset(
            f'need steps, batch_size >= 1 and lr > 0, got {steps}, {batch_size}, {lr}'
        )
    import torch
    import torch.nn.functional as F

    from forestlpr_ros.model.checkpoint import load_checkpoint, save_checkpoint
    from forestlpr_ros.model.network import move_images, transform_images
    from forestlpr_ros.training.augment import random_moves
    from forestlpr_ros.training.data import decode_bev
    from forestlpr_ros.training.heldout import cache_config, checkpoint_channels
    from forestlpr_ros.training.trainer import rebuilt, transfer_weights

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    loaded = load_checkpoint(checkpoint)
    config = loaded.config
    if mimic and (shift_m > 0 or config.model.heading_shifts):
        raise BadDataset(
            "--mimic teaches the teacher's one pass on the student's own input: no teacher "
            'shifts (--shift-m or model.heading_shifts)'
        )
    if phases == 1 and shift_m == 0 and not config.model.heading_shifts and not blocks:
        raise BadDataset(
            f'a teacher averages over at least 2 yaw phases, a shift > 0 m or its '
            f'model.heading_shifts, or teaches fewer blocks; got phases {phases!r}, '
            f'shift_m {shift_m!r} and none'
        )
    if whitened and not config.model.whitening:
        raise BadCheckpoint(f'{checkpoint!r} has no whitening to distil in')
    if config.model.stem != 'polar':
        raise BadCheckpoint(
            f'yaw phases need the polar stem; {checkpoint!r} has {config.model.stem!r}'
        )
    channels = checkpoint_channels(config, cache_config(config))
    half_width_m = config.bev.size / 2.0
    images = [s.slices[np.flatnonzero(s.valid)] for s in sequences]
    labels = [f'{s.env}/{s.name}:{int(s.valid.sum())}' for s in sequences]
    count = sum(len(block) for block in images)
    if count < batch_size:
        raise BadDataset(f'{count} valid submaps, fewer than a batch of {batch_size}')

    meta = {'source_digest': loaded.weights_digest, 'phases': phases, 'sequences': labels}
    if shift_m > 0:
        meta['shift_m'] = shift_m
    if whitened:
        meta['whitened'] = True
    teacher_config, student_config = _networks(config.model, phases, whitened)
    offsets = shift_offsets(shift_m, config.bev.size)
    teacher = None
    targets = None
    if mimic:
        teacher = rebuilt(loaded.model, teacher_config, config.bev.num_slices).eval()
    else:
        targets = _cached_targets(
            out,
            meta,
            lambda: rebuilt(loaded.model, teacher_config, config.bev.num_slices),
            offsets,
            images,
            channels,
            log,
        )
    starts = np.cumsum([0] + [len(block) for block in images])

    def batch_images(rows: np.ndarray) -> np.ndarray:
        block = np.searchsorted(starts, rows, side='right') - 1
        return np.stack(
            [decode_bev(images[b][r - starts[b], channels]) for b, r in zip(block, rows)]
        )

    def teacher_of(inputs: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():  # not inference_mode: the targets enter the autograd graph
            return F.normalize(teacher(inputs), dim=-1)

    if canonical_yaw is not None:
        student_config = dataclasses.replace(student_config, canonical_yaw=canonical_yaw)
    source = loaded.model
    if blocks:
        student_config = kept_blocks(student_config, blocks)
        source = block_weights(loaded.model.state_dict(), tuple(blocks))
    student = rebuilt(source, student_config, config.bev.num_slices)
    optimizer = torch.optim.AdamW(student.parameters(), lr=lr, weight_decay=weight_decay)
    start = 0
    state_path, student_path = out / STATE_FILE, out / STUDENT_FILE
    if resume and state_path.exists() and student_path.exists():
        state = torch.load(state_path, map_location='cpu', weights_only=True)
        transfer_weights(load_checkpoint(student_path).model, student)
        optimizer.load_state_dict(state['optimizer'])
        start = int(state['step'])
        log(f'resumed at step {start}')
    save_config = dataclasses.replace(config, model=student_config)
    metadata = {
        'distillation': {
            'teacher': str(checkpoint),
            'teacher_digest': loaded.weights_digest,
            'phases': phases,
            'shift_m': shift_m,
            'student_shift_m': student_shift_m,
            'canonical_yaw': student_config.canonical_yaw,
            'whitened': whitened,
            'blocks': list(blocks) if blocks else None,
            'mimic': mimic,
            'submaps': count,
            'batch_size': batch_size,
            'lr': lr,
            'steps': steps,
        }
    }

    probe_rng = np.random.default_rng([seed, 1_000_003])
    probe_rows = probe_rng.choice(count, size=min(probe_count, count), replace=False)
    probe_images = torch.from_numpy(batch_images(probe_rows))
    probe_inputs = [
        transform_images(probe_images, torch.full((len(probe_rows),), math.radians(d))).clamp(
            0.0, 1.0
        )
        for d in PROBE_DEGREES
    ]
    if mimic:  # the teacher's descriptor of each turned copy
        probe_targets = [teacher_of(turned) for turned in probe_inputs]
    else:
        probe_targets = [torch.from_numpy(targets[probe_rows])] * len(probe_inputs)

    def probe() -> dict[str, float]:
        student.eval()
        with torch.inference_mode():
            described = [F.normalize(student(turned), dim=-1) for turned in probe_inputs]
            if student_shift_m > 0:
                shifted = move_images(probe_images, student_shift_m / half_width_m, 0.0)
                shifted = F.normalize(student(shifted), dim=-1)
        student.train()
        to_target = [float((d * t).sum(-1).mean()) for d, t in zip(described, probe_targets)]
        to_plain = [float((d * described[0]).sum(-1).mean()) for d in described[1:]]
        scores = {
            'cos_to_teacher': float(np.mean(to_target)),
            'cos_to_unturned': float(np.mean(to_plain)),
        }
        if student_shift_m > 0:
            scores['cos_shifted_to_unshifted'] = float((shifted * described[0]).sum(-1).mean())
        return scores

    summary: dict[str, Any] = {}
    if start == 0:
        summary = {'step': 0, **probe()}
        log(json.dumps(summary))
    student.train()
    started = time.monotonic()
    for step in range(start, steps):
        rng = np.random.default_rng([seed, step])
        rows = rng.choice(count, size=batch_size, replace=False)
        angles = torch.from_numpy(rng.uniform(0.0, 2.0 * math.pi, batch_size).astype(np.float32))
        moves = None
        if student_shift_m > 0:
            moves = torch.from_numpy(random_moves(rng, batch_size, student_shift_m, half_width_m))
        images_in = torch.from_numpy(batch_images(rows))
        turned = transform_images(images_in, angles, moves).clamp(0.0, 1.0)
        for group in optimizer.param_groups:
            group['lr'] = learning_rate(step, steps, lr, warmup)
        wanted = teacher_of(turned) if mimic else torch.from_numpy(targets[rows])
        descriptors = F.normalize(student(turned), dim=-1)
        loss = (1.0 - (descriptors * wanted).sum(-1)).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(student.parameters(), 1.0)
        optimizer.step()
        done = step + 1
        summary = {
            'step': done,
            'loss': float(loss.detach()),
            'lr': optimizer.param_groups[0]['lr'],
            's_per_step': (time.monotonic() - started) / (done - start),
        }
        if done % probe_every == 0 or done == steps:
            summary.update(probe())
        if done % save_every == 0 or done == steps:
            save_checkpoint(student_path, student, save_config, {**metadata, 'step': done})
            with atomic_open(state_path) as handle:
                torch.save({'optimizer': optimizer.state_dict(), 'step': done}, handle)
        log(json.dumps(summary))
    return summary


def _block_list(text: str | None) -> tuple[int, ...] | None:
    if not text:
        return None
    try:
        return tuple(int(part) for part in text.split(','))
    except ValueError:
        raise BadDataset(f'--blocks takes comma-separated numbers, got {text!r}') from None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--checkpoint', required=True, metavar='FILE', help='the teacher')
    parser.add_argument('--dataset', action='append', required=True, metavar='DIR')
    parser.add_argument('--cache-dir', required=True, metavar='DIR')
    parser.add_argument('--out', required=True, metavar='DIR')
    parser.add_argument('--phases', type=int, default=4, help="the teacher's yaw phases")
    parser.add_argument(
        '--shift-m', type=float, default=0.0, help="the teacher's shifts (m; 0: none)"
    )
    parser.add_argument(
        '--student-shift-m',
        type=float,
        default=None,
        help="the student's random shifts, up to (m; default --shift-m)",
    )
    parser.add_argument(
        '--canonical-yaw',
        type=int,
        default=None,
        metavar='K',
        help="the student's model.canonical_yaw (default: the teacher's)",
    )
    parser.add_argument(
        '--whitened',
        action='store_true',
        help="distil in the checkpoint's whitened space: teacher and student keep its "
        'whitening (no refit after)',
    )
    parser.add_argument(
        '--blocks',
        default=None,
        metavar='I,J,...',
        help="a smaller student: only these transformer blocks of the teacher's (1-based)",
    )
    parser.add_argument(
        '--mimic',
        action='store_true',
        help="the teacher describes the student's own turned and moved input each step",
    )
    parser.add_argument('--steps', type=int, default=600)
    parser.add_argument('--batch-size', type=int, default=16)
    parser.add_argument('--lr', type=float, default=5e-5)
    parser.add_argument('--warmup', type=int, default=20)
    parser.add_argument('--save-every', type=int, default=25)
    parser.add_argument('--probe-every', type=int, default=50)
    parser.add_argument('--seed', type=int, default=0)
    tool.add_threads_option(parser)
    parser.add_argument('--resume', action='store_true')
    args = parser.parse_args(argv)
    tool.use_threads(args.threads)
    log_path = Path(args.out) / 'log.jsonl'

    def log(line: str) -> None:
        print(line, flush=True)
        if line.startswith('{'):
            with open(log_path, 'a') as handle:
                handle.write(line + '\n')

    def run() -> None:
        from forestlpr_ros.model.checkpoint import load_checkpoint
        from forestlpr_ros.training.data import load_cached_dataset
        from forestlpr_ros.training.heldout import cache_config

        Path(args.out).mkdir(parents=True, exist_ok=True)
        base = cache_config(load_checkpoint(args.checkpoint).config)
        sequences = load_cached_dataset(
            args.dataset, base, args.cache_dir, voxel_size=2.0, progress=False
        )
        distill(
            args.checkpoint,
            sequences,
            args.out,
            phases=args.phases,
            shift_m=args.shift_m,
            student_shift_m=args.student_shift_m,
            canonical_yaw=args.canonical_yaw,
            whitened=args.whitened,
            blocks=_block_list(args.blocks),
            mimic=args.mimic,
            steps=args.steps,
            batch_size=args.batch_size,
            lr=args.lr,
            warmup=args.warmup,
            save_every=args.save_every,
            probe_every=args.probe_every,
            seed=args.seed,
            resume=args.resume,
            log=log,
        )

    return tool.run_tool(run)


if __name__ == '__main__':
    sys.exit(main())
