"""Turn on a checkpoint's side view and fit the projection that keeps its descriptor size.

With ``model.side_view`` the descriptor is that of the whole BEV beside that of its side
sectors alone, the front and rear left out (see ModelConfig; ``--tokens``, the shipped
form: pooled from the whole view's own tokens of the side sectors; else the blanked BEV
through the network again): twice the values, and a flat search over them twice as slow.
The two parts are far from independent (one network reads nearly the same image twice),
so a few axes hold almost all of them: this describes the training worlds with the side
view on and keeps the ``--dim`` leading axes of their descriptors (``model.side_view_dim``;
the right singular vectors of the rows as they are, not centred: the search compares inner
products, and a mean taken off would change them). Only the projection is fitted; the
network's weights stay as they are. Fit it last: a later head (training.spectrum_head) or
whitening changes the parts it projects.

    python -m forestlpr_ros.training.side_view \\
        --checkpoint results/train/spectrum_head/shipped.pt \\
        --dataset results/sim_data/train/venman_s101 ... \\
        --cache-dir results/sim_data/.bev_cache --tokens --weight 0.35 \\
        --out results/train/side_view.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from forestlpr_ros.errors import BadDataset
from forestlpr_ros.training import tool


def fit_projection(descriptors: np.ndarray, dim: int) -> tuple[np.ndarray, float]:
    """``(dim, D)`` orthonormal rows spanning most of the unit ``descriptors`` (N, D), and the
    share of their squared norm those rows keep."""
    if dim > descriptors.shape[1]:
        raise BadDataset(f'dim {dim!r} exceeds the {descriptors.shape[1]!r} descriptor values')
    if descriptors.shape[0] < dim:
        raise BadDataset(f'{descriptors.shape[0]!r} descriptors cannot fit {dim!r} axes')
    rows = np.asarray(descriptors, np.float64)
    _, values, axes = np.linalg.svd(rows, full_matrices=False)
    kept = float((values[:dim] ** 2).sum() / (values**2).sum())
    return axes[:dim].astype(np.float32), kept


def side_view_checkpoint(
    checkpoint: str | Path,
    datasets: list[str],
    cache_dir: str,
    out: str | Path,
    *,
    weight: float = 0.5,
    blank_deg: float = 120.0,
    dim: int = 0,
    copies: bool = True,
    tokens: bool = False,
    progress: bool = False,
    log: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """``checkpoint`` with ``model.side_view`` ``weight`` (front and rear ``blank_deg``
    blanked; ``copies`` false: in one pass; ``tokens``: pooled from the whole view's tokens)
    and its projection on ``dim`` axes (0: the
    descriptor size without the side view) fitted on ``datasets``, saved to ``out``
    (atomically); returns what was fitted (also in its metadata)."""
    import torch

    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.training.heldout import cached_worlds, checkpoint_channels
    from forestlpr_ros.training.trainer import _describe_array, rebuilt

    loaded = load_checkpoint(checkpoint)
    config = loaded.config
    sided = dataclasses.replace(
        config.model,
        side_view=weight,
        side_view_blank_deg=blank_deg,
        side_view_copies=copies,
        side_view_tokens=tokens,
        side_view_dim=0,
    )
    model = rebuilt(loaded.model, sided, config.bev.num_slices)
    dim = dim or model.whole_dim
    base, sequences = cached_worlds(loaded, datasets, cache_dir, progress=progress)
    channels = checkpoint_channels(config, base)
    if not sequences:
        raise BadDataset(f'no sequences under {datasets!r}')
    log(f'describing {sum(len(s) for s in sequences)} submaps of {len(sequences)} sequences')
    described = np.concatenate([_describe_array(model, s.slices, channels) for s in sequences])
    projection, kept = fit_projection(described, dim)
    log(f'{dim} axes keep {100.0 * kept:.3f} % of the descriptors')
    result_config = dataclasses.replace(sided, side_view_dim=dim)
    result = rebuilt(loaded.model, result_config, config.bev.num_slices)
    with torch.no_grad():
        result.side_view_projection.copy_(torch.from_numpy(projection))
    fitted = {
        'submaps': int(described.shape[0]),
        'worlds': len({s.env for s in sequences}),
        'weight': weight,
        'blank_deg': blank_deg,
        'copies': copies,
        'tokens': tokens,
        'dim': dim,
        'kept': kept,
    }
    return tool.save_fit(out, loaded, checkpoint, result, result_config, 'side_view', fitted)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    tool.add_fit_options(parser)
    parser.add_argument('--weight', type=float, default=0.5, help='model.side_view')
    parser.add_argument('--blank-deg', type=float, default=120.0, help='model.side_view_blank_deg')
    parser.add_argument(
        '--dim', type=int, default=0, help='model.side_view_dim (0: D without the side view)'
    )
    parser.add_argument(
        '--one-pass',
        action='store_true',
        help='model.side_view_copies false: the side view in one pass of the blanked BEV',
    )
    parser.add_argument(
        '--tokens',
        action='store_true',
        help="model.side_view_tokens: the side part pooled from the whole view's tokens "
        '(no passes of its own)',
    )
    tool.add_threads_option(parser)
    parser.add_argument('--json', action='store_true', help='print what was fitted')
    args = parser.parse_args(argv)
    tool.use_threads(args.threads)
    return tool.run_tool(
        lambda: side_view_checkpoint(
            args.checkpoint,
            args.dataset,
            args.cache_dir,
            args.out,
            weight=args.weight,
            blank_deg=args.blank_deg,
            dim=args.dim,
            copies=not args.one_pass,
            tokens=args.tokens,
            progress=tool.progress_wanted(),
            log=tool.log_to_stderr,
        ),
        tool.print_result if args.json else lambda fitted: print(f'{args.out}: {summary(fitted)}'),
    )


def summary(fitted: dict[str, Any]) -> str:
    form = 'from the tokens' if fitted['tokens'] else 'in passes of its own'
    return f'side view {fitted["weight"]} {form}, {fitted["dim"]} axes'


if __name__ == '__main__':
    sys.exit(main())
