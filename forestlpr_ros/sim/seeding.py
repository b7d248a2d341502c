"""Random streams of the procedural world: one independent generator per (seed, tile, stream).

Every tile's content is drawn from its own streams, seeded from ``(seed, tile index,
stream)``, so any tile can be built alone, in any order, and comes out bit for bit the same.
"""

from __future__ import annotations

import numpy as np

# Random stream identifiers (never reuse one for two purposes: streams must stay independent).
STREAM_TERRAIN = 1
STREAM_PATCHES = 2
STREAM_TREES = 10
STREAM_SHRUBS = 11
STREAM_SAPLINGS = 12
STREAM_GRASS = 13
STREAM_LOGS = 14
STREAM_ROCKS = 15
STREAM_STEM_MAP_TREES = 16  # traits a stem map does not give (see sim.stems)
STREAM_TREE_GEOMETRY = 20
STREAM_SHRUB_GEOMETRY = 21
STREAM_SAPLING_GEOMETRY = 22
STREAM_GRASS_GEOMETRY = 23
STREAM_ROCK_GEOMETRY = 25

# New shrubs and saplings are drawn over this many months; later months see no new births.
BIRTH_HORIZON_MONTHS = 120.0
BREAST_HEIGHT_M = 1.3


def zigzag(value: int) -> int:
    """Map a signed integer to a non-negative one (SeedSequence entropy must be >= 0)."""
    value = int(value)
    return 2 * value if value >= 0 else -2 * value - 1


def make_rng(seed: int, *keys: int) -> np.random.Generator:
    """An independent generator for ``(seed, *keys)``; keys may be negative (tile indices)."""
    return np.random.default_rng(np.random.SeedSequence([zigzag(seed), *map(zigzag, keys)]))


def hash_uniform(seed: int, ix: np.ndarray, iy: np.ndarray, salt: int) -> np.ndarray:
    """Uniform [0, 1) per integer lattice point (splitmix64 of the coordinates), vectorised."""
    with np.errstate(over='ignore'):
        key = (
            ix.astype(np.int64).astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
            ^ iy.astype(np.int64).astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
            ^ np.uint64((zigzag(seed) * 0x165667B19E3779F9 + salt) & 0xFFFFFFFFFFFFFFFF)
        )
        key ^= key >> np.uint64(30)
        key *= np.uint64(0xBF58476D1CE4E5B9)
        key ^= key >> np.uint64(27)
        key *= np.uint64(0x94D049BB133111EB)
        key ^= key >> np.uint64(31)
    return (key >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)
