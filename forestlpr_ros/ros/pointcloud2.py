"""rclpy sensor_msgs/PointCloud2 <-> numpy, on top of the ROS-free forestlpr_ros.io.pointcloud2.

Stamps are int nanoseconds in the core and builtin_interfaces/Time here at the ROS edge.
"""

from __future__ import annotations

import array

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import PointCloud2, PointField

from forestlpr_ros.io.pointcloud2 import (
    CloudLayout,
    cloud_to_array,
    cloud_to_xyz,
    xyz_to_cloud_fields,
)
from forestlpr_ros.io.stamps import join_ns, split_ns


def ns_to_time(stamp_ns: int) -> Time:
    """int ns -> builtin_interfaces/Time (sec, nanosec), exact; negative stamps are refused."""
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise ValueError(f'stamp {stamp_ns!r} ns is negative; ROS time starts at 0')
    seconds, nanoseconds = split_ns(stamp_ns)
    return Time(sec=seconds, nanosec=nanoseconds)


def time_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time (or anything with sec, nanosec) -> int ns."""
    return join_ns(stamp.sec, stamp.nanosec)


def layout_to_msg(
    layout: CloudLayout, *, frame_id: str = 'submap', stamp_ns: int = 0
) -> PointCloud2:
    """Wrap a CloudLayout into a sensor_msgs/PointCloud2 with header (frame_id, stamp)."""
    msg = PointCloud2()
    msg.header.frame_id = frame_id
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.height = layout.height
    msg.width = layout.width
    msg.fields = [
        PointField(
            name=field.name, offset=field.offset, datatype=field.datatype, count=field.count
        )
        for field in layout.fields
    ]
    msg.is_bigendian = layout.is_bigendian
    msg.point_step = layout.point_step
    msg.row_step = layout.row_step
    # array.array('B', bytes) is the fast path: rclpy takes it without a per-byte check.
    msg.data = array.array('B', layout.data)
    msg.is_dense = layout.is_dense
    return msg


def numpy_to_pointcloud2(
    points: np.ndarray,
    *,
    frame_id: str = 'submap',
    stamp_ns: int = 0,
    field_names: tuple[str, ...] | list[str] | None = None,
) -> PointCloud2:
    """(N, 3) / (N, 4) / (N, K) with field_names / structured points -> PointCloud2.

    Plain arrays become packed float32 fields (x, y, z[, intensity]); structured arrays keep
    their dtypes and offsets. ``stamp_ns`` is the header stamp in int nanoseconds.
    """
    layout = xyz_to_cloud_fields(points, field_names=field_names)
    return layout_to_msg(layout, frame_id=frame_id, stamp_ns=stamp_ns)


def pointcloud2_to_xyz(msg: PointCloud2) -> np.ndarray:
    """PointCloud2 -> (N, 3) float32 x, y, z in the message frame, NaN/inf points dropped."""
    return cloud_to_xyz(msg)


def pointcloud2_to_array(msg: PointCloud2, *, organised: bool = False) -> np.ndarray:
    """PointCloud2 -> structured array of every field (see io.pointcloud2.cloud_to_array)."""
    return cloud_to_array(msg, organised=organised)


__all__ = [
    'layout_to_msg',
    'ns_to_time',
    'numpy_to_pointcloud2',
    'pointcloud2_to_array',
    'pointcloud2_to_xyz',
    'time_to_ns',
]
