"""What a configuration field may hold, declared once beside the field.

A field made with :func:`setting` (or :func:`live_setting`) carries the interval it must
lie in (``'[1, 1000]'``, ``'(0, inf)'``), its description and whether it may change while
the node runs (``live``). The dataclasses
check those bounds and their Literal choices in :func:`check_section`, and the ROS
parameters (forestlpr_ros.ros.params) derive their descriptors and start-value checks from
the same metadata, so a bound is written in one place only.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import typing
from typing import Any, Literal

from forestlpr_ros.errors import BadConfig


def require(condition: bool, message: str) -> None:
    """BadConfig with ``message`` unless ``condition``: the checks that span fields."""
    if not condition:
        raise BadConfig(message)


_INTERVAL = re.compile(r'^([\[(])\s*([^,\s]+)\s*,\s*([^,\s\])]+)\s*([\])])$')


def interval(text: str) -> dict[str, float]:
    """``'[1, 1000]'``, ``'(0, 10]'``, ``'[0, inf)'`` -> ``{'ge': 1, 'le': 1000}`` etc.
    (``''``: unbounded); a bracket includes its bound, a parenthesis excludes it."""
    if not text:
        return {}
    match = _INTERVAL.match(text)
    if match is None:
        raise ValueError(f'not an interval: {text!r}')
    opening, low, high, closing = match.groups()
    out = {}
    if float(low) != -math.inf:
        out['ge' if opening == '[' else 'gt'] = float(low)
    if float(high) != math.inf:
        out['le' if closing == ']' else 'lt'] = float(high)
    return out


def setting(
    default: Any = dataclasses.MISSING,
    allowed: str = '',
    doc: str = '',
    *,
    factory: Any = dataclasses.MISSING,
    live: bool = False,
) -> Any:
    """A dataclass field with the interval it must lie in (``allowed``, see
    :func:`interval`), its description and whether the running node accepts changes to it."""
    metadata = {'doc': doc, 'live': live, **interval(allowed)}
    return dataclasses.field(default=default, default_factory=factory, metadata=metadata)


def live_setting(default: Any, allowed: str = '', doc: str = '') -> Any:
    """A :func:`setting` the running node may change (``ros2 param set``)."""
    return setting(default, allowed, doc, live=True)


def bounds(metadata: Any) -> tuple[float | None, float | None]:
    """(lowest, highest) a field allows (either None when unbounded on that side)."""
    low = metadata.get('ge', metadata.get('gt'))
    return low, metadata.get('le', metadata.get('lt'))


def check_bounds(name: str, value: Any, metadata: Any) -> None:
    """BadConfig naming ``name`` when the number ``value`` lies outside the field's bounds."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    low, high = bounds(metadata)
    low_open, high_open = 'gt' in metadata, 'lt' in metadata
    below = low is not None and (value <= low if low_open else value < low)
    above = high is not None and (value >= high if high_open else value > high)
    if not (below or above):
        return
    if low is not None and high is not None:
        text = f'{"(" if low_open else "["}{low:g}, {high:g}{")" if high_open else "]"}'
        raise BadConfig(f'{name} must be in {text}, got {value!r}')
    if low is not None:
        raise BadConfig(f'{name} must be {">" if low_open else ">="} {low:g}, got {value!r}')
    raise BadConfig(f'{name} must be {"<" if high_open else "<="} {high:g}, got {value!r}')


def _choices_text(choices: tuple[Any, ...]) -> str:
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
            raise BadConfig(f'{prefix}{name} must be {_choices_text(choices)}, got {value!r}')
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
