"""LoopClosure records -> ROS messages (common_interfaces types only), and back for tests.

Topics of lpr_node and their layouts (names relative to the node's namespace):

``loop_closure_detection`` — std_msgs/Float64MultiArray, LIO-SAM's input layout. One message
per closure, ``data = [newer_stamp_s, older_stamp_s]``: the query submap's header stamp and
the matched older submap's header stamp, in float seconds (``sec + nanosec * 1e-9``). Remap
it to ``/lio_loop/loop_closure_detection`` to feed LIO-SAM, which looks both keyframes up by
time and runs its own ICP. ``layout`` is empty (LIO-SAM reads ``data[0]`` and ``data[1]``).
Only closures LIO-SAM can resolve go there (:func:`lio_sam_accepts`): both submaps of the
current session and the newer stamp strictly after the older. A closure against an earlier
session (a loaded database, a bag played again) is only in ``loop_closures``.

``loop_closures`` — std_msgs/Float64MultiArray, the rich record. One message per processed
submap that produced closures; each closure is one row of ``LOOP_CLOSURE_FIELDS`` float64
values (row-major):

- ``layout.dim[0]``: label ``'closure'``, size = number of rows n, stride = n * 56;
- ``layout.dim[1]``: label ``'forestlpr_loop_closure_v2'`` (the layout's name and version),
  size = stride = 56; ``layout.data_offset = 0``.

Columns of a row (all float64; ids and stamp parts are exact integers, float64 holds them
exactly up to 2**53):

====  =====================  ============================================================
col   name                   meaning
====  =====================  ============================================================
0     query_id               database id of the newer (query) submap
1     match_id               database id of the older (matched) submap
2-3   query_stamp_sec/nsec   the query submap's header stamp (builtin_interfaces/Time parts)
4-5   match_stamp_sec/nsec   the matched submap's header stamp
6     distance               descriptor cosine distance 1 - cos, in [0, 2]; smaller = closer
7     verified               1.0 if geometric verification accepted the pair, else 0.0
8     fitness                registration inlier fraction in [0, 1] (0: not verified)
9     rmse                   registration inlier RMSE in metres (inf: not verified)
10    yaw_rad                relative yaw in radians, (-pi, pi]
11-13 x, y, z                translation of T_match_query in metres
14-17 qx, qy, qz, qw         rotation of T_match_query (unit quaternion)
18-53 covariance             6x6 row-major covariance of the relative pose, in the order of
                             geometry_msgs/PoseWithCovariance: (x, y, z, rot X, rot Y, rot Z)
54    query_session          session (database run id) of the query submap
55    match_session          session of the matched submap (differs: an earlier session)
====  =====================  ============================================================

Version 2 added the two session columns after version 1's 54; ``decode_loop_closures`` reads
both versions (sessions None for version 1).

T_match_query is the pose of the query submap in the matched submap's frame: it maps a
point from the query submap frame into the matched one (``p_match = T @ p_query``).
``decode_loop_closures`` reads the record back.

``loop_closure_markers`` — visualization_msgs/MarkerArray (TRANSIENT_LOCAL): namespace
``loop_closures`` one LINE_LIST joining the world positions of each matched pair (green:
verified, orange: not verified), namespace ``submaps`` the positions of the submaps seen, when
poses are known (from ``odom``).

``/diagnostics`` — diagnostic_msgs/DiagnosticArray, one status ``lpr_node: loop closure``
whose key/values carry queue depth, drops, bad messages, per-stage latency, database size,
the current session and the closures against earlier sessions.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA, Float64MultiArray, MultiArrayDimension
from visualization_msgs.msg import Marker, MarkerArray

from forestlpr_ros.errors import ForestLPRError
from forestlpr_ros.io.stamps import ns_to_s
from forestlpr_ros.loop_closure.types import ROW_FIELDS, LoopClosure
from forestlpr_ros.ros.pointcloud2 import ns_to_time as ns_to_time
from forestlpr_ros.ros.pointcloud2 import time_to_ns as time_to_ns

LAYOUT_NAME = 'forestlpr_loop_closure_v2'
LAYOUT_NAME_V1 = 'forestlpr_loop_closure_v1'

#: The columns of a row: the record's own (forestlpr_ros.loop_closure.types.ROW_FIELDS).
LOOP_CLOSURE_FIELDS: tuple[str, ...] = ROW_FIELDS
ROW_SIZE = len(LOOP_CLOSURE_FIELDS)  # 56
ROW_SIZE_V1 = 54


# ---------------------------------------------------------------------------------------------
# loop closures


def lio_sam_accepts(closure: Any) -> bool:
    """Whether LIO-SAM can use the closure: both submaps are keyframes of the current session
    (LIO-SAM looks stamps up among its own) and the query is strictly newer than the match."""
    same_session = int(closure.query_run_id) == int(closure.match_run_id)
    return same_session and int(closure.query_stamp_ns) > int(closure.match_stamp_ns)


def lio_sam_message(closure: Any) -> Float64MultiArray:
    """``[newer_stamp_s, older_stamp_s]`` (query, match) for LIO-SAM's
    ``lio_loop/loop_closure_detection``; publish only what :func:`lio_sam_accepts`."""
    newer, older = int(closure.query_stamp_ns), int(closure.match_stamp_ns)
    return Float64MultiArray(data=[ns_to_s(newer), ns_to_s(older)])


def loop_closures_message(closures: Sequence[LoopClosure]) -> Float64MultiArray:
    """The rich ``loop_closures`` record: one row of ``ROW_SIZE`` float64 per closure."""
    data: list[float] = []
    for closure in closures:
        data.extend(closure.to_row().values())
    msg = Float64MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label='closure', size=len(closures), stride=len(closures) * ROW_SIZE),
        MultiArrayDimension(label=LAYOUT_NAME, size=ROW_SIZE, stride=ROW_SIZE),
    ]
    msg.layout.data_offset = 0
    msg.data = data
    return msg


def decode_loop_closures(msg: Any) -> list[LoopClosure]:
    """A ``loop_closures`` message (version 2 or 1; sessions None for version 1) -> its
    records; a foreign layout raises ForestLPRError."""
    dims = list(msg.layout.dim)
    sizes = {LAYOUT_NAME: ROW_SIZE, LAYOUT_NAME_V1: ROW_SIZE_V1}
    if len(dims) != 2 or sizes.get(dims[1].label) != dims[1].size:
        labels = [d.label for d in dims]
        raise ForestLPRError(f'not a {LAYOUT_NAME} message: layout labels {labels!r}')
    row_size = int(dims[1].size)
    rows = int(dims[0].size)
    data = np.asarray(msg.data, dtype=np.float64)[msg.layout.data_offset :]
    if data.size != rows * row_size:
        raise ForestLPRError(
            f'{dims[1].label}: {data.size!r} values for {rows!r} rows of {row_size}'
        )
    names = LOOP_CLOSURE_FIELDS[:row_size]
    return [LoopClosure.from_row(dict(zip(names, row))) for row in data.reshape(rows, row_size)]


# ---------------------------------------------------------------------------------------------
# markers

VERIFIED_COLOR = ColorRGBA(r=0.1, g=0.85, b=0.2, a=1.0)
UNVERIFIED_COLOR = ColorRGBA(r=1.0, g=0.55, b=0.0, a=1.0)
SUBMAP_COLOR = ColorRGBA(r=0.6, g=0.6, b=0.6, a=0.8)


def _point(xyz: Iterable[float]) -> Point:
    x, y, z = (float(v) for v in xyz)
    return Point(x=x, y=y, z=z)


def _marker(frame_id: str, stamp: Time, namespace: str, kind: int, color: ColorRGBA) -> Marker:
    marker = Marker(ns=namespace, id=0, type=kind, action=Marker.ADD, color=color)
    marker.header.frame_id = frame_id
    marker.header.stamp = stamp
    marker.pose.orientation.w = 1.0
    return marker


def markers_message(
    pairs: Sequence[tuple[np.ndarray, np.ndarray, bool]],
    submap_positions: Sequence[np.ndarray],
    *,
    frame_id: str,
    stamp: Time,
    line_width: float = 0.3,
) -> MarkerArray:
    """MarkerArray of the whole picture so far (a state message, published latched).

    pairs: (query position (3,), match position (3,), verified) in the world frame, metres.
    submap_positions: world positions (3,) of the submaps seen, metres.
    """
    lines = _marker(frame_id, stamp, 'loop_closures', Marker.LINE_LIST, VERIFIED_COLOR)
    lines.scale.x = float(line_width)
    for query, match, verified in pairs:
        color = VERIFIED_COLOR if verified else UNVERIFIED_COLOR
        lines.points.extend([_point(query), _point(match)])
        lines.colors.extend([color, color])

    submaps = _marker(frame_id, stamp, 'submaps', Marker.SPHERE_LIST, SUBMAP_COLOR)
    submaps.scale.x = submaps.scale.y = submaps.scale.z = 2.0 * float(line_width)
    submaps.points = [_point(p) for p in submap_positions]
    return MarkerArray(markers=[lines, submaps])


# ---------------------------------------------------------------------------------------------
# diagnostics

LEVELS = {
    'ok': DiagnosticStatus.OK,
    'warn': DiagnosticStatus.WARN,
    'error': DiagnosticStatus.ERROR,
}


def _format_value(value: Any) -> str:
    if isinstance(value, float):
        return 'nan' if math.isnan(value) else f'{value:.3f}'
    return str(value)


def diagnostics_message(
    *,
    stamp: Time,
    name: str,
    hardware_id: str,
    level: str,
    message: str,
    values: Mapping[str, Any],
) -> DiagnosticArray:
    """One DiagnosticStatus with ``values`` as string key/values (floats with 3 decimals)."""
    status = DiagnosticStatus(
        level=LEVELS[level],
        name=name,
        message=message,
        hardware_id=hardware_id,
        values=[KeyValue(key=str(k), value=_format_value(v)) for k, v in values.items()],
    )
    array = DiagnosticArray(status=[status])
    array.header.stamp = stamp
    return array


def diagnostics_values(msg: Any) -> dict[str, str]:
    """The key/values of the first status of a DiagnosticArray (for tests and tools)."""
    if not msg.status:
        return {}
    return {kv.key: kv.value for kv in msg.status[0].values}
