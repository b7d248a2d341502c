"""LoopClosure -> ROS messages and back (no DDS): the LIO-SAM layout, the rich record, the
markers and the diagnostics, checked by value; the record survives CDR serialisation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from scipy.spatial.transform import Rotation
from std_msgs.msg import Float64MultiArray

from forestlpr_ros.errors import ForestLPRError
from forestlpr_ros.loop_closure.types import LoopClosure
from forestlpr_ros.ros import messages


def _closure(query_id=41, match_id=7, yaw=0.8, verified=True, **extra) -> LoopClosure:
    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_euler('z', yaw).as_matrix()
    transform[:3, 3] = (1.25, -0.5, 0.05)
    covariance = np.diag([0.01, 0.02, 0.03, 0.001, 0.002, 0.003])
    covariance[0, 1] = covariance[1, 0] = 0.004
    values = dict(
        query_id=query_id,
        match_id=match_id,
        query_stamp_ns=1_700_000_123_456_789_012,
        match_stamp_ns=1_700_000_001_000_000_001,
        distance=0.2125,
        verified=verified,
        fitness=0.87,
        rmse=0.11,
        transform=transform,
        covariance=covariance,
        yaw_rad=yaw,
    )
    values.update(extra)
    return LoopClosure(**values)


def test_time_conversions_are_exact():
    stamp = 1_700_000_123_456_789_012
    time = messages.ns_to_time(stamp)
    assert (time.sec, time.nanosec) == (1_700_000_123, 456_789_012)
    assert messages.time_to_ns(time) == stamp
    assert messages.ns_to_s(stamp) == pytest.approx(1_700_000_123.456789012, abs=1e-6)
    with pytest.raises(ValueError):
        messages.ns_to_time(-1)


def test_lio_sam_message_is_newer_then_older_seconds():
    closure = _closure()
    msg = messages.lio_sam_message(closure)
    assert isinstance(msg, Float64MultiArray)
    assert len(msg.data) == 2
    assert msg.data[0] == pytest.approx(1_700_000_123.456789012, abs=1e-6)
    assert msg.data[1] == pytest.approx(1_700_000_001.000000001, abs=1e-6)
    assert msg.data[0] > msg.data[1]
    assert list(msg.layout.dim) == []


def test_lio_sam_accepts_only_newer_closures_of_one_session():
    assert messages.lio_sam_accepts(_closure())
    assert not messages.lio_sam_accepts(_closure(query_run_id=1, match_run_id=0))
    same_stamp = _closure(match_stamp_ns=1_700_000_123_456_789_012)
    assert not messages.lio_sam_accepts(same_stamp)  # [t, t] is no loop for LIO-SAM
    newer_match = _closure(match_stamp_ns=1_700_000_200_000_000_000)
    assert not messages.lio_sam_accepts(newer_match)
    # the message itself keeps (query, match) and never swaps them
    assert (
        messages.lio_sam_message(newer_match).data[1]
        > messages.lio_sam_message(newer_match).data[0]
    )


def test_rich_record_round_trips_through_cdr():
    closures = [
        _closure(),
        _closure(query_id=42, match_id=8, yaw=-2.5, verified=False, query_run_id=3),
    ]
    msg = messages.loop_closures_message(closures)
    assert [d.label for d in msg.layout.dim] == ['closure', 'forestlpr_loop_closure_v2']
    assert [d.size for d in msg.layout.dim] == [2, 56]
    assert msg.layout.dim[0].stride == 112
    assert len(msg.data) == 2 * messages.ROW_SIZE == 112
    wire = deserialize_message(serialize_message(msg), Float64MultiArray)
    decoded = messages.decode_loop_closures(wire)
    assert len(decoded) == 2
    for original, back in zip(closures, decoded):
        assert back.query_id == original.query_id
        assert back.match_id == original.match_id
        assert back.query_stamp_ns == original.query_stamp_ns  # exact to the nanosecond
        assert back.match_stamp_ns == original.match_stamp_ns
        assert back.distance == pytest.approx(original.distance)
        assert back.verified is original.verified
        assert back.fitness == pytest.approx(original.fitness)
        assert back.rmse == pytest.approx(original.rmse)
        assert back.yaw_rad == pytest.approx(original.yaw_rad)
        np.testing.assert_allclose(back.transform, original.transform, atol=1e-12)
        np.testing.assert_allclose(back.covariance, original.covariance)
        assert back.query_session == original.query_run_id
        assert back.match_session == original.match_run_id
    # column meanings, read straight from the array
    row = np.asarray(wire.data[:56])
    assert row[messages.LOOP_CLOSURE_FIELDS.index('x')] == 1.25
    second = np.asarray(wire.data[56:])
    assert (second[54], second[55]) == (3.0, 0.0)  # query_session, match_session
    assert row[messages.LOOP_CLOSURE_FIELDS.index('cov_01')] == 0.004
    qz, qw = row[16], row[17]
    assert 2 * math.atan2(qz, qw) == pytest.approx(0.8)


def test_decode_rejects_foreign_layouts():
    with pytest.raises(ForestLPRError, match='not a forestlpr_loop_closure_v2'):
        messages.decode_loop_closures(Float64MultiArray(data=[1.0, 2.0]))
    msg = messages.loop_closures_message([_closure()])
    msg.data = list(msg.data)[:-1]
    with pytest.raises(ForestLPRError, match='55'):
        messages.decode_loop_closures(msg)


def test_version_1_records_still_decode_without_sessions():
    msg = messages.loop_closures_message([_closure()])
    msg.layout.dim[1].label = 'forestlpr_loop_closure_v1'
    msg.layout.dim[1].size = msg.layout.dim[1].stride = 54
    msg.layout.dim[0].stride = 54
    msg.data = list(msg.data)[:54]
    (back,) = messages.decode_loop_closures(msg)
    assert back.query_stamp_ns == 1_700_000_123_456_789_012
    assert back.query_session is None and back.match_session is None
    msg.layout.dim[1].size = 56  # a v1 label with a v2 row is no known layout
    with pytest.raises(ForestLPRError, match='not a'):
        messages.decode_loop_closures(msg)


def test_empty_record_decodes_to_nothing():
    assert messages.decode_loop_closures(messages.loop_closures_message([])) == []


def test_markers_join_matched_positions():
    pairs = [
        (np.array([10.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), True),
        (np.array([5.0, 5.0, 1.0]), np.array([4.0, 4.0, 1.0]), False),
    ]
    positions = [np.array([0.0, 0.0, 0.0]), np.array([10.0, 0.0, 0.0])]
    msg = messages.markers_message(pairs, positions, frame_id='map', stamp=messages.ns_to_time(5))
    lines, submaps = msg.markers
    assert lines.type == lines.LINE_LIST and lines.ns == 'loop_closures'
    assert [(p.x, p.y, p.z) for p in lines.points] == [
        (10.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        (5.0, 5.0, 1.0),
        (4.0, 4.0, 1.0),
    ]
    assert lines.colors[0] == messages.VERIFIED_COLOR
    assert lines.colors[2] == messages.UNVERIFIED_COLOR
    assert lines.header.frame_id == 'map' and lines.header.stamp.nanosec == 5
    assert submaps.type == submaps.SPHERE_LIST and len(submaps.points) == 2


def test_diagnostics_carry_values_as_strings():
    msg = messages.diagnostics_message(
        stamp=messages.ns_to_time(0),
        name='lpr_node: loop closure',
        hardware_id='/lpr_node',
        level='warn',
        message='1 dropped',
        values={'queue_depth': 3, 'latency_ms.total.p50': 12.34567, 'p95': math.nan},
    )
    status = msg.status[0]
    assert status.level == status.WARN
    assert messages.diagnostics_values(msg) == {
        'queue_depth': '3',
        'latency_ms.total.p50': '12.346',
        'p95': 'nan',
    }
