"""What a configuration field may hold, declared once beside the field.

A field made with :func:`setting` carries its description, its bounds (``ge``/``gt`` below,
``le`` above) and whether it may change while the node runs (``live``). The dataclasses
check those bounds and their Literal choices in :func:`check_section`, and the ROS
parameters (forestlpr_ros.ros.params) derive their descriptors and start-value checks from
the same metadata, so a bound is written in one place only.
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from typing import Any, Literal

from forestlpr_ros.errors import BadConfig


def require(condition: bool, message: str) -> None:
    """BadConfig with ``message`` unless ``condition``: the checks that span fields."""
    if not condition:
        raise BadConfig(message)


def setting(
    default: Any = dataclasses.MISSING,
    *,
    doc: str,
    factory: Any = dataclasses.MISSING,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    live: bool = False,
) -> Any:
    """A dataclass field with its description, inclusive (``ge``, ``le``) or exclusive
    (``gt``) bounds and whether the running node accepts changes to it (``live``)."""
    metadata = {'doc': doc, 'ge': ge, 'gt': gt, 'le': le, 'live': live}
    return dataclasses.field(default=default, default_factory=factory, metadata=metadata)


def bounds(metadata: Any) -> tuple[float | None, float | None]:
    """(lowest, highest) a field allows (either None when unbounded on that side)."""
    low = metadata.get('ge')
    if low is None:
        low = metadata.get('gt')
    return low, metadata.get('le')


def check_bounds(name: str, value: Any, metadata: Any) -> None:
    """BadConfig naming ``name`` when the number ``value`` lies outside the field's bounds."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    low, high = bounds(metadata)
    exclusive = metadata.get('gt') is not None and metadata.get('ge') is None
    below = low is not None and (value <= low if exclusive else value < low)
    above = high is not None and value > high
    if not (below or above):
        return
    if low is not None and high is not None:
        opening = '(' if exclusive else '['
        raise BadConfig(f'{name} must be in {opening}{low:g}, {high:g}], got {value!r}')
    if low is not None:
        raise BadConfig(f'{name} must be {">" if exclusive else ">="} {low:g}, got {value!r}')
    raise BadConfig(f'{name} must be <= {high:g}, got {value!r}')


def choices_text(choices: tuple[Any, ...]) -> str:
    if len(choices) == 2:
        return f'{choices[0]!r} or {choices[1]!r}'
    return f'one of {list(choices)!r}'


@functools.cache
def _leaf_fields(section_type: type) -> tuple[tuple[str, Any, tuple[Any, ...]], ...]:
    """(name, metadata, Literal choices or ()) of each field of a section class."""
    hints = typing.get_type_hints(section_type)
    out = []
    for item in dataclasses.fields(section_type):
        annotation = hints[item.name]
        choices = typing.get_args(annotation) if typing.get_origin(annotation) is Literal else ()
        out.append((item.name, item.metadata, choices))
    return tuple(out)


def check_section(section: Any) -> None:
    """Every field of ``section`` within its bounds and choices; names in errors are
    ``<section.WHERE>.<field>`` (the dotted names of the YAML and the ROS parameters)."""
    prefix = f'{section.WHERE}.' if getattr(section, 'WHERE', '') else ''
    for name, metadata, choices in _leaf_fields(type(section)):
        value = getattr(section, name)
        if choices and value not in choices:
            raise BadConfig(f'{prefix}{name} must be {choices_text(choices)}, got {value!r}')
        check_bounds(f'{prefix}{name}', value, metadata)


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    """One leaf field of a configuration tree: its type annotation and metadata."""

    annotation: Any
    metadata: Any

    @property
    def live(self) -> bool:
        return bool(self.metadata.get('live', False))

    @property
    def doc(self) -> str:
        return str(self.metadata.get('doc', ''))


@functools.cache
def leaf_fields(root_type: type, prefix: str = '') -> dict[str, FieldSpec]:
    """Dotted name -> :class:`FieldSpec` of every leaf field under ``root_type``."""
    out: dict[str, FieldSpec] = {}
    hints = typing.get_type_hints(root_type)
    for item in dataclasses.fields(root_type):
        annotation = hints[item.name]
        if dataclasses.is_dataclass(annotation):
            out.update(leaf_fields(annotation, f'{prefix}{item.name}.'))
        else:
            out[f'{prefix}{item.name}'] = FieldSpec(annotation, item.metadata)
    return out
