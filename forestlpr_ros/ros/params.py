"""ForestLPRConfig <-> declared ROS parameters (one dotted name per configuration field).

Every field of :class:`forestlpr_ros.config.ForestLPRConfig` becomes a parameter of the same
dotted name (``preprocess.csf.cloth_resolution``, ``policy.distance_threshold``,
``node.queue_size``, ...), so the CLI's YAML, ``--set key=value`` and the ROS parameters share
one schema. Each parameter has a ParameterDescriptor with a description, a range where the
configuration has one, and ``read_only`` for what is baked into the model or the database
(preprocessing, BEV, model, index type) or fixed at start (topics, QoS, files): those can be
set at start (``--ros-args --params-file config/lpr_node.yaml`` or ``-p name:=value``) but not
changed while running. The others (candidate policy, verification, search) can be changed with
``ros2 param set``; a change is validated against the configuration's own checks first.

Values are taken as a YAML user writes them: an integer for a double parameter
(``exclude_recent_s: 30``, ``ros2 param set ... 30``) is that double, and a whole double for an
integer one is that integer. The values given at start are read and checked (type, choices,
range, unknown names) before anything slow is imported (:func:`checked_start_values`).
"""

from __future__ import annotations

import array
import dataclasses
import difflib
import typing
from collections.abc import Iterable
from typing import Any, Literal

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
)
from rclpy.parameter import Parameter

from forestlpr_ros.config import ForestLPRConfig, coerce_value, flatten, with_overrides
from forestlpr_ros.errors import BadConfig

# Extra (non-config) parameter: a forestlpr YAML (the CLI's schema) read before the ROS
# parameters, which then override it field by field.
CONFIG_FILE_PARAMETER = 'config_file'

# Names under these prefixes are configuration fields; an unknown one is a typo.
SECTION_PREFIXES: tuple[str, ...] = tuple(
    f'{section.name}.' for section in dataclasses.fields(ForestLPRConfig)
)

# Sections / fields that cannot change after start: they define the descriptor (and so the
# database contents) or the node's wiring.
READ_ONLY_PREFIXES: tuple[str, ...] = (
    'preprocess.',
    'bev.',
    'model.',
    'database.index',
    'database.hnsw_m',
    'database.ivf_nlist',
    'database.ivf_train_size',
    'node.submap_topic',
    'node.odom_topic',
    'node.reliability',
    'node.qos_depth',
    'node.queue_size',
    'node.checkpoint',
    'node.database_path',
    'node.max_points',
    'node.marker_frame',
)

# (min, max) for numbers; inclusive, as ROS ranges are.
RANGES: dict[str, tuple[float, float]] = {
    'preprocess.denoise.neighbors': (1, 1000),
    'preprocess.denoise.std_ratio': (0.01, 100.0),
    'preprocess.csf.cloth_resolution': (0.05, 10.0),
    'preprocess.csf.rigidness': (1, 3),
    'preprocess.csf.time_step': (0.01, 10.0),
    'preprocess.csf.class_threshold': (0.01, 10.0),
    'preprocess.csf.iterations': (1, 10000),
    'preprocess.csf.grid_lift': (0.0001, 1.0),
    'preprocess.height.radius': (0.1, 100.0),
    'preprocess.height.radius_step': (0.1, 100.0),
    'preprocess.height.radius_max': (0.1, 1000.0),
    'preprocess.height.terrain_cell': (0.05, 10.0),
    'preprocess.crop_radius': (1.0, 1000.0),
    'preprocess.h_min': (-10.0, 100.0),
    'preprocess.h_max': (-10.0, 100.0),
    'preprocess.min_points': (1, 100_000_000),
    'preprocess.max_extent': (1.0, 1e6),
    'bev.size': (1.0, 1000.0),
    'bev.resolution': (0.01, 10.0),
    'bev.z_min': (-10.0, 100.0),
    'bev.slice_height': (0.05, 100.0),
    'bev.num_slices': (1, 64),
    'model.image_size': (16, 4096),
    'model.patch_size': (1, 256),
    'model.embed_dim': (8, 4096),
    'model.depth': (1, 64),
    'model.num_heads': (1, 64),
    'model.mlp_ratio': (0.5, 16.0),
    'model.output_dim': (1, 16384),
    'model.gem_p': (0.1, 100.0),
    'database.hnsw_m': (2, 256),
    'database.hnsw_ef_search': (1, 100_000),
    'database.exclude_recent_s': (0.0, 1e9),
    'database.exclude_recent_n': (0, 1_000_000_000),
    'database.top_k': (1, 10_000),
    'database.ivf_nlist': (1, 1_000_000),
    'database.ivf_nprobe': (1, 1_000_000),
    'database.ivf_train_size': (1, 1_000_000_000),
    'database.threads': (0, 1024),
    'policy.ratio_min_separation_m': (0.0, 1e6),
    'policy.distance_threshold': (0.0, 2.0),
    'policy.ratio_test': (0.0, 1.0),
    'policy.ratio_min_separation_s': (0.0, 1e9),
    'policy.min_spacing_s': (0.0, 1e9),
    'verification.candidates': (1, 100),
    'verification.yaw_steps': (4, 3600),
    'verification.icp_max_distance': (0.01, 100.0),
    'verification.icp_iterations': (1, 10_000),
    'verification.voxel_size': (0.01, 10.0),
    'verification.min_fitness': (0.0, 1.0),
    'verification.max_rmse': (0.001, 100.0),
    'verification.ground_voxel_size': (0.01, 100.0),
    'verification.coarse_cell': (0.01, 100.0),
    'verification.max_translation': (0.01, 1000.0),
    'verification.refine_candidates': (1, 1000),
    'verification.normal_radius': (0.01, 100.0),
    'verification.max_points': (1, 100_000_000),
    'verification.min_points': (1, 100_000_000),
    'verification.min_correlation': (-1.0, 1.0),
    'node.qos_depth': (1, 10_000),
    'node.queue_size': (1, 10_000),
    'node.autosave_period_s': (0.0, 1e6),
    'node.max_points': (1, 1_000_000_000),
    'node.odom_tolerance_s': (0.0, 3600.0),
    'node.diagnostics_period_s': (0.05, 3600.0),
    'node.session_jump_s': (0.0, 1e9),
}

DESCRIPTIONS: dict[str, str] = {
    'preprocess.denoise.enabled': 'statistical outlier removal before ground segmentation',
    'preprocess.denoise.neighbors': 'neighbours per point for outlier removal',
    'preprocess.denoise.std_ratio': 'outlier if mean neighbour distance > mean + ratio * std',
    'preprocess.csf.method': "ground cloth: 'grid' (array cloth, fast) or 'library' (CSF itself)",
    'preprocess.csf.grid_lift': "grid cloth's rise per node spacing squared (m; stiffness)",
    'preprocess.csf.cloth_resolution': 'CSF cloth grid resolution in metres (paper: 0.3)',
    'preprocess.csf.rigidness': 'CSF cloth rigidness (1 steep .. 3 flat terrain)',
    'preprocess.csf.time_step': 'CSF simulation time step',
    'preprocess.csf.class_threshold': 'CSF ground classification threshold in metres',
    'preprocess.csf.iterations': 'CSF maximum iterations',
    'preprocess.csf.slope_smooth': 'CSF slope post-processing',
    'preprocess.height.radius': 'initial xy search radius for ground points (m)',
    'preprocess.height.radius_step': 'radius growth when no ground point is found (m)',
    'preprocess.height.radius_max': 'largest search radius; points beyond it are dropped (m)',
    'preprocess.height.method': 'height normalisation: per-cell terrain model or exact formula',
    'preprocess.height.terrain_cell': 'terrain model cell size (m)',
    'preprocess.crop_radius': 'keep points within this xy radius of the sensor (m)',
    'preprocess.h_min': 'lowest normalised height kept (m above ground)',
    'preprocess.h_max': 'highest normalised height kept (m above ground)',
    'preprocess.min_points': 'fewer points than this after preprocessing: submap rejected',
    'preprocess.max_extent': 'coordinates beyond this magnitude (m): submap rejected',
    'bev.size': 'BEV image extent, centred on the sensor (m)',
    'bev.resolution': 'BEV cell size (m)',
    'bev.z_min': 'bottom of the lowest BEV slice (m above ground)',
    'bev.slice_height': 'height of one BEV slice (m)',
    'bev.num_slices': 'number of BEV density slices',
    'model.variant': 'network variant (paper or an ablation)',
    'model.image_size': 'network input size in pixels (slices are resized)',
    'model.patch_size': 'ViT patch size in pixels',
    'model.embed_dim': 'ViT token width',
    'model.depth': 'ViT layers',
    'model.num_heads': 'ViT attention heads',
    'model.mlp_ratio': 'ViT MLP width / token width',
    'model.levels': 'ViT layers whose tokens are concatenated (1-based)',
    'model.output_dim': 'descriptor dimension D',
    'model.gem_p': 'GeM pooling exponent',
    'database.index': 'faiss index: exact inner product (flat) or approximate (hnsw)',
    'database.hnsw_m': 'HNSW graph degree',
    'database.hnsw_ef_search': 'HNSW search breadth',
    'database.exclude_recent_s': 'only submaps older than the query by this much match (s)',
    'database.exclude_recent_n': 'only submaps at least this many submaps back match',
    'database.top_k': 'candidates retrieved per query',
    'database.ivf_nlist': 'IVF inverted lists (ivf index)',
    'database.ivf_nprobe': 'IVF lists probed per query',
    'database.ivf_train_size': 'entries before the IVF index is trained (exact until then)',
    'database.search_scope': 'which mapping runs a query may match',
    'database.threads': 'faiss OpenMP threads (0: faiss default)',
    'policy.ratio_min_separation_m': 'a "different place" for the ratio test is this far (m)',
    'policy.distance_threshold': 'accept the top-1 below this cosine distance (1 - cos)',
    'policy.ratio_test': 'ratio test best / best-other-place distance (0: off)',
    'policy.ratio_min_separation_s': 'a "different place" for the ratio test is this far (s)',
    'policy.min_spacing_s': 'minimum time between two published closures (s)',
    'verification.enabled': 'geometric verification (BEV correlation + ICP) of candidates',
    'verification.candidates': 'matches verified, nearest first, until one is accepted',
    'verification.yaw_steps': 'yaw hypotheses tried by the BEV correlation',
    'verification.icp_max_distance': 'ICP correspondence distance (m)',
    'verification.icp_iterations': 'ICP iterations',
    'verification.voxel_size': 'voxel size of the registration clouds (m)',
    'verification.min_fitness': 'reject below this ICP fitness (inlier fraction)',
    'verification.max_rmse': 'reject above this ICP inlier RMSE (m)',
    'verification.ground_voxel_size': 'voxel size of the ground points for ICP (m)',
    'verification.coarse_cell': 'cell size of the coarse yaw / translation search (m)',
    'verification.max_translation': 'largest translation the BEV correlation searches (m)',
    'verification.refine_candidates': 'coarse yaw hypotheses refined at BEV resolution',
    'verification.normal_radius': 'normal estimation radius for point-to-plane ICP (m)',
    'verification.max_points': 'at most this many points per cloud in ICP',
    'verification.min_points': 'fewer points than this: the pair cannot be verified',
    'verification.min_correlation': 'reject below this BEV correlation',
    'node.submap_topic': 'PointCloud2 submap topic (relative names follow the namespace)',
    'node.odom_topic': 'nav_msgs/Odometry topic for submap poses (empty: none)',
    'node.reliability': 'submap subscription reliability',
    'node.qos_depth': 'submap subscription history depth',
    'node.queue_size': 'submaps waiting for the detector; when full the oldest is dropped',
    'node.checkpoint': 'model checkpoint (empty: the shipped weights)',
    'node.database_path': 'place database folder: loaded at start if it exists, saved on '
    'autosave, ~/save_database and shutdown (empty: in memory only)',
    'node.autosave_period_s': 'save the database every this many seconds (0: never)',
    'node.max_points': 'submaps with more points are rejected before conversion',
    'node.odom_tolerance_s': 'largest stamp difference between a submap and its odometry (s)',
    'node.diagnostics_period_s': 'period of /diagnostics messages (s)',
    'node.marker_frame': 'frame of the markers (empty: the odometry frame, else "map")',
    'node.session_jump_s': 'a submap stamped more than this before the previous one starts a '
    'new session (a bag played again, a clock reset) instead of being rejected (s)',
}


def is_read_only(name: str) -> bool:
    return any(name == p or name.startswith(p) for p in READ_ONLY_PREFIXES)


def _field_annotations(config_type: type = ForestLPRConfig, prefix: str = '') -> dict[str, Any]:
    """Dotted name -> the dataclass annotation of each leaf field."""
    out: dict[str, Any] = {}
    hints = typing.get_type_hints(config_type)
    for item in dataclasses.fields(config_type):
        name = f'{prefix}{item.name}'
        annotation = hints[item.name]
        if dataclasses.is_dataclass(annotation):
            out.update(_field_annotations(annotation, f'{name}.'))
        else:
            out[name] = annotation
    return out


def _parameter_type(value: Any) -> int:
    if isinstance(value, bool):
        return ParameterType.PARAMETER_BOOL
    if isinstance(value, int):
        return ParameterType.PARAMETER_INTEGER
    if isinstance(value, float):
        return ParameterType.PARAMETER_DOUBLE
    if isinstance(value, str):
        return ParameterType.PARAMETER_STRING
    if isinstance(value, (list, tuple)):
        if all(isinstance(v, bool) for v in value) and value:
            return ParameterType.PARAMETER_BOOL_ARRAY
        if all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            return ParameterType.PARAMETER_INTEGER_ARRAY
        if all(isinstance(v, (int, float)) for v in value):
            return ParameterType.PARAMETER_DOUBLE_ARRAY
        return ParameterType.PARAMETER_STRING_ARRAY
    raise TypeError(f'no ROS parameter type for {value!r}')


def parameter_descriptor(name: str, value: Any, annotation: Any = None) -> ParameterDescriptor:
    """The descriptor of one configuration field: description, range, read_only."""
    description = DESCRIPTIONS.get(name) or (
        f'{name} (documented with its section in forestlpr_ros/config.py)'
    )
    constraints = ''
    if typing.get_origin(annotation) is Literal:
        choices = list(typing.get_args(annotation))
        description = f'{description}; one of {choices}'
        constraints = f'one of {choices}'
    descriptor = ParameterDescriptor(
        name=name,
        type=_parameter_type(value),
        description=description,
        additional_constraints=constraints,
        read_only=is_read_only(name),
    )
    if name in RANGES and not isinstance(value, bool):
        low, high = RANGES[name]
        if isinstance(value, int):
            descriptor.integer_range = [IntegerRange(from_value=int(low), to_value=int(high))]
        elif isinstance(value, float):
            descriptor.floating_point_range = [
                FloatingPointRange(from_value=float(low), to_value=float(high))
            ]
    return descriptor


def _ros_value(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def start_values(node: Any) -> dict[str, Any]:
    """The parameter values given to ``node`` at start (params files, ``-p``), by name.

    rclpy keeps them in the node's ``_parameter_overrides`` and only applies them when a
    parameter is declared, by then with a type error for ``30`` given for a double.
    """
    overrides = getattr(node, '_parameter_overrides', None) or {}
    return {name: parameter.value for name, parameter in overrides.items()}


def check_value(name: str, value: Any, annotation: Any) -> Any:
    """One configuration parameter's value as its field's type, inside its range; BadConfig
    naming the parameter otherwise."""
    if isinstance(value, (tuple, array.array)):  # rclpy gives integer arrays as array.array
        value = list(value)
    checked = coerce_value(value, annotation, name)
    if name in RANGES and isinstance(checked, (int, float)) and not isinstance(checked, bool):
        low, high = RANGES[name]
        if not low <= checked <= high:
            raise BadConfig(f'{name} must be in [{low:g}, {high:g}], got {value!r}')
    return checked


def checked_start_values(values: dict[str, Any]) -> dict[str, Any]:
    """The configuration parameters among ``values`` (name -> value), each checked and
    coerced by :func:`check_value`. A name under a configuration section that is no field is
    a BadConfig (a typo must not be ignored); other names (``use_sim_time``, ...) are left
    out."""
    annotations = _field_annotations()
    checked = {}
    for name, value in values.items():
        if name in annotations:
            checked[name] = check_value(name, value, annotations[name])
        elif name.startswith(SECTION_PREFIXES):
            near = difflib.get_close_matches(name, list(annotations), n=1)
            hint = f'; did you mean {near[0]!r}?' if near else ''
            raise BadConfig(f'unknown parameter {name!r}{hint}')
    return checked


def declare_config_parameters(
    node: Any,
    defaults: ForestLPRConfig,
    *,
    skip: Iterable[str] = (),
    values: dict[str, Any] | None = None,
) -> list[str]:
    """Declare one parameter per field of ``defaults`` on ``node`` (but ``skip``); returns
    the names. ``values`` (from :func:`checked_start_values`) override the defaults; without
    them rclpy applies the raw start values itself, as ROS does.
    """
    annotations = _field_annotations()
    skip = set(skip)
    names = []
    for name, value in flatten(defaults).items():
        if name in skip:
            continue
        descriptor = parameter_descriptor(name, value, annotations.get(name))
        if values is None:
            node.declare_parameter(name, _ros_value(value), descriptor)
        else:
            start = values.get(name, value)
            node.declare_parameter(name, _ros_value(start), descriptor, ignore_override=True)
        names.append(name)
    return names


def as_declared_types(parameters: list[Parameter]) -> list[Parameter]:
    """A pre-set-parameters callback: an integer set on a double configuration parameter
    becomes that double (``ros2 param set /lpr_node policy.min_spacing_s 5``), a whole double
    on an integer one that integer; anything else passes unchanged to the type check."""
    annotations = _field_annotations()
    out = []
    for parameter in parameters:
        annotation = annotations.get(parameter.name)
        value = parameter.value
        if annotation is float and parameter.type_ == Parameter.Type.INTEGER:
            parameter = Parameter(parameter.name, Parameter.Type.DOUBLE, float(value))
        elif (
            annotation is int
            and parameter.type_ == Parameter.Type.DOUBLE
            and float(value).is_integer()
        ):
            parameter = Parameter(parameter.name, Parameter.Type.INTEGER, int(value))
        out.append(parameter)
    return out


def config_from_parameters(node: Any, base: ForestLPRConfig) -> ForestLPRConfig:
    """The configuration made of ``base`` updated with the node's current parameter values
    (validated: an invalid combination raises BadConfig)."""
    overrides = {}
    for name, value in flatten(base).items():
        if node.has_parameter(name):
            current = node.get_parameter(name).value
            if isinstance(value, tuple):
                current = tuple(current)
            overrides[name] = current
    return with_overrides(base, overrides)


def config_with_parameter_changes(
    config: ForestLPRConfig, parameters: Iterable[Any]
) -> ForestLPRConfig:
    """Apply rclpy Parameter objects (from a set-parameters callback) to ``config``;
    names outside the configuration are ignored; invalid values raise BadConfig."""
    known = flatten(config)
    overrides = {}
    for parameter in parameters:
        if parameter.name in known:
            value = parameter.value
            if isinstance(known[parameter.name], tuple):
                value = tuple(value)
            overrides[parameter.name] = value
    return with_overrides(config, overrides) if overrides else config


def changed_fields(old: ForestLPRConfig, new: ForestLPRConfig) -> dict[str, Any]:
    """Dotted names whose values differ between two configurations -> new values."""
    before, after = flatten(old), flatten(new)
    return {name: value for name, value in after.items() if before.get(name) != value}


def write_params_file(config: ForestLPRConfig, node_name: str = 'lpr_node') -> str:
    """A ROS 2 params file (``<node>: ros__parameters: ...`` with nested keys) for
    ``config``: what config/lpr_node.yaml holds for the defaults."""
    import yaml

    from forestlpr_ros.config import to_dict

    body = {node_name: {'ros__parameters': to_dict(config)}}
    return yaml.safe_dump(body, sort_keys=False, default_flow_style=False)
