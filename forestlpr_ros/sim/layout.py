"""What stands where in a tile of the procedural world (draws that do not depend on the month).

Trees (grown by the preset's allometry, or known traits from a stem map), shrubs, saplings,
grass, logs and rocks per tile, and :class:`World`, the tile cache over them.
"""

from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from forestlpr_ros.sim.config import SimConfig
from forestlpr_ros.sim.seeding import (
    BIRTH_HORIZON_MONTHS,
    BREAST_HEIGHT_M,
    STREAM_GRASS,
    STREAM_LOGS,
    STREAM_PATCHES,
    STREAM_ROCKS,
    STREAM_SAPLINGS,
    STREAM_SHRUBS,
    STREAM_TREES,
    make_rng,
)
from forestlpr_ros.sim.terrain import FourierField, Terrain

if TYPE_CHECKING:
    from forestlpr_ros.sim.world import WorldState

# ---------------------------------------------------------------------------------------------
# layouts: what stands where (month-independent draws)


@dataclass
class Trees:
    """Overstorey trees of a tile, one entry per tree (arrays (n,)); angles in radians."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    dbh: np.ndarray
    height: np.ndarray
    conifer: np.ndarray
    lean: np.ndarray
    lean_azimuth: np.ndarray
    crown_base: np.ndarray  # height of the crown's base, metres above the stem base
    crown_radius: np.ndarray
    fork: np.ndarray
    fork_fraction: np.ndarray
    fork_azimuth: np.ndarray
    loss_month: np.ndarray  # month the tree is lost (inf: never within the horizon)
    falls: np.ndarray  # lost by falling (else removed)
    fall_azimuth: np.ndarray
    foliage_phase: np.ndarray
    at_breast_height: np.ndarray  # True: (x, y) is the stem at breast height, else its base

    def __len__(self) -> int:
        return int(self.x.shape[0])


@dataclass
class Shrubs:
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    height: np.ndarray
    radius: np.ndarray
    birth_month: np.ndarray
    death_month: np.ndarray

    def __len__(self) -> int:
        return int(self.x.shape[0])


@dataclass
class Saplings:
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    height: np.ndarray  # final height
    dbh: np.ndarray
    birth_month: np.ndarray
    death_month: np.ndarray

    def __len__(self) -> int:
        return int(self.x.shape[0])


@dataclass
class Grass:
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    height: np.ndarray
    presence: np.ndarray  # uniform [0, 1): present while below the month's cover
    phase: np.ndarray

    def __len__(self) -> int:
        return int(self.x.shape[0])


@dataclass
class Logs:
    x: np.ndarray
    y: np.ndarray
    azimuth: np.ndarray
    length: np.ndarray
    diameter: np.ndarray

    def __len__(self) -> int:
        return int(self.x.shape[0])


@dataclass
class Rocks:
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    size: np.ndarray  # (n, 3) semi-axes
    yaw: np.ndarray

    def __len__(self) -> int:
        return int(self.x.shape[0])


@dataclass
class TileLayout:
    """Everything anchored in one tile (base draws; month state is applied on top)."""

    index: tuple[int, int]
    trees: Trees
    shrubs: Shrubs
    saplings: Saplings
    grass: Grass
    logs: Logs
    rocks: Rocks


def _uniform_positions(rng, count, x0, y0, size):
    return x0 + rng.uniform(0.0, size, count), y0 + rng.uniform(0.0, size, count)


def _greedy_spacing(x: np.ndarray, y: np.ndarray, spacing: float, wanted: int) -> np.ndarray:
    """Indices of the first ``wanted`` candidates that keep ``spacing`` from earlier ones."""
    keep: list[int] = []
    if spacing <= 0:
        return np.arange(min(wanted, x.shape[0]))
    spacing2 = spacing * spacing
    for i in range(x.shape[0]):
        if len(keep) >= wanted:
            break
        if keep:
            k = np.asarray(keep)
            if np.min((x[k] - x[i]) ** 2 + (y[k] - y[i]) ** 2) < spacing2:
                continue
        keep.append(i)
    return np.asarray(keep, dtype=np.int64)


@dataclass
class KnownTraits:
    """Tree traits measured rather than drawn, one entry per tree (NaN: not known).

    ``conifer`` is 1.0 (conifer), 0.0 (broadleaf) or NaN; angles in radians.
    """

    height: np.ndarray
    conifer: np.ndarray
    lean: np.ndarray
    lean_azimuth: np.ndarray


def _known_or(known: np.ndarray | None, drawn: np.ndarray) -> np.ndarray:
    return drawn if known is None else np.where(np.isfinite(known), known, drawn)


def grow_trees(
    rng: np.random.Generator,
    config: SimConfig,
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    dbh: np.ndarray,
    known: KnownTraits | None = None,
    at_breast_height: bool = False,
) -> Trees:
    """Trees at given stem positions and DBH, the rest from the preset's allometry.

    ``known`` traits replace the draws, which are made all the same: a tree's other traits
    do not depend on which of its traits were measured. ``at_breast_height``: ``(x, y)`` is
    where the stem crosses breast height (as an inventory measures it), not its base.
    """
    tc = config.trees
    change = config.change
    n = x.shape[0]
    # saturating allometry: 63% of the asymptote at DBH 0.3 m
    tree_height = BREAST_HEIGHT_M + (tc.height_asymptote_m - BREAST_HEIGHT_M) * (
        1.0 - np.exp(-dbh / 0.3)
    )
    tree_height = np.clip(
        tree_height * (1.0 + tc.height_noise * rng.standard_normal(n)), *tc.height_range
    )
    conifer = rng.uniform(size=n) < tc.conifer_fraction
    lean = np.abs(rng.normal(0.0, math.radians(tc.lean_std_deg), n))
    lean_azimuth = rng.uniform(0.0, 2.0 * np.pi, n)
    if known is not None:
        tree_height = _known_or(known.height, tree_height)
        conifer = _known_or(known.conifer, conifer).astype(bool)
        lean = _known_or(known.lean, lean)
        lean_azimuth = _known_or(known.lean_azimuth, lean_azimuth)
    base_fraction = rng.uniform(*tc.crown_base_fraction, n)
    crown_radius = (
        tc.crown_radius_fraction * tree_height * rng.uniform(0.75, 1.25, n)
    ) * np.where(conifer, 0.8, 1.0)
    fork = (rng.uniform(size=n) < tc.fork_probability) & (tree_height > 8.0)
    fork_fraction = rng.uniform(0.35, 0.7, n)
    fork_azimuth = rng.uniform(0.0, 2.0 * np.pi, n)
    rate = change.tree_loss_per_year / 12.0
    loss_month = rng.exponential(1.0 / rate, n) if rate > 0 else np.full(n, np.inf)
    falls = rng.uniform(size=n) < change.fallen_fraction
    fall_azimuth = rng.uniform(0.0, 2.0 * np.pi, n)
    foliage_phase = rng.uniform(-0.6, 0.6, n)
    return Trees(
        x, y, z, dbh, tree_height, conifer, lean, lean_azimuth,
        base_fraction * tree_height, crown_radius, fork, fork_fraction, fork_azimuth,
        loss_month, falls, fall_azimuth, foliage_phase, np.full(n, at_breast_height),
    )  # fmt: skip


class World:
    """A procedural forest for one seed and configuration (unbounded, tiled, lazy)."""

    def __init__(self, config: SimConfig, seed: int) -> None:
        self.config = config
        self.seed = int(seed)
        self.tile_size = float(config.scene.tile_size_m)
        self.terrain = Terrain(config.terrain, self.seed)
        wavelength = config.understory.patch_wavelength_m
        rng = make_rng(self.seed, STREAM_PATCHES)
        self.shrub_patches = FourierField(rng, 12, (0.6 * wavelength, 1.6 * wavelength), 0.0)
        self.shrub_patches.scale_to_std(1.0)
        self.grass_patches = FourierField(rng, 12, (0.6 * wavelength, 1.6 * wavelength), 0.0)
        self.grass_patches.scale_to_std(1.0)
        self._layouts: OrderedDict[tuple[int, int], TileLayout] = OrderedDict()
        # how far (m) geometry anchored in a tile can reach beyond it: tall fallen trees
        self.max_reach_m = 36.0

    def at(self, months: float) -> WorldState:
        """This world ``months`` months after the first visit."""
        from forestlpr_ros.sim.world import WorldState

        return WorldState(self, float(months))

    def tile_of(self, x: float, y: float) -> tuple[int, int]:
        return math.floor(x / self.tile_size), math.floor(y / self.tile_size)

    def _patch_probability(self, field: FourierField, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        patchiness = self.config.understory.patchiness
        return np.clip(0.5 + 0.5 * patchiness * field.value(x, y) + 0.5 * (1 - patchiness), 0, 1)

    def layout(self, i: int, j: int) -> TileLayout:
        """The base (month-independent) layout of tile (i, j), cached."""
        key = (int(i), int(j))
        layout = self._layouts.get(key)
        if layout is None:
            layout = self._make_layout(*key)
            self._layouts[key] = layout
            if len(self._layouts) > 4096:
                self._layouts.popitem(last=False)
        return layout

    def trees(self, i: int, j: int) -> Trees:
        """The overstorey of tile (i, j) (base draws)."""
        return self.layout(i, j).trees

    def _tree_layout(self, i: int, j: int) -> Trees:
        """Procedural overstorey: positions and DBH drawn, the rest grown from them."""
        tc = self.config.trees
        size = self.tile_size
        rng = make_rng(self.seed, STREAM_TREES, i, j)
        wanted = rng.poisson(tc.density_per_ha * size * size / 1e4)
        cx, cy = _uniform_positions(rng, 3 * wanted + 4, i * size, j * size, size)
        keep = _greedy_spacing(cx, cy, tc.min_spacing_m, wanted)
        x, y = cx[keep], cy[keep]
        dbh = np.clip(
            tc.dbh_median_m * np.exp(rng.normal(0.0, tc.dbh_sigma, keep.shape[0])), *tc.dbh_range
        )
        return grow_trees(rng, self.config, x, y, self.terrain.height(x, y), dbh)

    def _make_layout(self, i: int, j: int) -> TileLayout:
        cfg = self.config
        size = self.tile_size
        area_ha = size * size / 1e4
        x0, y0 = i * size, j * size
        height = self.terrain.height
        change = cfg.change

        trees = self._tree_layout(i, j)

        # -- shrubs: patchy, turning over
        uc = cfg.understory
        rng = make_rng(self.seed, STREAM_SHRUBS, i, j)
        turnover = change.shrub_turnover_per_year / 12.0
        n0 = rng.poisson(2.0 * uc.shrub_density_per_ha * area_ha)
        n_new = rng.poisson(
            2.0 * uc.shrub_density_per_ha * area_ha * turnover * BIRTH_HORIZON_MONTHS
        )
        count = n0 + n_new
        sx, sy = _uniform_positions(rng, count, x0, y0, size)
        accept_u = rng.uniform(size=count)
        shrub_height = rng.uniform(*uc.shrub_height, count)
        shrub_radius = rng.uniform(*uc.shrub_radius, count)
        birth = np.concatenate(
            [rng.uniform(-60.0, 0.0, n0), rng.uniform(0.0, BIRTH_HORIZON_MONTHS, n_new)]
        )
        life = rng.exponential(1.0 / turnover, count) if turnover > 0 else np.full(count, np.inf)
        death = np.where(np.arange(count) < n0, life, birth + life)
        ok = accept_u < 0.5 * self._patch_probability(self.shrub_patches, sx, sy)
        ok &= ~self._inside_stems(sx, sy, trees, 0.1)
        shrubs = Shrubs(
            sx[ok], sy[ok], height(sx[ok], sy[ok]), shrub_height[ok], shrub_radius[ok],
            birth[ok], death[ok],
        )  # fmt: skip

        # -- saplings: some now, more born later
        rng = make_rng(self.seed, STREAM_SAPLINGS, i, j)
        n0 = rng.poisson(uc.sapling_density_per_ha * area_ha)
        n_new = rng.poisson(
            change.sapling_births_per_ha_year * area_ha * BIRTH_HORIZON_MONTHS / 12.0
        )
        count = n0 + n_new
        px, py = _uniform_positions(rng, count, x0, y0, size)
        sapling_height = rng.uniform(*uc.sapling_height, count)
        sapling_dbh = rng.uniform(*uc.sapling_dbh, count)
        birth = np.concatenate(
            [rng.uniform(-48.0, 0.0, n0), rng.uniform(0.0, BIRTH_HORIZON_MONTHS, n_new)]
        )
        death = birth + rng.exponential(12.0 / 0.08, count)
        ok = ~self._inside_stems(px, py, trees, 0.2)
        saplings = Saplings(
            px[ok], py[ok], height(px[ok], py[ok]), sapling_height[ok], sapling_dbh[ok],
            birth[ok], death[ok],
        )  # fmt: skip

        # -- grass tufts (patchy)
        rng = make_rng(self.seed, STREAM_GRASS, i, j)
        count = rng.poisson(2.0 * uc.grass_density_per_ha * area_ha)
        gx, gy = _uniform_positions(rng, count, x0, y0, size)
        accept_u = rng.uniform(size=count)
        grass_height = rng.uniform(*uc.grass_height, count)
        presence = rng.uniform(size=count)
        phase = rng.uniform(-0.5, 0.5, count)
        ok = accept_u < 0.5 * self._patch_probability(self.grass_patches, gx, gy)
        grass = Grass(
            gx[ok], gy[ok], height(gx[ok], gy[ok]), grass_height[ok], presence[ok], phase[ok]
        )

        # -- fallen logs already on the ground
        rng = make_rng(self.seed, STREAM_LOGS, i, j)
        count = rng.poisson(uc.log_density_per_ha * area_ha)
        lx, ly = _uniform_positions(rng, count, x0, y0, size)
        logs = Logs(
            lx,
            ly,
            rng.uniform(0.0, 2.0 * np.pi, count),
            rng.uniform(*uc.log_length, count),
            rng.uniform(*uc.log_diameter, count),
        )

        # -- rocks
        rng = make_rng(self.seed, STREAM_ROCKS, i, j)
        count = rng.poisson(uc.rock_density_per_ha * area_ha)
        rx, ry = _uniform_positions(rng, count, x0, y0, size)
        major = rng.uniform(*uc.rock_size, count) / 2.0
        axes = major[:, None] * np.stack(
            [np.ones(count), rng.uniform(0.5, 1.0, count), rng.uniform(0.35, 0.8, count)], 1
        )
        rocks = Rocks(rx, ry, height(rx, ry), axes, rng.uniform(0.0, 2.0 * np.pi, count))
        return TileLayout((i, j), trees, shrubs, saplings, grass, logs, rocks)

    @staticmethod
    def _inside_stems(x: np.ndarray, y: np.ndarray, trees: Trees, margin: float) -> np.ndarray:
        """Points closer than stem radius + margin to any stem base of the tile."""
        if len(trees) == 0 or x.shape[0] == 0:
            return np.zeros(x.shape[0], dtype=bool)
        d2 = (x[:, None] - trees.x[None]) ** 2 + (y[:, None] - trees.y[None]) ** 2
        return np.any(d2 < (trees.dbh[None] / 2.0 * 1.3 + margin) ** 2, axis=1)


def take(entity, mask):
    """The entries of a tile entity (arrays (n,) per field) where ``mask`` holds."""
    return type(entity)(
        **{f.name: getattr(entity, f.name)[mask] for f in dataclasses.fields(entity)}
    )
