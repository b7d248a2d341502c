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
from typing import Any, NamedTuple

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA, Float64MultiArray, MultiArrayDimension
from visualization_msgs.msg import Marker, MarkerArray

from forestlpr_ros.errors import ForestLPRError

LAYOUT_NAME = 'forestlpr_loop_closure_v2'
LAYOUT_NAME_V1 = 'forestlpr_loop_closure_v1'

LOOP_CLOSURE_FIELDS: tuple[str, ...] = (
    'query_id',
    'match_id',
    'query_stamp_sec',
    'query_stamp_nanosec',
    'match_stamp_sec',
    'match_stamp_nanosec',
    'distance',
    'verified',
    'fitness',
    'rmse',
    'yaw_rad',
    'x',
    'y',
    'z',
    'qx',
    'qy',
    'qz',
    'qw',
    *(f'cov_{row}{col}' for row in range(6) for col in range(6)),
    'query_session',
    'match_session',
)
ROW_SIZE = len(LOOP_CLOSURE_FIELDS)  # 56
ROW_SIZE_V1 = 54

NS_PER_S = 1_000_000_000


class DecodedLoopClosure(NamedTuple):
    """One row of a ``loop_closures`` message, back in the core's units."""

    query_id: int
    match_id: int
    query_stamp_ns: int
    match_stamp_ns: int
    distance: float
    verified: bool
    fitness: float
    rmse: float
    yaw_rad: float
    transform: np.ndarray  # (4, 4) float64, T_match_query
    covariance: np.ndarray  # (6, 6) float64
    query_session: int | None = None  # None: a version 1 record
    match_session: int | None = None


# ---------------------------------------------------------------------------------------------
# time


def ns_to_time(stamp_ns: int) -> Time:
    """int nanoseconds -> builtin_interfaces/Time (exact)."""
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise ValueError(f'stamp must be >= 0 ns, got {stamp_ns!r}')
    return Time(sec=stamp_ns // NS_PER_S, nanosec=stamp_ns % NS_PER_S)


def time_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (anything with .sec and .nanosec) -> int nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_s(stamp_ns: int) -> float:
    """int nanoseconds -> float seconds as LIO-SAM reads header stamps (sec + nsec * 1e-9)."""
    stamp_ns = int(stamp_ns)
    return stamp_ns // NS_PER_S + (stamp_ns % NS_PER_S) * 1e-9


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


def _closure_row(closure: Any) -> list[float]:
    transform = np.asarray(closure.transform, dtype=np.float64).reshape(4, 4)
    covariance = np.asarray(closure.covariance, dtype=np.float64).reshape(6, 6)
    from scipy.spatial.transform import Rotation  # here: scipy costs lpr_node's checks 0.4 s

    quat = Rotation.from_matrix(transform[:3, :3]).as_quat()  # x, y, z, w
    if quat[3] < 0:  # one canonical sign
        quat = -quat
    query_ns, match_ns = int(closure.query_stamp_ns), int(closure.match_stamp_ns)
    fitness = closure.fitness if closure.fitness is not None else math.nan
    rmse = closure.rmse if closure.rmse is not None else math.nan
    return [
        float(closure.query_id),
        float(closure.match_id),
        float(query_ns // NS_PER_S),
        float(query_ns % NS_PER_S),
        float(match_ns // NS_PER_S),
        float(match_ns % NS_PER_S),
        float(closure.distance),
        1.0 if closure.verified else 0.0,
        float(fitness),
        float(rmse),
        float(closure.yaw_rad),
        *(float(v) for v in transform[:3, 3]),
        *(float(v) for v in quat),
        *(float(v) for v in covariance.reshape(-1)),
        float(closure.query_run_id),
        float(closure.match_run_id),
    ]


def loop_closures_message(closures: Sequence[Any]) -> Float64MultiArray:
    """The rich ``loop_closures`` record: one row of ``ROW_SIZE`` float64 per closure."""
    data: list[float] = []
    for closure in closures:
        data.extend(_closure_row(closure))
    msg = Float64MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label='closure', size=len(closures), stride=len(closures) * ROW_SIZE),
        MultiArrayDimension(label=LAYOUT_NAME, size=ROW_SIZE, stride=ROW_SIZE),
    ]
    msg.layout.data_offset = 0
    msg.data = data
    return msg


def decode_loop_closures(msg: Any) -> list[DecodedLoopClosure]:
    """A ``loop_closures`` message (version 2 or 1) -> its rows; a foreign layout raises
    ForestLPRError."""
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
    from scipy.spatial.transform import Rotation

    out = []
    for row in data.reshape(rows, row_size):
        sessions = (int(row[54]), int(row[55])) if row_size == ROW_SIZE else (None, None)
        transform = np.eye(4)
        transform[:3, :3] = Rotation.from_quat(row[14:18]).as_matrix()
        transform[:3, 3] = row[11:14]
        out.append(
            DecodedLoopClosure(
                query_id=int(row[0]),
                match_id=int(row[1]),
                query_stamp_ns=int(row[2]) * NS_PER_S + int(row[3]),
                match_stamp_ns=int(row[4]) * NS_PER_S + int(row[5]),
                distance=float(row[6]),
                verified=bool(row[7] >= 0.5),
                fitness=float(row[8]),
                rmse=float(row[9]),
                yaw_rad=float(row[10]),
                transform=transform,
                covariance=row[18:54].reshape(6, 6).copy(),
                query_session=sessions[0],
                match_session=sessions[1],
            )
        )
    return out


# ---------------------------------------------------------------------------------------------
# markers

VERIFIED_COLOR = ColorRGBA(r=0.1, g=0.85, b=0.2, a=1.0)
UNVERIFIED_COLOR = ColorRGBA(r=1.0, g=0.55, b=0.0, a=1.0)
SUBMAP_COLOR = ColorRGBA(r=0.6, g=0.6, b=0.6, a=0.8)


def _point(xyz: Iterable[float]) -> Point:
    x, y, z = (float(v) for v in xyz)
    return Point(x=x, y=y, z=z)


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
    lines = Marker()
    lines.header.frame_id = frame_id
    lines.header.stamp = stamp
    lines.ns = 'loop_closures'
    lines.id = 0
    lines.type = Marker.LINE_LIST
    lines.action = Marker.ADD
    lines.pose.orientation.w = 1.0
    lines.scale.x = float(line_width)
    lines.color = VERIFIED_COLOR
    for query, match, verified in pairs:
        color = VERIFIED_COLOR if verified else UNVERIFIED_COLOR
        lines.points.extend([_point(query), _point(match)])
        lines.colors.extend([color, color])

    submaps = Marker()
    submaps.header.frame_id = frame_id
    submaps.header.stamp = stamp
    submaps.ns = 'submaps'
    submaps.id = 0
    submaps.type = Marker.SPHERE_LIST
    submaps.action = Marker.ADD
    submaps.pose.orientation.w = 1.0
    submaps.scale.x = submaps.scale.y = submaps.scale.z = 2.0 * float(line_width)
    submaps.color = SUBMAP_COLOR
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
