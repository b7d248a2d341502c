"""ForestLPRConfig <-> declared ROS parameters (one dotted name per configuration field).

Every field of :class:`forestlpr_ros.config.ForestLPRConfig` becomes a parameter of the same
dotted name (``preprocess.csf.cloth_resolution``, ``policy.distance_threshold``,
``node.queue_size``, ...), so the CLI's YAML, ``--set key=value`` and the ROS parameters share
one schema. Each parameter has a ParameterDescriptor derived from its field's metadata
(forestlpr_ros.schema.setting): the description, the range where the field has both bounds,
and ``read_only`` unless the field is ``live``: what is baked into the model or the database
(preprocessing, BEV, model, index type) or fixed at start (topics, QoS, files) can be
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
from forestlpr_ros.schema import FieldSpec, bounds, check_bounds, leaf_fields

# Extra (non-config) parameter: a forestlpr YAML (the CLI's schema) read before the ROS
# parameters, which then override it field by field.
CONFIG_FILE_PARAMETER = 'config_file'

# Names under these prefixes are configuration fields; an unknown one is a typo.
SECTION_PREFIXES: tuple[str, ...] = tuple(
    f'{section.name}.' for section in dataclasses.fields(ForestLPRConfig)
)


def _fields() -> dict[str, FieldSpec]:
    return leaf_fields(ForestLPRConfig)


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


def parameter_descriptor(name: str, value: Any) -> ParameterDescriptor:
    """The descriptor of one configuration field: description, range, read_only."""
    spec = _fields()[name]
    description = spec.doc
    constraints = ''
    if typing.get_origin(spec.annotation) is Literal:
        choices = list(typing.get_args(spec.annotation))
        description = f'{description}; one of {choices}'
        constraints = f'one of {choices}'
    descriptor = ParameterDescriptor(
        name=name,
        type=_parameter_type(value),
        description=description,
        additional_constraints=constraints,
        read_only=not spec.live,
    )
    low, high = bounds(spec.metadata)
    if low is not None and high is not None and not isinstance(value, bool):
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


def check_value(name: str, value: Any) -> Any:
    """One configuration parameter's value as its field's type, inside its bounds; BadConfig
    naming the parameter otherwise."""
    spec = _fields()[name]
    if isinstance(value, (tuple, array.array)):  # rclpy gives integer arrays as array.array
        value = list(value)
    checked = coerce_value(value, spec.annotation, name)
    check_bounds(name, checked, spec.metadata)
    return checked


def checked_start_values(values: dict[str, Any]) -> dict[str, Any]:
    """The configuration parameters among ``values`` (name -> value), each checked and
    coerced by :func:`check_value`. A name under a configuration section that is no field is
    a BadConfig (a typo must not be ignored); other names (``use_sim_time``, ...) are left
    out."""
    known = _fields()
    checked = {}
    for name, value in values.items():
        if name in known:
            checked[name] = check_value(name, value)
        elif name.startswith(SECTION_PREFIXES):
            near = difflib.get_close_matches(name, list(known), n=1)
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
    skip = set(skip)
    names = []
    for name, value in flatten(defaults).items():
        if name in skip:
            continue
        descriptor = parameter_descriptor(name, value)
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
    known = _fields()
    out = []
    for parameter in parameters:
        spec = known.get(parameter.name)
        annotation = spec.annotation if spec is not None else None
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
