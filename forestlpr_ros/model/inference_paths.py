"""The names of the descriptor's inference paths (no torch import: argument parsers use them
before the slow imports). What each path is: :mod:`forestlpr_ros.model.inference`."""

from __future__ import annotations

from typing import Literal

Precision = Literal[
    'auto', 'fp32', 'bf16', 'int8', 'int8_mlp', 'fp32_frozen', 'bf16_frozen', 'int8_frozen'
]
#: The eager paths; each but int8_mlp has a ``<path>_frozen`` twin.
EAGER_PATHS = ('fp32', 'bf16', 'int8', 'int8_mlp')
FROZEN = '_frozen'
PATHS = (*EAGER_PATHS, *(f'{path}{FROZEN}' for path in ('fp32', 'bf16', 'int8')))


def numerics(path: str) -> str:
    """What a path computes with (``fp32``, ``bf16``, ``int8`` ...): a path and its frozen twin
    give the same numbers, int8 or bf16 ones differ from fp32 by ~1e-3 of cosine (caches of
    descriptors keep them apart by this). ``bf16_trunk_v2``: the bf16 path since it keeps
    the head in fp32 and runs attention and GeM by its faster kernels (descriptors of the
    older bf16 paths are not reused)."""
    eager = path.removesuffix(FROZEN)
    return 'bf16_trunk_v2' if eager == 'bf16' else eager
