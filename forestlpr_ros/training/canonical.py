"""Turn on ``model.canonical_yaw`` for a trained checkpoint; its weights stay as they are.

A network trained on randomly turned BEVs (the distillation's student) handles any turn, so
turning every input to the canonical phase of its density's K-th angular harmonic before the
polar stem (``model.canonical_yaw`` K) needs no retraining: two views of a place from any
headings then meet the 30-degree sectors alike instead of at random offsets. The metadata
keeps everything it had and adds the order and the source's digest (``model_settings``;
see forestlpr_ros.training.settings, which changes any of these test-time settings).

    python -m forestlpr_ros.training.canonical --checkpoint results/train/x_w.pt --order 12 \\
        --out results/train/x_c.pt
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from forestlpr_ros.training import tool


def with_canonical_yaw(checkpoint: str | Path, order: int, out: str | Path) -> str:
    """Save ``checkpoint``'s weights under ``model.canonical_yaw`` = ``order`` to ``out``
    (0 turns it off); returns the weights' digest (unchanged: only the configuration moves)."""
    from forestlpr_ros.training.settings import with_model_settings

    return with_model_settings(checkpoint, {'canonical_yaw': order}, out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--checkpoint', required=True, metavar='FILE')
    parser.add_argument('--order', type=int, default=12, help='the harmonic K (0: off)')
    parser.add_argument('--out', required=True, metavar='FILE')
    args = parser.parse_args(argv)
    return tool.run_tool(
        lambda: with_canonical_yaw(args.checkpoint, args.order, args.out),
        lambda digest: print(f'{args.out}: model.canonical_yaw {args.order}, weights {digest}'),
    )


if __name__ == '__main__':
    sys.exit(main())
