"""Procedural forests: terrain, trees, understory and how they change over the months.

The world is unbounded and cut into square tiles (``scene.tile_size_m``). A tile's content is
drawn from its own random streams, seeded from ``(seed, tile index, stream)``, so any tile can
be built alone, in any order, and comes out bit for bit the same. Randomness is drawn for the
base world only; :func:`world_at` (a :class:`WorldState` for a month) derives the state at a
month from those draws deterministically: trees lost (fallen or removed), foliage density
and crown extent changed, shrubs grown and turned over, saplings born, grass cover changed.
Everything is in the world frame (metres, z up); months count from the first visit.
"""

from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from forestlpr_ros.sim import meshes
from forestlpr_ros.sim.config import SimConfig, TerrainConfig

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


class FourierField:
    """Sum of random plane waves: smooth, unbounded, cheap to evaluate anywhere.

    ``value(x, y)`` and ``gradient(x, y)`` for arrays of world coordinates (metres).
    """

    def __init__(
        self,
        rng: np.random.Generator,
        modes: int,
        wavelengths: tuple[float, float],
        amplitude_exponent: float = 1.0,
    ) -> None:
        low, high = np.log(wavelengths[0]), np.log(wavelengths[1])
        wavelength = np.exp(rng.uniform(low, high, modes))
        direction = rng.uniform(0.0, 2.0 * np.pi, modes)
        self.phase = rng.uniform(0.0, 2.0 * np.pi, modes)
        wavenumber = 2.0 * np.pi / wavelength
        self.kx = wavenumber * np.cos(direction)
        self.ky = wavenumber * np.sin(direction)
        self.amplitude = wavelength**amplitude_exponent

    def scale_to_std(self, std: float) -> None:
        """Scale so the field's standard deviation is ``std``."""
        current = math.sqrt(float(np.sum(self.amplitude**2)) / 2.0)
        self.amplitude = self.amplitude * (std / current if current > 0 else 0.0)

    def scale_to_slope_std(self, std: float) -> None:
        """Scale so each slope component (dz/dx, dz/dy) has standard deviation ``std``."""
        k2 = self.kx**2 + self.ky**2
        current = math.sqrt(float(np.sum(self.amplitude**2 * k2)) / 4.0)
        self.amplitude = self.amplitude * (std / current if current > 0 else 0.0)

    def value(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        arg = x[..., None] * self.kx + y[..., None] * self.ky + self.phase
        return (np.cos(arg) * self.amplitude).sum(axis=-1)

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        arg = x[..., None] * self.kx + y[..., None] * self.ky + self.phase
        s = -np.sin(arg) * self.amplitude
        return (s * self.kx).sum(axis=-1), (s * self.ky).sum(axis=-1)


class Terrain:
    """The ground: smooth relief + roughness on a lattice, piecewise linear in between.

    ``height(x, y)`` is exactly the surface the mesh of :meth:`mesh` shows; ``gradient`` is
    the smooth relief's slope (what a platform's attitude follows).
    """

    def __init__(self, config: TerrainConfig, seed: int) -> None:
        self.config = config
        self.seed = seed
        self.resolution = config.resolution_m
        rng = make_rng(seed, STREAM_TERRAIN)
        self.relief = FourierField(rng, config.relief_modes, config.relief_wavelength)
        # the 99.9th percentile of a Rayleigh slope magnitude is 3.72 sigma
        self.relief.scale_to_slope_std(math.tan(math.radians(config.max_slope_deg)) / 3.72)
        self.roughness = FourierField(rng, 24, config.roughness_wavelength)
        self.roughness.scale_to_std(config.roughness_m)

    def lattice_heights(self, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        """Heights at lattice points ``(ix * res, iy * res)`` (integer arrays)."""
        x = ix * self.resolution
        y = iy * self.resolution
        micro = (hash_uniform(self.seed, ix, iy, 17) - 0.5) * (
            self.config.micro_roughness_m * math.sqrt(12.0)
        )
        return self.relief.value(x, y) + self.roughness.value(x, y) + micro

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground height (m) under world points ``x``, ``y`` (any matching shapes)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        gx = x / self.resolution
        gy = y / self.resolution
        ix = np.floor(gx).astype(np.int64)
        iy = np.floor(gy).astype(np.int64)
        u = gx - ix
        v = gy - iy
        h00 = self.lattice_heights(ix, iy)
        h10 = self.lattice_heights(ix + 1, iy)
        h01 = self.lattice_heights(ix, iy + 1)
        h11 = self.lattice_heights(ix + 1, iy + 1)
        lower = u + v <= 1.0
        low = h00 + u * (h10 - h00) + v * (h01 - h00)
        high = h11 + (1.0 - u) * (h01 - h11) + (1.0 - v) * (h10 - h11)
        return np.where(lower, low, high)

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Slope (dz/dx, dz/dy) of the smooth relief (roughness left out)."""
        return self.relief.gradient(x, y)

    def mesh(self, x0: float, y0: float, x1: float, y1: float) -> meshes.Mesh:
        """The lattice-aligned height-field mesh covering [x0, x1] x [y0, y1]."""
        res = self.resolution
        ix = np.arange(math.floor(x0 / res + 1e-9), math.ceil(x1 / res - 1e-9) + 1)
        iy = np.arange(math.floor(y0 / res + 1e-9), math.ceil(y1 / res - 1e-9) + 1)
        gx, gy = np.meshgrid(ix, iy, indexing='ij')
        return meshes.grid(ix * res, iy * res, self.lattice_heights(gx, gy))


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


# ---------------------------------------------------------------------------------------------
# the world at a month


def _take(entity, mask):
    return type(entity)(
        **{f.name: getattr(entity, f.name)[mask] for f in dataclasses.fields(entity)}
    )


@dataclass
class Stems:
    """Trees as a stem map: base position (m), DBH (m), height (m), state (0 standing,
    1 fallen) — removed trees are left out."""

    x: np.ndarray
    y: np.ndarray
    dbh: np.ndarray
    height: np.ndarray
    state: np.ndarray


class WorldState:
    """The world at ``months`` months: tile meshes (cached), obstacles and the stem map."""

    def __init__(self, world: World, months: float) -> None:
        self.world = world
        self.months = months
        self.config = world.config
        self.terrain = world.terrain
        self._meshes: OrderedDict[tuple[int, int], meshes.TileMesh] = OrderedDict()
        self.meshes_built = 0

    # -- month state of the entities

    def _tree_states(self, trees: Trees) -> tuple[np.ndarray, np.ndarray]:
        """(standing, fallen) masks of a tile's trees at this month."""
        lost = trees.loss_month <= self.months
        return ~lost, lost & trees.falls

    def _shrub_scale(self, shrubs: Shrubs) -> np.ndarray:
        age = self.months - shrubs.birth_month
        growth = self.config.change.shrub_growth_per_year
        # a shrub grows from 40% of its size over ~3 years, then keeps growing slowly
        young = np.clip(0.4 + 0.6 * age / 36.0, 0.4, 1.0)
        older = 1.0 + growth * np.clip(self.months, 0, None) / 12.0
        return np.minimum(young * older, 1.8)

    def _sapling_height(self, saplings: Saplings) -> np.ndarray:
        age = self.months - saplings.birth_month
        return saplings.height * np.clip(0.3 + age / 60.0, 0.3, 1.2)

    def _foliage_keep(self, phase: np.ndarray) -> np.ndarray:
        """Fraction of the drawn leaf patches present at this month (per crown)."""
        change = self.config.change
        base = 1.0 / (1.0 + change.foliage_season_amplitude + 2.0 * change.foliage_growth_per_year)
        season = change.foliage_season_amplitude * np.sin(
            2.0 * np.pi * self.months / 12.0 + 2.0 * np.pi * phase
        )
        growth = change.foliage_growth_per_year * min(self.months, 24.0) / 12.0
        return np.clip(base * (1.0 + season + growth), 0.05, 1.0)

    def _grass_cover(self, phase: np.ndarray) -> np.ndarray:
        amplitude = self.config.change.grass_season_amplitude
        return np.clip(0.7 + amplitude * np.sin(2.0 * np.pi * (self.months / 12.0 + phase)), 0, 1)

    # -- queries

    def tile_reach(self, i: int, j: int) -> float:
        """How far (m) geometry anchored in tile (i, j) can reach outside its square."""
        layout = self.world.layout(i, j)
        reach = 1.0
        t = layout.trees
        if len(t):
            growth = 1.0 + self.config.change.crown_growth_per_year * self.months / 12.0
            standing = t.crown_radius * 1.15 * growth + 0.5 + t.height * (np.sin(t.lean) + 0.04)
            reach = max(
                reach, float(np.max(np.where(t.fork, standing + 0.4 * t.height, standing)))
            )
            fallen = self._tree_states(t)[1]
            if fallen.any():
                reach = max(reach, float(np.max(t.height[fallen])) + 1.0)
        if len(layout.shrubs):
            reach = max(reach, float(np.max(layout.shrubs.radius)) * 1.8 + 0.3)
        if len(layout.logs):
            reach = max(reach, float(np.max(layout.logs.length)) / 2.0 + 1.0)
        if len(layout.rocks):
            reach = max(reach, float(np.max(layout.rocks.size)) * 1.3)
        return reach

    def tiles_near(self, x: float, y: float, radius: float) -> list[tuple[int, int]]:
        """Tiles whose geometry can come within ``radius`` of (x, y), in a fixed order."""
        size = self.world.tile_size
        max_reach = self.world.max_reach_m
        i0, i1 = (
            math.floor((x - radius - max_reach) / size),
            math.floor((x + radius + max_reach) / size),
        )
        j0, j1 = (
            math.floor((y - radius - max_reach) / size),
            math.floor((y + radius + max_reach) / size),
        )
        found = []
        for i in range(i0, i1 + 1):
            dx = max(i * size - x, 0.0, x - (i + 1) * size)
            for j in range(j0, j1 + 1):
                dy = max(j * size - y, 0.0, y - (j + 1) * size)
                distance = math.hypot(dx, dy)
                if distance > radius + max_reach:
                    continue
                if distance <= radius or distance <= radius + self.tile_reach(i, j):
                    found.append((i, j))
        return found

    def tiles_in_box(
        self, x0: float, y0: float, x1: float, y1: float
    ) -> Iterator[tuple[int, int]]:
        size = self.world.tile_size
        for i in range(math.floor(x0 / size), math.floor(x1 / size) + 1):
            for j in range(math.floor(y0 / size), math.floor(y1 / size) + 1):
                yield i, j

    def stems(self, x0: float, y0: float, x1: float, y1: float) -> Stems:
        """The stem map inside a box (standing and fallen trees)."""
        parts = []
        for i, j in self.tiles_in_box(x0, y0, x1, y1):
            t = self.world.trees(i, j)
            standing, fallen = self._tree_states(t)
            present = standing | fallen
            inside = present & (t.x >= x0) & (t.x <= x1) & (t.y >= y0) & (t.y <= y1)
            parts.append(
                (t.x[inside], t.y[inside], t.dbh[inside], t.height[inside], fallen[inside] * 1)
            )
        if not parts:
            return Stems(*(np.zeros(0) for _ in range(5)))
        return Stems(*(np.concatenate([p[k] for p in parts]) for k in range(5)))

    def obstacles(
        self, x0: float, y0: float, x1: float, y1: float, min_shrub_height: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Things a platform goes around, in a box: centres (n, 2), radii (n,), hard (n,).

        Hard: standing stems and large rocks (never crossed). Soft: saplings and the cores of
        shrubs taller than ``min_shrub_height`` (avoided where there is room; lower ones are
        walked through).
        """
        centres, radii, hard = [], [], []

        def add(x, y, radius, is_hard):
            centres.append(np.stack([x, y], 1))
            radii.append(np.broadcast_to(radius, x.shape).astype(np.float64))
            hard.append(np.full(x.shape[0], is_hard))

        for i, j in self.tiles_in_box(x0 - 2, y0 - 2, x1 + 2, y1 + 2):
            layout = self.world.layout(i, j)
            t = layout.trees
            standing = self._tree_states(t)[0]
            add(t.x[standing], t.y[standing], t.dbh[standing] * 0.65, True)
            r = layout.rocks
            big = r.size[:, 2] > 0.15
            add(r.x[big], r.y[big], r.size[big, 0], True)
            s = layout.saplings
            alive = (s.birth_month <= self.months) & (s.death_month > self.months)
            add(s.x[alive], s.y[alive], np.full(int(alive.sum()), 0.1), False)
            sh = layout.shrubs
            scale = self._shrub_scale(sh)
            alive = (sh.birth_month <= self.months) & (sh.death_month > self.months)
            alive &= sh.height * scale > min_shrub_height
            add(sh.x[alive], sh.y[alive], sh.radius[alive] * scale[alive] * 0.5, False)
        return np.concatenate(centres), np.concatenate(radii), np.concatenate(hard)

    def mesh(self, i: int, j: int) -> meshes.TileMesh:
        """All triangles anchored in tile (i, j) at this month (cached, LRU)."""
        key = (int(i), int(j))
        mesh = self._meshes.get(key)
        if mesh is not None:
            self._meshes.move_to_end(key)
            return mesh
        mesh = self._build_mesh(*key)
        self.meshes_built += 1
        self._meshes[key] = mesh
        while len(self._meshes) > self.config.scene.cache_tiles:
            self._meshes.popitem(last=False)
        return mesh

    # -- geometry

    def _build_mesh(self, i: int, j: int) -> meshes.TileMesh:
        world = self.world
        size = world.tile_size
        layout = world.layout(i, j)
        builder = meshes.MeshBuilder()
        builder.add(
            self.terrain.mesh(i * size, j * size, (i + 1) * size, (j + 1) * size), meshes.GROUND
        )
        self._add_trees(builder, layout)
        self._add_shrubs(builder, layout)
        self._add_saplings(builder, layout)
        self._add_grass(builder, layout)
        self._add_logs(builder, layout)
        self._add_rocks(builder, layout)
        return builder.build(np.array([i * size, j * size, 0.0]))

    def _add_trees(self, builder: meshes.MeshBuilder, layout: TileLayout) -> None:
        t = layout.trees
        n = len(t)
        if n == 0:
            return
        tc = self.config.trees
        i, j = layout.index
        rng = make_rng(self.world.seed, STREAM_TREE_GEOMETRY, i, j)
        standing, fallen = self._tree_states(t)

        # stem axis p(f) = base + f H d + bend(f), f in [0, 1] along the stem
        lean_dir = np.stack(
            [np.sin(t.lean) * np.cos(t.lean_azimuth), np.sin(t.lean) * np.sin(t.lean_azimuth),
             np.cos(t.lean)], 1,
        )  # fmt: skip
        bend = rng.normal(0.0, 0.012, (n, 2, 2)) * t.height[:, None, None]  # (tree, mode, xy)
        base = np.stack([t.x, t.y, t.z - 0.1], 1)
        fractions = np.array([0.0, 0.04, 0.15, 0.35, 0.55, 0.75, 1.0])

        def axis_point(f: np.ndarray, k: np.ndarray) -> np.ndarray:
            """Stem axis at fractions f (m,) of trees k (m,) -> (m, 3)."""
            lateral = (
                np.sin(np.pi * f)[:, None] * bend[k, 0]
                + np.sin(2 * np.pi * f)[:, None] * bend[k, 1]
            )
            point = base[k] + (f * t.height[k])[:, None] * lean_dir[k]
            point[:, :2] += lateral
            return point

        def stem_radius(h: np.ndarray, k: np.ndarray) -> np.ndarray:
            """Stem radius at height h (m above base) of trees k (taper through DBH)."""
            height = t.height[k]
            rel = np.clip((height - h) / (height - BREAST_HEIGHT_M), 0.0, None)
            radius = t.dbh[k] / 2.0 * rel**0.85
            flare = 1.0 + 0.3 * np.clip(1.0 - h / 0.8, 0.0, 1.0)
            return np.maximum(radius * flare, 0.012)

        anchored = np.flatnonzero(t.at_breast_height)
        if anchored.size:
            # move the base so the stem crosses (x, y) where its diameter is the DBH
            crossing = axis_point(BREAST_HEIGHT_M / t.height[anchored], anchored)
            base[anchored, :2] -= crossing[:, :2] - base[anchored, :2]

        trees_idx = np.repeat(np.arange(n), fractions.size)
        f_all = np.tile(fractions, n)
        nodes = axis_point(f_all, trees_idx).reshape(n, fractions.size, 3)
        radii = stem_radius(f_all * t.height[trees_idx], trees_idx).reshape(n, fractions.size)

        # fallen stems lie along their fall azimuth on the ground
        if fallen.any():
            k = np.flatnonzero(fallen)
            along = fractions[None, :] * t.height[k, None]
            fx = t.x[k, None] + along * np.cos(t.fall_azimuth[k])[:, None]
            fy = t.y[k, None] + along * np.sin(t.fall_azimuth[k])[:, None]
            fz = self.terrain.height(fx, fy) + 0.8 * radii[k]
            nodes[k] = np.stack([fx, fy, fz], -1)
        present = standing | fallen
        builder.add(meshes.tubes(nodes[present], radii[present], tc.stem_sides), meshes.STEM)

        # forks: a second leader from the fork point
        k = np.flatnonzero(t.fork)
        lead_f = np.array([0.0, 0.5, 1.0])
        fork_tilt = rng.uniform(0.25, 0.45, n)
        if k.size:
            start = axis_point(t.fork_fraction[k], k)
            length = t.height[k] * (1.0 - t.fork_fraction[k]) * 0.9
            direction = np.stack(
                [np.sin(fork_tilt[k]) * np.cos(t.fork_azimuth[k]),
                 np.sin(fork_tilt[k]) * np.sin(t.fork_azimuth[k]), np.cos(fork_tilt[k])], 1,
            )  # fmt: skip
            lead_nodes = (
                start[:, None, :]
                + (lead_f[None, :, None] * length[:, None, None]) * (direction[:, None, :])
            )
            r0 = 0.7 * stem_radius(t.fork_fraction[k] * t.height[k], k)
            lead_radii = np.maximum(r0[:, None] * (1.0 - 0.9 * lead_f[None, :]), 0.01)
            ok = standing[k]
            builder.add(meshes.tubes(lead_nodes[ok], lead_radii[ok], 6), meshes.STEM)

        # live branches in the crown
        crown_depth = t.height - t.crown_base
        counts = np.minimum(
            rng.poisson(tc.branches_per_tree * np.clip(t.height / 20.0, 0.5, 1.5)), 40
        )
        total = int(counts.sum())
        owner = np.repeat(np.arange(n), counts)
        first_branch = np.concatenate([[0], np.cumsum(counts)[:-1]])
        h_frac = rng.uniform(0.0, 0.95, total)
        azimuth = rng.uniform(0.0, 2.0 * np.pi, total)
        elevation_u = rng.uniform(size=total)
        length_u = rng.uniform(size=total)
        droop = rng.uniform(0.0, 0.12, total)
        growth = 1.0 + self.config.change.crown_growth_per_year * self.months / 12.0
        is_conifer = t.conifer[owner]
        h = t.crown_base[owner] + h_frac * crown_depth[owner]
        elevation = np.where(
            is_conifer,
            np.radians(-25.0 + 30.0 * elevation_u),
            np.radians(20.0 + 40.0 * elevation_u),
        )
        cone_radius = t.crown_radius[owner] * (1.0 - h_frac)
        length = growth * np.where(
            is_conifer,
            cone_radius * (0.7 + 0.35 * length_u) + 0.3,
            t.crown_radius[owner] * (0.5 + 0.5 * length_u),
        )
        branch_dir = np.stack(
            [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
             np.sin(elevation)], 1,
        )  # fmt: skip
        branch_base = axis_point(h / t.height[owner], owner)
        branch_tip = branch_base + length[:, None] * branch_dir
        middle = 0.5 * (branch_base + branch_tip)
        middle[:, 2] -= droop * length
        branch_nodes = np.stack([branch_base, middle, branch_tip], 1)
        r_base = np.clip(0.35 * stem_radius(h, owner), 0.015, 0.15)
        branch_radii = np.stack([r_base, 0.55 * r_base, np.maximum(0.2 * r_base, 0.006)], 1)
        alive = standing[owner]
        builder.add(meshes.tubes(branch_nodes[alive], branch_radii[alive], 4), meshes.BRANCH)

        # dead lower branches (mostly conifers): twigs between 1.5 m and the crown base
        dead_counts = rng.poisson(
            tc.dead_branches_per_tree
            * np.where(t.conifer, 2.0, 0.5)
            * np.clip(t.crown_base / 8.0, 0.2, 2.0)
        )
        dead_owner = np.repeat(np.arange(n), dead_counts)
        dead_total = dead_owner.shape[0]
        dh = 1.5 + rng.uniform(size=dead_total) * np.maximum(t.crown_base[dead_owner] - 1.5, 0.3)
        daz = rng.uniform(0.0, 2.0 * np.pi, dead_total)
        del_ = np.radians(rng.uniform(-20.0, 10.0, dead_total))
        dlen = rng.uniform(0.3, 1.3, dead_total)
        drad = rng.uniform(0.01, 0.03, dead_total)
        ok = standing[dead_owner]
        if ok.any():
            d_base = axis_point(dh / t.height[dead_owner], dead_owner)
            d_dir = np.stack(
                [np.cos(del_) * np.cos(daz), np.cos(del_) * np.sin(daz), np.sin(del_)], 1
            )
            d_nodes = np.stack([d_base, d_base + dlen[:, None] * d_dir], 1)
            d_radii = np.stack([drad, 0.4 * drad], 1)
            builder.add(meshes.tubes(d_nodes[ok], d_radii[ok], 3), meshes.BRANCH)

        # foliage: leaf patches in the crown envelope and clumped at branches
        crown_volume = np.where(
            t.conifer,
            np.pi * t.crown_radius**2 * crown_depth / 3.0,
            4.0 / 3.0 * np.pi * t.crown_radius**2 * crown_depth / 2.0,
        )
        base_keep = 1.0 / (
            1.0
            + self.config.change.foliage_season_amplitude
            + 2.0 * self.config.change.foliage_growth_per_year
        )
        leaf_counts = np.minimum(
            rng.poisson(tc.foliage_density * crown_volume / base_keep), tc.max_leaves_per_tree
        )
        owner_l = np.repeat(np.arange(n), leaf_counts)
        total = owner_l.shape[0]
        u = rng.uniform(size=(total, 3))
        clumped = rng.uniform(size=total) < tc.clumped_foliage_fraction
        branch_pick = rng.uniform(size=total)
        spread = rng.standard_normal((total, 3))
        normals = meshes.random_unit_vectors(rng, total)
        spins = rng.uniform(0.0, 2.0 * np.pi, total)
        sizes = tc.leaf_size_m * rng.uniform(0.7, 1.3, total)
        keep_u = rng.uniform(size=total)

        crown_radius = t.crown_radius[owner_l] * growth
        depth = crown_depth[owner_l]
        conifer_l = t.conifer[owner_l]
        # conifer: cone from the crown base to the top, denser outside
        q = 1.0 - (1.0 - u[:, 0]) ** (1.0 / 3.0)
        ring = crown_radius * (1.0 - q) * u[:, 1] ** 0.35
        angle = 2.0 * np.pi * u[:, 2]
        cone = np.stack([ring * np.cos(angle), ring * np.sin(angle), q * depth], 1)
        cone_origin = t.crown_base[owner_l]
        # broadleaf: ellipsoid shell around the crown centre
        direction = meshes.random_unit_vectors(rng, total)
        shell = u[:, 0] ** 0.25
        ellipsoid = (
            direction * shell[:, None] * np.stack([crown_radius, crown_radius, depth / 2.0], 1)
        )
        ellipsoid_origin = t.crown_base[owner_l] + depth / 2.0
        centre_height = np.where(conifer_l, cone_origin, ellipsoid_origin)
        offset = np.where(conifer_l[:, None], cone, ellipsoid)
        axis = axis_point(np.clip(centre_height / t.height[owner_l], 0, 1), owner_l)
        positions = axis + offset
        # clumped patches hang around their tree's branches (broadleaf: at the tips)
        has_branch = counts[owner_l] > 0
        use_clump = clumped & has_branch
        if use_clump.any():
            last = np.maximum(counts[owner_l] - 1, 0)
            pick = first_branch[owner_l] + np.minimum(
                (branch_pick * counts[owner_l]).astype(np.int64), last
            )
            pick = np.minimum(pick, branch_tip.shape[0] - 1)
            along = np.where(conifer_l, 0.3 + 0.7 * u[:, 1], 0.85 + 0.15 * u[:, 1])
            anchor = branch_base[pick] + along[:, None] * (branch_tip[pick] - branch_base[pick])
            sigma = np.where(conifer_l, 0.25, 0.12 * crown_radius + 0.2)
            clump_pos = anchor + spread * sigma[:, None]
            positions = np.where(use_clump[:, None], clump_pos, positions)
        keep = standing[owner_l] & (keep_u < self._foliage_keep(t.foliage_phase)[owner_l])
        builder.add(
            meshes.leaves(positions[keep], normals[keep], sizes[keep], spins[keep]), meshes.FOLIAGE
        )

    def _add_shrubs(self, builder: meshes.MeshBuilder, layout: TileLayout) -> None:
        s = layout.shrubs
        n = len(s)
        if n == 0:
            return
        uc = self.config.understory
        i, j = layout.index
        rng = make_rng(self.world.seed, STREAM_SHRUB_GEOMETRY, i, j)
        volume = 4.0 / 3.0 * np.pi * s.radius**2 * s.height / 2.0
        counts = np.minimum(rng.poisson(uc.shrub_leaf_density * volume), uc.max_leaves_per_shrub)
        owner = np.repeat(np.arange(n), counts)
        total = owner.shape[0]
        direction = meshes.random_unit_vectors(rng, total)
        shell = rng.uniform(size=total) ** 0.3
        normals = meshes.random_unit_vectors(rng, total)
        spins = rng.uniform(0.0, 2.0 * np.pi, total)
        sizes = uc.shrub_leaf_size_m * rng.uniform(0.7, 1.3, total)
        keep_u = rng.uniform(size=total)
        scale = self._shrub_scale(s)[owner]
        alive = (s.birth_month <= self.months) & (s.death_month > self.months)
        semi = (
            np.stack([s.radius[owner], s.radius[owner], s.height[owner] / 2.0], 1) * scale[:, None]
        )
        centre = np.stack([s.x[owner], s.y[owner], s.z[owner] + semi[:, 2] * 0.9], 1)
        positions = centre + direction * shell[:, None] * semi
        keep = alive[owner] & (keep_u < 0.85 + 0.15 * np.sin(2 * np.pi * self.months / 12.0))
        builder.add(
            meshes.leaves(positions[keep], normals[keep], sizes[keep], spins[keep]), meshes.SHRUB
        )

    def _add_saplings(self, builder: meshes.MeshBuilder, layout: TileLayout) -> None:
        s = layout.saplings
        n = len(s)
        if n == 0:
            return
        i, j = layout.index
        rng = make_rng(self.world.seed, STREAM_SAPLING_GEOMETRY, i, j)
        height = self._sapling_height(s)
        tilt = rng.normal(0.0, 0.05, (n, 2))
        alive = (s.birth_month <= self.months) & (s.death_month > self.months)
        f = np.array([0.0, 0.5, 1.0])
        nodes = (
            np.stack([s.x, s.y, s.z - 0.05], 1)[:, None, :]
            + f[None, :, None]
            * np.concatenate([tilt * height[:, None], height[:, None]], 1)[:, None, :]
        )
        radii = np.maximum(s.dbh[:, None] / 2.0 * (1.0 - 0.85 * f[None, :]), 0.004)
        builder.add(meshes.tubes(nodes[alive], radii[alive], 4), meshes.SAPLING)
        counts = (40 + 70 * s.height).astype(np.int64)  # final size: draws month-independent
        owner = np.repeat(np.arange(n), counts)
        total = owner.shape[0]
        direction = meshes.random_unit_vectors(rng, total)
        shell = rng.uniform(size=total) ** 0.4
        normals = meshes.random_unit_vectors(rng, total)
        spins = rng.uniform(0.0, 2.0 * np.pi, total)
        sizes = rng.uniform(0.08, 0.16, total)
        h = height[owner]
        semi = np.stack([0.25 * h, 0.25 * h, 0.3 * h], 1)
        top = nodes[owner, 2] + np.array([0.0, 0.0, -0.3]) * h[:, None]
        positions = top + direction * shell[:, None] * semi
        keep = alive[owner]
        builder.add(
            meshes.leaves(positions[keep], normals[keep], sizes[keep], spins[keep]), meshes.SAPLING
        )

    def _add_grass(self, builder: meshes.MeshBuilder, layout: TileLayout) -> None:
        g = layout.grass
        n = len(g)
        if n == 0:
            return
        blades_per_tuft = self.config.understory.grass_blades
        i, j = layout.index
        rng = make_rng(self.world.seed, STREAM_GRASS_GEOMETRY, i, j)
        total = n * blades_per_tuft
        owner = np.repeat(np.arange(n), blades_per_tuft)
        offset = rng.normal(0.0, 0.08, (total, 2))
        lean = rng.normal(0.0, 0.25, (total, 2))
        height_u = rng.uniform(0.6, 1.0, total)
        widths = rng.uniform(0.03, 0.07, total)
        side_angle = rng.uniform(0.0, np.pi, total)
        cover = self._grass_cover(g.phase)
        present = (g.presence < cover)[owner]
        season = 0.8 + 0.2 * cover[owner]
        h = g.height[owner] * height_u * season
        bases = np.stack(
            [g.x[owner] + offset[:, 0], g.y[owner] + offset[:, 1], g.z[owner] - 0.03], 1
        )
        tips = bases + np.concatenate([lean * h[:, None], h[:, None]], 1)
        sides = np.stack([np.cos(side_angle), np.sin(side_angle), np.zeros(total)], 1)
        builder.add(
            meshes.blades(bases[present], tips[present], widths[present], sides[present]),
            meshes.GRASS,
        )

    def _add_logs(self, builder: meshes.MeshBuilder, layout: TileLayout) -> None:
        lg = layout.logs
        if len(lg) == 0:
            return
        f = np.linspace(-0.5, 0.5, 4)
        along = f[None, :] * lg.length[:, None]
        x = lg.x[:, None] + along * np.cos(lg.azimuth)[:, None]
        y = lg.y[:, None] + along * np.sin(lg.azimuth)[:, None]
        radius = lg.diameter / 2.0
        z = self.terrain.height(x, y) + 0.7 * radius[:, None]
        radii = np.repeat(radius[:, None], f.size, axis=1) * (1.0 - 0.2 * (f[None, :] + 0.5))
        builder.add(meshes.tubes(np.stack([x, y, z], -1), radii, 6), meshes.LOG)

    def _add_rocks(self, builder: meshes.MeshBuilder, layout: TileLayout) -> None:
        r = layout.rocks
        n = len(r)
        if n == 0:
            return
        i, j = layout.index
        rng = make_rng(self.world.seed, STREAM_ROCK_GEOMETRY, i, j)
        bumps = rng.uniform(0.8, 1.2, (n, 42))
        centres = np.stack([r.x, r.y, r.z - 0.3 * r.size[:, 2]], 1)
        builder.add(meshes.blobs(centres, r.size, r.yaw, bumps), meshes.ROCK)


def world_at(config: SimConfig, seed: int, months: float) -> WorldState:
    """The world of ``(config, seed)`` as it is ``months`` months after the first visit."""
    return World(config, seed).at(months)


__all__ = [
    'Stems',
    'Terrain',
    'TileLayout',
    'World',
    'WorldState',
    'hash_uniform',
    'make_rng',
    'world_at',
    'zigzag',
]
