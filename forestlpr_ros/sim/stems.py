"""A real forest's inventory in the simulator: a stem map read, checked and planted.

A stem map is a CSV file (a header line, then one tree per line; ``#`` lines are comments)
with at least the columns ``x``, ``y`` (metres, the world frame of the trajectory or route)
and ``dbh`` (diameter at breast height, metres), optionally ``height`` (m), ``kind`` or
``species`` (conifer / broadleaf), ``lean_deg`` and ``lean_azimuth_deg`` (the direction the
stem leans towards, counter-clockwise from +x). Other columns are ignored; empty optional
cells mean "not measured". Trees stand exactly there: the stem crosses ``(x, y)`` at breast
height (1.3 m along the stem) with diameter ``dbh``. What the file does not give is drawn
from the preset's allometry, and the understorey, logs, rocks and terrain stay procedural,
kept clear of the given trunks (:class:`StemMapWorld`).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from forestlpr_ros.errors import BadDataset
from forestlpr_ros.sim.config import SimConfig
from forestlpr_ros.sim.world import (
    BREAST_HEIGHT_M,
    STREAM_STEM_MAP_TREES,
    KnownTraits,
    TileLayout,
    Trees,
    World,
    _take,
    grow_trees,
    make_rng,
)

REQUIRED_COLUMNS = ('x', 'y', 'dbh')
NUMERIC_COLUMNS = ('x', 'y', 'dbh', 'height', 'lean_deg', 'lean_azimuth_deg')
KIND_COLUMNS = ('kind', 'species')  # the first present is read
MAX_DBH_M = 3.0
MAX_HEIGHT_M = 120.0
MAX_LEAN_DEG = 45.0
KIND_WORDS = {
    'conifer': 1.0,
    'coniferous': 1.0,
    'needleleaf': 1.0,
    'softwood': 1.0,
    'broadleaf': 0.0,
    'broadleaved': 0.0,
    'deciduous': 0.0,
    'hardwood': 0.0,
}
DELIMITERS = (',', ';', '\t')
# how much wider than its DBH a trunk is kept clear (the root flare)
FLARE = 1.3


@dataclass(frozen=True, eq=False)
class StemMap:
    """Trees of an inventory, one entry per tree in file order (arrays (n,)).

    ``height`` (m), ``conifer`` (1.0 / 0.0), ``lean`` and ``lean_azimuth`` (radians) are NaN
    where the file does not give them; ``lines`` are the trees' line numbers in the file.
    """

    x: np.ndarray
    y: np.ndarray
    dbh: np.ndarray
    height: np.ndarray
    conifer: np.ndarray
    lean: np.ndarray
    lean_azimuth: np.ndarray
    lines: np.ndarray
    source: str
    digest: str

    def __len__(self) -> int:
        return int(self.x.shape[0])

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1): the box the trunks stand in."""
        return (
            float(self.x.min()),
            float(self.y.min()),
            float(self.x.max()),
            float(self.y.max()),
        )

    @property
    def area_ha(self) -> float:
        x0, y0, x1, y1 = self.extent
        return (x1 - x0) * (y1 - y0) / 1e4

    def describe(self) -> str:
        x0, y0, x1, y1 = self.extent
        return (
            f'{len(self)} stems over x [{x0:.1f}, {x1:.1f}] y [{y0:.1f}, {y1:.1f}] m '
            f'({self.area_ha:.2f} ha)'
        )


class _Problem(Exception):
    """A bad cell, raised while parsing and turned into one located line."""


def _place(source: str, row: int, line: int, column: str) -> str:
    return f'stem map {source!r}, row {row} (line {line}), column {column!r}'


def _number(text: str, column: str) -> float:
    text = text.strip()
    if not text:
        return math.nan
    try:
        value = float(text)
    except ValueError:
        raise _Problem(f'{text!r} is not a number') from None
    if not math.isfinite(value):
        raise _Problem(f'{text!r} is not a finite number')
    return value


def _check_value(column: str, value: float) -> None:
    if column == 'dbh':
        if value <= 0:
            raise _Problem(f'dbh must be > 0 m, got {value:g}')
        if value > MAX_DBH_M:
            raise _Problem(
                f'dbh {value:g} m is absurd (> {MAX_DBH_M:g} m; centimetres instead of metres?)'
            )
    elif column == 'height' and not BREAST_HEIGHT_M < value <= MAX_HEIGHT_M:
        raise _Problem(
            f'height must be above breast height ({BREAST_HEIGHT_M} m) and at most '
            f'{MAX_HEIGHT_M:g} m, got {value:g}'
        )
    elif column == 'lean_deg' and not 0.0 <= value <= MAX_LEAN_DEG:
        raise _Problem(f'lean_deg must be in [0, {MAX_LEAN_DEG:g}], got {value:g}')


def _kind(text: str) -> float:
    word = text.strip().lower()
    if not word:
        return math.nan
    try:
        return KIND_WORDS[word]
    except KeyError:
        raise _Problem(
            f'{text.strip()!r} is neither conifer nor broadleaf (known words: '
            f'{", ".join(sorted(KIND_WORDS))})'
        ) from None


def _header(source: str, text: str, line: int) -> tuple[str, dict[str, int]]:
    """The delimiter and the column positions of a header line."""
    candidates = {
        delimiter: [name.strip().lower() for name in next(csv.reader([text], delimiter=delimiter))]
        for delimiter in DELIMITERS
    }
    found = [d for d, names in candidates.items() if all(n in names for n in REQUIRED_COLUMNS)]
    if not found:
        names = max(candidates.values(), key=len)
        missing = [name for name in REQUIRED_COLUMNS if name not in names]
        raise BadDataset(
            f'stem map {source!r}, line {line}: the header has no column '
            f'{" or ".join(repr(m) for m in missing)} (it names {", ".join(names)}; '
            f'{", ".join(REQUIRED_COLUMNS)} are required)'
        )
    delimiter = found[0]
    positions: dict[str, int] = {}
    for index, name in enumerate(candidates[delimiter]):
        if name in positions and name in NUMERIC_COLUMNS + KIND_COLUMNS:
            raise BadDataset(f'stem map {source!r}, line {line}: column {name!r} appears twice')
        positions.setdefault(name, index)
    return delimiter, positions


def read_stem_map(path: str | os.PathLike) -> StemMap:
    """Read and check a stem map CSV; bad content raises one :class:`BadDataset` line that
    names the row and column (missing column, non-numeric value, dbh <= 0 or > 3 m, height,
    lean, unknown kind, trunks overlapping)."""
    path = Path(path)
    source = str(path)
    try:
        raw = path.read_bytes()
        text = raw.decode('utf-8-sig')
    except (OSError, UnicodeDecodeError) as err:
        raise BadDataset(f'cannot read stem map {source!r}: {err}') from err
    numbered = [
        (number, line)
        for number, line in enumerate(text.splitlines(), start=1)
        if line.strip() and not line.lstrip().startswith('#')
    ]
    if not numbered:
        raise BadDataset(f'stem map {source!r} is empty (a header naming x, y, dbh is needed)')
    header_line, header_text = numbered[0]
    delimiter, positions = _header(source, header_text, header_line)
    numeric = [(name, positions[name]) for name in NUMERIC_COLUMNS if name in positions]
    kind_column = next((name for name in KIND_COLUMNS if name in positions), None)
    data_lines = [number for number, _ in numbered[1:]]
    values = {name: [] for name, _ in numeric}
    kinds: list[float] = []
    reader = csv.reader((line for _, line in numbered[1:]), delimiter=delimiter)
    row = 0
    for row, cells in enumerate(reader, start=1):
        line = data_lines[reader.line_num - 1]
        column = ''
        try:
            for column, index in numeric:
                if index >= len(cells) and column in REQUIRED_COLUMNS:
                    raise _Problem(
                        f'missing (the row has {len(cells)} values, the header '
                        f'{len(positions)} columns)'
                    )
                value = _number(cells[index], column) if index < len(cells) else math.nan
                if math.isnan(value):
                    if column in REQUIRED_COLUMNS:
                        raise _Problem('is empty')
                else:
                    _check_value(column, value)
                values[column].append(value)
            if kind_column is not None:
                column = kind_column
                index = positions[kind_column]
                kinds.append(_kind(cells[index]) if index < len(cells) else math.nan)
        except _Problem as problem:
            raise BadDataset(f'{_place(source, row, line, column)}: {problem}') from None
    if row == 0:
        raise BadDataset(f'stem map {source!r} has a header but no trees')
    arrays = {name: np.asarray(v, dtype=np.float64) for name, v in values.items()}
    count = row
    unknown = np.full(count, np.nan)
    lines = np.asarray(data_lines[:count], dtype=np.int64)
    if reader.line_num != count:
        # a quoted cell spanning lines: line numbers would drift, so do not claim them
        lines = np.full(count, -1, dtype=np.int64)
    stem_map = StemMap(
        x=arrays['x'],
        y=arrays['y'],
        dbh=arrays['dbh'],
        height=arrays.get('height', unknown),
        conifer=np.asarray(kinds, dtype=np.float64) if kind_column else unknown,
        lean=np.radians(arrays.get('lean_deg', unknown)),
        lean_azimuth=np.radians(arrays.get('lean_azimuth_deg', unknown)),
        lines=lines,
        source=source,
        digest=hashlib.sha256(raw).hexdigest(),
    )
    _check_overlaps(stem_map)
    return stem_map


def _check_overlaps(stem_map: StemMap) -> None:
    """Two trunks closer than their radii are one tree entered twice (or a typo)."""
    from scipy.spatial import cKDTree

    if len(stem_map) < 2:
        return
    xy = np.stack([stem_map.x, stem_map.y], 1)
    pairs = cKDTree(xy).query_pairs(float(stem_map.dbh.max()), output_type='ndarray')
    if pairs.shape[0] == 0:
        return
    first, second = pairs.min(axis=1), pairs.max(axis=1)
    distance = np.linalg.norm(xy[first] - xy[second], axis=1)
    reach = (stem_map.dbh[first] + stem_map.dbh[second]) / 2.0
    bad = np.flatnonzero(distance < reach)
    if bad.size == 0:
        return
    k = bad[np.lexsort((first[bad], second[bad]))[0]]  # the earliest row that overlaps
    a, b = int(first[k]), int(second[k])
    line_a, line_b = int(stem_map.lines[a]), int(stem_map.lines[b])
    raise BadDataset(
        f'stem map {stem_map.source!r}, row {b + 1} (line {line_b}), columns x, y: its trunk '
        f'at ({stem_map.x[b]:g}, {stem_map.y[b]:g}) is {distance[k]:.3f} m from the trunk of '
        f'row {a + 1} (line {line_a}) at ({stem_map.x[a]:g}, {stem_map.y[a]:g}), closer than '
        f'their radii ({reach[k]:.3f} m): the same tree twice?'
    )


def load_stem_map(stems: str | os.PathLike | StemMap) -> StemMap:
    return stems if isinstance(stems, StemMap) else read_stem_map(stems)


class StemMapWorld(World):
    """A world whose overstorey is a stem map; terrain and understorey stay procedural.

    Shrubs, saplings, grass, logs and rocks are drawn as in a procedural world, then those
    that would stand in or lie across a given trunk are left out. Trees change over the
    months as procedural ones do (foliage, crowns, loss and fall).
    """

    def __init__(self, config: SimConfig, seed: int, stem_map: StemMap) -> None:
        super().__init__(config, seed)
        self.stem_map = stem_map
        tile_i = np.floor(stem_map.x / self.tile_size).astype(np.int64)
        tile_j = np.floor(stem_map.y / self.tile_size).astype(np.int64)
        order = np.lexsort((np.arange(len(stem_map)), tile_j, tile_i))
        keys = np.stack([tile_i[order], tile_j[order]], 1)
        starts = np.flatnonzero(np.r_[True, np.any(keys[1:] != keys[:-1], axis=1)])
        ends = np.r_[starts[1:], order.shape[0]]
        self._order = order
        self._tile_stems = {
            (int(keys[s, 0]), int(keys[s, 1])): (int(s), int(e)) for s, e in zip(starts, ends)
        }
        heights = stem_map.height[np.isfinite(stem_map.height)]
        tallest = max(float(heights.max()) if heights.size else 0.0, config.trees.height_range[1])
        self.max_reach_m = max(self.max_reach_m, tallest + 2.0)
        understory = config.understory
        self._clearance_reach = (
            max(understory.log_length[1] / 2.0, understory.rock_size[1])
            + FLARE * float(stem_map.dbh.max()) / 2.0
            + 1.0
        )

    def _stems_in(self, i: int, j: int) -> np.ndarray:
        start, end = self._tile_stems.get((int(i), int(j)), (0, 0))
        return self._order[start:end]

    def _stems_in_box(self, x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
        size = self.tile_size
        parts = [
            self._stems_in(i, j)
            for i in range(math.floor(x0 / size), math.floor(x1 / size) + 1)
            for j in range(math.floor(y0 / size), math.floor(y1 / size) + 1)
        ]
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)

    def _tree_layout(self, i: int, j: int) -> Trees:
        k = self._stems_in(i, j)
        s = self.stem_map
        x, y = s.x[k], s.y[k]
        known = KnownTraits(s.height[k], s.conifer[k], s.lean[k], s.lean_azimuth[k])
        rng = make_rng(self.seed, STREAM_STEM_MAP_TREES, i, j)
        z = self.terrain.height(x, y)
        return grow_trees(rng, self.config, x, y, z, s.dbh[k], known, at_breast_height=True)

    def trees(self, i: int, j: int) -> Trees:
        layout = self._layouts.get((int(i), int(j)))
        return layout.trees if layout is not None else self._tree_layout(i, j)

    def _make_layout(self, i: int, j: int) -> TileLayout:
        layout = super()._make_layout(i, j)
        size, reach = self.tile_size, self._clearance_reach
        k = self._stems_in_box(
            i * size - reach, j * size - reach, (i + 1) * size + reach, (j + 1) * size + reach
        )
        trunk_x, trunk_y = self.stem_map.x[k], self.stem_map.y[k]
        trunk_radius = FLARE * self.stem_map.dbh[k] / 2.0

        def clear(x: np.ndarray, y: np.ndarray, margin: np.ndarray | float) -> np.ndarray:
            """Which points keep ``margin`` (scalar or per point) from every trunk."""
            if k.size == 0 or x.shape[0] == 0:
                return np.ones(x.shape[0], dtype=bool)
            d2 = (x[:, None] - trunk_x[None]) ** 2 + (y[:, None] - trunk_y[None]) ** 2
            limit = trunk_radius[None] + np.asarray(margin, dtype=np.float64).reshape(-1, 1)
            return ~np.any(d2 < limit**2, axis=1)

        logs = layout.logs
        keep_logs = np.ones(len(logs), dtype=bool)
        if k.size and len(logs):
            # distance from each trunk to each log's axis (a segment on the ground)
            half = logs.length[:, None] / 2.0
            ux, uy = np.cos(logs.azimuth)[:, None], np.sin(logs.azimuth)[:, None]
            dx, dy = trunk_x[None] - logs.x[:, None], trunk_y[None] - logs.y[:, None]
            along = np.clip(dx * ux + dy * uy, -half, half)
            gap = np.hypot(dx - along * ux, dy - along * uy)
            limit = trunk_radius[None] + logs.diameter[:, None] / 2.0 + 0.05
            keep_logs = ~np.any(gap < limit, axis=1)
        rocks, shrubs, saplings, grass = layout.rocks, layout.shrubs, layout.saplings, layout.grass
        return dataclasses.replace(
            layout,
            shrubs=_take(shrubs, clear(shrubs.x, shrubs.y, 0.1)),
            saplings=_take(saplings, clear(saplings.x, saplings.y, 0.2)),
            grass=_take(grass, clear(grass.x, grass.y, 0.1)),
            logs=_take(logs, keep_logs),
            rocks=_take(rocks, clear(rocks.x, rocks.y, rocks.size[:, 0] + 0.05)),
        )


def make_world(config: SimConfig, seed: int, stems: str | os.PathLike | StemMap | None) -> World:
    """A procedural :class:`World`, or a :class:`StemMapWorld` when a stem map is given."""
    if stems is None:
        return World(config, seed)
    return StemMapWorld(config, seed, load_stem_map(stems))


__all__ = [
    'MAX_DBH_M',
    'REQUIRED_COLUMNS',
    'StemMap',
    'StemMapWorld',
    'load_stem_map',
    'make_world',
    'read_stem_map',
]
