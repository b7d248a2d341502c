"""The one typed configuration of forestlpr_ros, a section per stage.

Defaults are the paper's (Shen et al., CVPR 2025). The YAML file, ROS parameters (dotted
names such as ``preprocess.csf.cloth_resolution``) and CLI ``--set key=value`` overrides all
map onto these dataclasses; unknown keys and wrong types raise :class:`BadConfig`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml

from forestlpr_ros.errors import BadConfig

T = TypeVar('T')


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise BadConfig(message)


@dataclass
class DenoiseConfig:
    """Statistical outlier removal: drop points far from their neighbours.

    A point goes when its mean distance to its ``neighbors`` nearest points exceeds the
    cloud's mean + ``std_ratio`` * std. ``method='statistical'``: exact (KD-tree, slow);
    ``method='voxel'``: that distance estimated from point counts in 3x3x3 blocks of
    ``voxel_size`` cells (fast; see preprocessing/denoise.py).
    """

    enabled: bool = True
    neighbors: int = 8
    std_ratio: float = 3.0
    method: Literal['voxel', 'statistical'] = 'voxel'
    voxel_size: float = 0.5

    def __post_init__(self) -> None:
        _check(self.neighbors >= 1, f'denoise.neighbors must be >= 1, got {self.neighbors!r}')
        _check(self.std_ratio > 0, f'denoise.std_ratio must be > 0, got {self.std_ratio!r}')
        _check(self.voxel_size > 0, f'denoise.voxel_size must be > 0, got {self.voxel_size!r}')


@dataclass
class CSFConfig:
    """Cloth ground segmentation (CSF's settings, paper resolution).

    ``method='grid'`` (default): the cloth settled as whole-array operations on the grid of
    lowest points (preprocessing/cloth.py, a few ms); ``grid_lift`` is how far it may rise
    per node spacing squared (stiffness: smaller spans trunks and shrubs more stiffly).
    ``method='library'``: the CSF library's own simulation (the paper's; ~250 ms), kept as
    the reference; ``candidates`` and ``threads`` apply to it only.
    """

    method: Literal['grid', 'library'] = 'grid'
    grid_lift: float = 0.005
    cloth_resolution: float = 0.3
    rigidness: int = 3
    time_step: float = 0.65
    class_threshold: float = 0.5
    iterations: int = 500
    slope_smooth: bool = True
    # 'lowest': CSF on the lowest point of each cloth cell, then every point classified against
    # that cloth; 'all': CSF on every point (see preprocessing/ground.py for the difference).
    candidates: Literal['lowest', 'all'] = 'lowest'
    # OpenMP threads inside CSF: 1 is deterministic and immune to spin-wait contention.
    threads: int = 1

    def __post_init__(self) -> None:
        _check(
            self.method in ('grid', 'library'),
            f"csf.method must be 'grid' or 'library', got {self.method!r}",
        )
        _check(
            0 < self.grid_lift <= 1.0, f'csf.grid_lift must be in (0, 1] m, got {self.grid_lift!r}'
        )
        _check(self.threads >= 1, f'csf.threads must be >= 1, got {self.threads!r}')
        _check(
            0.05 <= self.cloth_resolution <= 10.0,
            f'csf.cloth_resolution must be in [0.05, 10] m, got {self.cloth_resolution!r}',
        )
        _check(
            self.rigidness in (1, 2, 3), f'csf.rigidness must be 1, 2 or 3, got {self.rigidness!r}'
        )
        _check(self.time_step > 0, f'csf.time_step must be > 0, got {self.time_step!r}')
        _check(self.class_threshold > 0, 'csf.class_threshold must be > 0')
        _check(1 <= self.iterations <= 10000, f'csf.iterations out of range: {self.iterations!r}')


@dataclass
class HeightConfig:
    """Height-offset removal: h = z - inverse-square-weighted ground height nearby."""

    radius: float = 3.0
    radius_step: float = 1.0
    radius_max: float = 10.0
    method: Literal['terrain', 'exact'] = 'terrain'
    terrain_cell: float = 0.5

    def __post_init__(self) -> None:
        _check(self.radius > 0, f'height.radius must be > 0, got {self.radius!r}')
        _check(self.radius_step > 0, f'height.radius_step must be > 0, got {self.radius_step!r}')
        _check(
            self.radius_max >= self.radius,
            f'height.radius_max ({self.radius_max!r}) must be >= height.radius ({self.radius!r})',
        )
        _check(
            self.terrain_cell > 0, f'height.terrain_cell must be > 0, got {self.terrain_cell!r}'
        )


@dataclass
class PreprocessConfig:
    """Points in the submap frame -> height-normalised points of the 1-6 m band."""

    denoise: DenoiseConfig = field(default_factory=DenoiseConfig)
    csf: CSFConfig = field(default_factory=CSFConfig)
    height: HeightConfig = field(default_factory=HeightConfig)
    crop_radius: float = 30.0
    h_min: float = 1.0
    h_max: float = 6.0
    min_points: int = 100
    max_extent: float = 2000.0
    min_ground_points: int = 10

    def __post_init__(self) -> None:
        _check(
            self.crop_radius > 0, f'preprocess.crop_radius must be > 0, got {self.crop_radius!r}'
        )
        _check(self.h_max > self.h_min, 'preprocess.h_max must be > preprocess.h_min')
        _check(self.min_points >= 1, 'preprocess.min_points must be >= 1')
        _check(self.max_extent > 0, 'preprocess.max_extent must be > 0')
        _check(self.min_ground_points >= 1, 'preprocess.min_ground_points must be >= 1')


@dataclass
class BevConfig:
    """BEV density slices: S slices of dh metres, cells of res metres over size metres."""

    size: float = 60.0
    resolution: float = 0.5
    z_min: float = 1.0
    slice_height: float = 1.0
    num_slices: int = 5

    def __post_init__(self) -> None:
        _check(self.size > 0 and self.resolution > 0, 'bev.size and bev.resolution must be > 0')
        _check(self.num_slices >= 1, f'bev.num_slices must be >= 1, got {self.num_slices!r}')
        _check(self.slice_height > 0, 'bev.slice_height must be > 0')
        cells = self.size / self.resolution
        _check(
            abs(cells - round(cells)) < 1e-6,
            f'bev.size / bev.resolution must be a whole number of cells, got {cells!r}',
        )

    @property
    def grid_cells(self) -> int:
        return int(round(self.size / self.resolution))

    @property
    def z_max(self) -> float:
        return self.z_min + self.num_slices * self.slice_height


@dataclass
class ModelConfig:
    """The ForestLPR network (paper preset by default; see forestlpr_ros.model.presets)."""

    variant: Literal['paper', 'single', 'concat', 'maxpool', 'no_interaction'] = 'paper'
    # 'patch': DeiT's patch embedding (the paper's); 'conv': a small convolutional stem with
    # the same token grid (forestlpr_ros.model.network.ConvStem); 'polar': tokens on rings x
    # sectors, positions by ring and circular sector offset: yaw-invariant (PolarStem)
    stem: Literal['patch', 'conv', 'polar'] = 'patch'
    image_size: int = 480
    patch_size: int = 16
    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: float = 4.0
    levels: tuple[int, ...] = (2, 7, 12)
    output_dim: int = 1024
    gem_p: float = 3.0

    def __post_init__(self) -> None:
        self.levels = tuple(self.levels)
        _check(
            self.image_size % self.patch_size == 0,
            'model.image_size must be a multiple of model.patch_size',
        )
        _check(
            self.embed_dim % self.num_heads == 0,
            'model.embed_dim must be a multiple of model.num_heads',
        )
        _check(
            self.stem in ('patch', 'conv', 'polar'),
            f"model.stem must be 'patch', 'conv' or 'polar': {self.stem!r}",
        )
        _check(len(self.levels) >= 1, 'model.levels must name at least one layer')
        _check(
            all(1 <= level <= self.depth for level in self.levels),
            f'model.levels must lie in [1, depth={self.depth}], got {self.levels!r}',
        )
        _check(self.output_dim >= 1, 'model.output_dim must be >= 1')


@dataclass
class DatabaseConfig:
    """The place database (faiss) and which entries a query may match.

    ``index``: 'flat' is exact inner product (fast enough up to ~100k entries); 'ivf' stays
    exact until ``ivf_train_size`` entries, then trains an inverted file (``ivf_nlist`` lists,
    ``ivf_nprobe`` probed per query) for millions of entries; 'hnsw' is a graph index (slow
    to build on few cores). Exclusion: an entry of the query's own run is eligible only when
    it is >= ``exclude_recent_s`` seconds and >= ``exclude_recent_n`` submaps older than the
    query (0 disables either); entries of other runs have no time exclusion.
    ``search_scope``: 'all', 'same_run' (loop closure only) or 'other_runs'
    (re-localisation only). ``threads``: faiss OpenMP threads (0 keeps faiss' default; 1 is
    the fastest for one query at a time on a shared CPU).
    """

    index: Literal['flat', 'hnsw', 'ivf'] = 'flat'
    hnsw_m: int = 32
    hnsw_ef_search: int = 64
    exclude_recent_s: float = 600.0
    exclude_recent_n: int = 0
    top_k: int = 25
    ivf_nlist: int = 1024
    ivf_nprobe: int = 16
    ivf_train_size: int = 50_000
    search_scope: Literal['all', 'same_run', 'other_runs'] = 'all'
    threads: int = 1

    def __post_init__(self) -> None:
        _check(
            self.exclude_recent_s >= 0,
            f'database.exclude_recent_s must be >= 0, got {self.exclude_recent_s!r}',
        )
        _check(
            self.exclude_recent_n >= 0,
            f'database.exclude_recent_n must be >= 0, got {self.exclude_recent_n!r}',
        )
        _check(self.top_k >= 1, f'database.top_k must be >= 1, got {self.top_k!r}')
        _check(self.hnsw_m >= 2, f'database.hnsw_m must be >= 2, got {self.hnsw_m!r}')
        _check(
            self.hnsw_ef_search >= 1,
            f'database.hnsw_ef_search must be >= 1, got {self.hnsw_ef_search!r}',
        )
        _check(self.ivf_nlist >= 1, f'database.ivf_nlist must be >= 1, got {self.ivf_nlist!r}')
        _check(
            1 <= self.ivf_nprobe <= self.ivf_nlist,
            f'database.ivf_nprobe must be in [1, ivf_nlist], got {self.ivf_nprobe!r}',
        )
        _check(
            self.ivf_train_size >= self.ivf_nlist,
            f'database.ivf_train_size must be >= ivf_nlist, got {self.ivf_train_size!r}',
        )
        _check(self.threads >= 0, f'database.threads must be >= 0, got {self.threads!r}')


@dataclass
class PolicyConfig:
    """Which top-1 candidates become published loop closures.

    Top-1 accepted when its cosine distance < ``distance_threshold``; with ``ratio_test`` > 0
    also when d1 <= ratio_test * d2, d2 the best match from a different place (>=
    ``ratio_min_separation_m`` apart when both poses are known, else >=
    ``ratio_min_separation_s`` apart in time within one run); and at most one published
    closure per ``min_spacing_s`` seconds of query time.

    The default threshold is the shipped pipeline's operating point: the highest recall of
    published closures at precision 1.0 on the held-out evaluation worlds (``forestlpr
    evaluate --closures``; docs/model_card.md) came with no descriptor gate at all (2.0): the
    nearest ``verification.rerank_top_k`` are re-ranked and verified, and verification keeps
    the output clean. The descriptor's own max-F1 point (0.044) is in the checkpoint's
    metadata.
    """

    distance_threshold: float = 2.0
    ratio_test: float = 0.0
    ratio_min_separation_s: float = 30.0
    min_spacing_s: float = 0.0
    ratio_min_separation_m: float = 10.0

    def __post_init__(self) -> None:
        _check(
            0.0 <= self.distance_threshold <= 2.0,
            f'policy.distance_threshold must be in [0, 2], got {self.distance_threshold!r}',
        )
        _check(
            0.0 <= self.ratio_test <= 1.0,
            f'policy.ratio_test must be in [0, 1] (0 disables), got {self.ratio_test!r}',
        )
        _check(
            self.ratio_min_separation_s >= 0 and self.ratio_min_separation_m >= 0,
            'policy.ratio_min_separation_s and policy.ratio_min_separation_m must be >= 0',
        )
        _check(
            self.min_spacing_s >= 0,
            f'policy.min_spacing_s must be >= 0, got {self.min_spacing_s!r}',
        )


@dataclass
class VerificationConfig:
    """Geometric verification of an accepted candidate (BEV correlation + ICP).

    Yaw by rotating the query's band image through ``yaw_steps`` angles at ``coarse_cell``
    metres (best ``refine_candidates`` refined at the BEV resolution), translations up to
    ``max_translation`` m by FFT correlation; then point-to-plane ICP on points downsampled
    to ``voxel_size`` (band) / ``ground_voxel_size`` (ground), at most ``max_points``.
    Accepted when fitness (share of the query's band points with a match point within
    ``fitness_distance`` m) >= ``min_fitness``, the band points' RMSE over pairs within
    ``icp_max_distance`` <= ``max_rmse`` and the BEV correlation >= ``min_correlation``, and
    the verified horizontal offset between the two submaps is <= ``max_offset`` m: a pair of
    60 m submaps 10 m apart still registers, but it is not a revisit (the evaluation's 3 m),
    and back ends such as LIO-SAM re-run ICP from the two keyframes' poses.

    ``candidates``: when the accepted top-1 fails verification, the next nearest database
    matches (each still under ``policy.distance_threshold``) are verified in turn, up to this
    many in all; the first one accepted is published.

    ``rerank_top_k``: before that, the nearest K matches under the threshold are re-ranked
    by the best correlation of their band images with the query's (``rerank_yaw_steps``
    yaws over the full circle, shifts up to ``rerank_max_shift`` m, ``rerank_cell`` m
    cells), so the candidates verified are those whose trunks line up best; 0 or 1 keeps the
    descriptor's order. Re-ranked candidates whose correlation is below
    ``rerank_min_correlation`` are not verified at all (another place: it saves the
    registration's time).
    """

    enabled: bool = True
    candidates: int = 3
    rerank_top_k: int = 25
    rerank_cell: float = 1.0
    rerank_yaw_steps: int = 36
    rerank_max_shift: float = 4.0
    rerank_min_correlation: float = 0.25
    yaw_steps: int = 72
    icp_max_distance: float = 1.0
    icp_iterations: int = 30
    voxel_size: float = 0.3
    min_fitness: float = 0.3
    max_rmse: float = 0.5
    ground_voxel_size: float = 1.0
    coarse_cell: float = 1.0
    max_translation: float = 15.0
    refine_candidates: int = 3
    normal_radius: float = 1.0
    max_points: int = 20_000
    icp_source_points: int = 2000
    min_points: int = 50
    min_correlation: float = 0.25
    fitness_distance: float = 0.3
    max_offset: float = 3.0

    def __post_init__(self) -> None:
        _check(
            self.candidates >= 1,
            f'verification.candidates must be >= 1, got {self.candidates!r}',
        )
        _check(
            self.max_offset > 0, f'verification.max_offset must be > 0, got {self.max_offset!r}'
        )
        _check(
            self.rerank_top_k >= 0,
            f'verification.rerank_top_k must be >= 0, got {self.rerank_top_k!r}',
        )
        _check(
            self.rerank_cell > 0 and self.rerank_max_shift >= 0 and self.rerank_yaw_steps >= 4,
            'verification.rerank_cell must be > 0, rerank_max_shift >= 0, rerank_yaw_steps >= 4',
        )
        _check(
            0.0 <= self.rerank_min_correlation <= 1.0,
            'verification.rerank_min_correlation must be in [0, 1], '
            f'got {self.rerank_min_correlation!r}',
        )
        _check(self.yaw_steps >= 4, f'verification.yaw_steps must be >= 4, got {self.yaw_steps!r}')
        _check(
            self.icp_max_distance > 0 and self.voxel_size > 0 and self.ground_voxel_size > 0,
            'verification.icp_max_distance, voxel_size and ground_voxel_size must be > 0',
        )
        _check(self.icp_iterations >= 1, 'verification.icp_iterations must be >= 1')
        _check(
            0.0 <= self.min_fitness <= 1.0,
            f'verification.min_fitness must be in [0, 1], got {self.min_fitness!r}',
        )
        _check(self.max_rmse > 0, f'verification.max_rmse must be > 0, got {self.max_rmse!r}')
        _check(
            self.coarse_cell > 0 and self.max_translation > 0 and self.normal_radius > 0,
            'verification.coarse_cell, max_translation and normal_radius must be > 0',
        )
        _check(self.refine_candidates >= 1, 'verification.refine_candidates must be >= 1')
        _check(
            0.0 <= self.min_correlation <= 1.0,
            f'verification.min_correlation must be in [0, 1], got {self.min_correlation!r}',
        )
        _check(self.icp_source_points >= 10, 'verification.icp_source_points must be >= 10')
        _check(
            0 < self.fitness_distance <= self.icp_max_distance,
            'verification.fitness_distance must be in (0, icp_max_distance]',
        )
        _check(
            self.max_points >= self.min_points >= 1,
            'verification.max_points must be >= verification.min_points >= 1',
        )


@dataclass
class NodeConfig:
    """ROS-side settings of lpr_node (topics, QoS, queue, persistence, sessions).

    ``session_jump_s``: a submap stamped more than this before the previous one (a bag
    played again, a clock reset) starts a new session instead of being rejected; smaller
    steps back are out-of-order submaps and are rejected.
    """

    submap_topic: str = 'submap'
    odom_topic: str = ''
    reliability: Literal['reliable', 'best_effort'] = 'reliable'
    qos_depth: int = 5
    queue_size: int = 4
    checkpoint: str = ''
    database_path: str = ''
    autosave_period_s: float = 0.0
    max_points: int = 5_000_000
    odom_tolerance_s: float = 0.5
    diagnostics_period_s: float = 1.0
    marker_frame: str = ''
    session_jump_s: float = 5.0

    def __post_init__(self) -> None:
        _check(self.qos_depth >= 1, f'node.qos_depth must be >= 1, got {self.qos_depth!r}')
        _check(self.queue_size >= 1, f'node.queue_size must be >= 1, got {self.queue_size!r}')
        _check(self.max_points >= 1, f'node.max_points must be >= 1, got {self.max_points!r}')
        _check(
            self.autosave_period_s >= 0,
            f'node.autosave_period_s must be >= 0, got {self.autosave_period_s!r}',
        )
        _check(
            self.autosave_period_s == 0 or bool(self.database_path),
            f'node.autosave_period_s is {self.autosave_period_s!r} but node.database_path is '
            'empty: set a database folder or autosave_period_s 0',
        )
        _check(
            self.session_jump_s >= 0,
            f'node.session_jump_s must be >= 0, got {self.session_jump_s!r}',
        )
        _check(
            self.odom_tolerance_s >= 0,
            f'node.odom_tolerance_s must be >= 0, got {self.odom_tolerance_s!r}',
        )
        _check(
            self.diagnostics_period_s > 0,
            f'node.diagnostics_period_s must be > 0, got {self.diagnostics_period_s!r}',
        )


@dataclass
class ForestLPRConfig:
    """The whole pipeline configuration: one section per stage."""

    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    bev: BevConfig = field(default_factory=BevConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    database: DatabaseConfig = field(default_factory=DatabaseConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    node: NodeConfig = field(default_factory=NodeConfig)

    def __post_init__(self) -> None:
        _check(
            self.preprocess.h_min <= self.bev.z_min
            and self.bev.z_max <= self.preprocess.h_max + 1e-9,
            'bev slices must lie inside [preprocess.h_min, preprocess.h_max]',
        )


# ---------------------------------------------------------------------------------------------
# dict / YAML mapping


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if dataclasses.is_dataclass(annotation):
        if isinstance(value, annotation):
            return value
        if not isinstance(value, dict):
            raise BadConfig(f'{where} must be a mapping, got {value!r}')
        return from_dict(annotation, value, where)
    if origin is Literal:
        if value not in args:
            raise BadConfig(f'{where} must be one of {list(args)!r}, got {value!r}')
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except BadConfig as err:
                errors.append(str(err))
        raise BadConfig(errors[0] if errors else f'{where}: bad value {value!r}')
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise BadConfig(f'{where} must be a list, got {value!r}')
        item_type = args[0] if args else Any
        items = [_coerce(item, item_type, f'{where}[{i}]') for i, item in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise BadConfig(f'{where} must be a mapping, got {value!r}')
        return dict(value)
    if annotation is bool:
        if not isinstance(value, bool):
            raise BadConfig(f'{where} must be true or false, got {value!r}')
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise BadConfig(f'{where} must be an integer, got {value!r}')
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise BadConfig(f'{where} must be a number, got {value!r}')
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise BadConfig(f'{where} must be a string, got {value!r}')
        return value
    return value


def coerce_value(value: Any, annotation: Any, where: str) -> Any:
    """``value`` as a field typed ``annotation`` holds it: integers for floats, whole floats
    for integers, lists for tuples, one of a Literal's choices; BadConfig naming ``where``
    otherwise."""
    return _coerce(value, annotation, where)


def from_dict(cls: type[T], data: dict[str, Any], where: str = '') -> T:
    """Build dataclass ``cls`` from a (nested) mapping; unknown keys are errors."""
    if not isinstance(data, dict):
        raise BadConfig(f'{where or "configuration"} must be a mapping, got {data!r}')
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        prefix = f'{where}.' if where else ''
        raise BadConfig(
            f'unknown configuration key {prefix}{unknown[0]!r}; known: {sorted(names)}'
        )
    kwargs = {}
    for key, value in data.items():
        kwargs[key] = _coerce(value, hints[key], f'{where}.{key}' if where else key)
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise BadConfig(f'{where or cls.__name__}: {err}') from err


def to_dict(config: Any) -> dict[str, Any]:
    """Plain nested dict (tuples become lists) suitable for YAML and JSON."""

    def plain(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        return value

    return plain(dataclasses.asdict(config))


def flatten(config: Any) -> dict[str, Any]:
    """Dotted names -> values, e.g. ``{'preprocess.csf.cloth_resolution': 0.3, ...}``."""
    out: dict[str, Any] = {}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, dict):
            for key, item in value.items():
                walk(f'{prefix}.{key}' if prefix else key, item)
        else:
            out[prefix] = value

    walk('', to_dict(config))
    return out


def with_overrides(config: T, overrides: dict[str, Any]) -> T:
    """A copy of ``config`` with dotted-name overrides applied and validated."""
    data = to_dict(config)
    for dotted, value in overrides.items():
        node = data
        parts = dotted.split('.')
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise BadConfig(f'unknown configuration key {dotted!r}')
            node = node[part]
        if parts[-1] not in node:
            raise BadConfig(f'unknown configuration key {dotted!r}')
        node[parts[-1]] = value
    return from_dict(type(config), data)


def parse_override(text: str) -> tuple[str, Any]:
    """``'model.variant=single'`` -> ``('model.variant', 'single')`` with YAML typing."""
    if '=' not in text:
        raise BadConfig(f'override must look like key=value, got {text!r}')
    key, raw = text.split('=', 1)
    return key.strip(), yaml.safe_load(raw)


def load_config(path: str | os.PathLike | None = None, cls: type[T] = ForestLPRConfig) -> T:
    """Defaults, updated from a YAML file if one is given (missing keys keep defaults)."""
    if path is None:
        return cls()
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError as err:
        raise BadConfig(f'configuration file not found: {str(path)!r}') from err
    except yaml.YAMLError as err:
        raise BadConfig(f'configuration file {str(path)!r} is not valid YAML: {err}') from err
    return from_dict(cls, data)


def save_config(config: Any, path: str | os.PathLike) -> None:
    """Write ``config`` as YAML atomically."""
    from forestlpr_ros.io.atomic import atomic_write_text

    atomic_write_text(Path(path), dump_config(config))


def dump_config(config: Any) -> str:
    return yaml.safe_dump(to_dict(config), sort_keys=False, default_flow_style=False)


def check_checkpoint_sections(stored: ForestLPRConfig, config: ForestLPRConfig) -> None:
    """The model and bev sections must be the checkpoint's (what the weights expect)."""
    for name in ('model', 'bev'):
        if getattr(stored, name) != getattr(config, name):
            raise BadConfig(
                f"configuration section {name!r} differs from the checkpoint's: "
                f'{getattr(config, name)!r} vs {getattr(stored, name)!r}'
            )


def config_hash(*sections: Any) -> str:
    """A short stable hash identifying sections (e.g. what a descriptor depends on)."""
    payload = json.dumps([to_dict(s) for s in sections], sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]
