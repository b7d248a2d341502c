"""rosbag2 sequence bags (MCAP or sqlite3) with rosbags: no ROS installation needed.

A *sequence bag* holds one submap per key scan and its ground-truth pose:

- ``/submap``: sensor_msgs/msg/PointCloud2, ``header.frame_id = 'submap'`` (sensor at the
  origin), ``header.stamp`` = key-scan time; packed float32 x, y, z[, intensity].
- ``/odom``: nav_msgs/msg/Odometry with the same stamps, ``frame_id = 'map'``,
  ``child_frame_id = 'submap'``: the pose is world_T_submap; covariances and twist are zero
  (ground truth, not an estimate).

Both are written at bag time = stamp, odometry first. A bag is a folder (metadata.yaml plus
the .mcap/.db3 file); it is written into a hidden temp folder beside the target and renamed
into place, so a crash never leaves a half bag under the target name.

The reader takes any bag with a PointCloud2 topic; odometry (nav_msgs/Odometry or
geometry_msgs/PoseStamped) is matched to each submap by the nearest stamp within a tolerance.
Stamps are int nanoseconds throughout.
"""

from __future__ import annotations

import contextlib
import functools
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np

from forestlpr_ros.errors import BadDataset, BadPointCloud
from forestlpr_ros.io.pointcloud2 import cloud_to_xyz, xyz_to_cloud_fields
from forestlpr_ros.io.poses import pose_from_xyz_quat, pose_to_xyz_quat
from forestlpr_ros.io.stamps import NS_PER_S, join_ns, nearest_index, split_ns

POINTCLOUD2 = 'sensor_msgs/msg/PointCloud2'
ODOMETRY = 'nav_msgs/msg/Odometry'
POSE_STAMPED = 'geometry_msgs/msg/PoseStamped'
POSE_TYPES = (ODOMETRY, POSE_STAMPED)
STORAGES = ('mcap', 'sqlite3')


class BagSubmap(NamedTuple):
    """One submap read from a bag: stamp (int ns), points (N, 3) float32 in the submap frame
    (NaN points dropped) and world_T_submap (4, 4) float64, or None without a matching pose."""

    stamp_ns: int
    points: np.ndarray
    pose: np.ndarray | None


class BagTopic(NamedTuple):
    """A topic of a bag: its message type and how many messages it holds."""

    msgtype: str | None
    count: int


@functools.lru_cache(maxsize=1)
def typestore():
    """The ROS 2 Jazzy message types of rosbags (built once; building takes ~0.1 s)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _time(stamp_ns: int):
    if stamp_ns < 0:
        raise BadDataset(f'stamp {stamp_ns!r} ns is negative; bag stamps start at 0')
    seconds, nanoseconds = split_ns(stamp_ns)
    return typestore().types['builtin_interfaces/msg/Time'](sec=seconds, nanosec=nanoseconds)


def _cloud_message(points: np.ndarray, stamp_ns: int, frame_id: str):
    types = typestore().types
    try:
        layout = xyz_to_cloud_fields(np.asarray(points))
    except BadPointCloud as err:
        raise BadDataset(f'submap at stamp {stamp_ns} ns cannot be stored: {err}') from err
    header = types['std_msgs/msg/Header'](stamp=_time(stamp_ns), frame_id=frame_id)
    fields = [
        types['sensor_msgs/msg/PointField'](
            name=field.name, offset=field.offset, datatype=field.datatype, count=field.count
        )
        for field in layout.fields
    ]
    return types[POINTCLOUD2](
        header=header,
        height=layout.height,
        width=layout.width,
        fields=fields,
        is_bigendian=layout.is_bigendian,
        point_step=layout.point_step,
        row_step=layout.row_step,
        data=np.frombuffer(layout.data, dtype=np.uint8),
        is_dense=layout.is_dense,
    )


def _odometry_message(pose: np.ndarray, stamp_ns: int, world_frame_id: str, frame_id: str):
    types = typestore().types
    position, quaternion = pose_to_xyz_quat(pose)
    vector = types['geometry_msgs/msg/Vector3']
    return types[ODOMETRY](
        header=types['std_msgs/msg/Header'](stamp=_time(stamp_ns), frame_id=world_frame_id),
        child_frame_id=frame_id,
        pose=types['geometry_msgs/msg/PoseWithCovariance'](
            pose=types['geometry_msgs/msg/Pose'](
                position=types['geometry_msgs/msg/Point'](*position.tolist()),
                orientation=types['geometry_msgs/msg/Quaternion'](*quaternion.tolist()),
            ),
            covariance=np.zeros(36, dtype=np.float64),
        ),
        twist=types['geometry_msgs/msg/TwistWithCovariance'](
            twist=types['geometry_msgs/msg/Twist'](
                linear=vector(0.0, 0.0, 0.0), angular=vector(0.0, 0.0, 0.0)
            ),
            covariance=np.zeros(36, dtype=np.float64),
        ),
    )


def write_sequence_bag(
    path: str | os.PathLike,
    stamps_ns: np.ndarray | list[int],
    clouds: Iterable[np.ndarray],
    poses: np.ndarray | None,
    *,
    submap_topic: str = '/submap',
    odom_topic: str = '/odom',
    frame_id: str = 'submap',
    world_frame_id: str = 'map',
    storage: str = 'mcap',
    overwrite: bool = False,
) -> Path:
    """Write a sequence bag folder at ``path``; returns the path.

    ``stamps_ns`` (N,) int ns; ``clouds`` yields N arrays (N_i, 3) or (N_i, 4) (x, y, z
    [, intensity]) in the submap frame and may be a generator (one cloud in memory at a time);
    ``poses`` (N, 4, 4) world_T_submap, or None for a bag without ``odom_topic``.
    ``storage`` is 'mcap' or 'sqlite3'. An existing ``path`` is an error unless ``overwrite``
    and it is a bag folder (has metadata.yaml).
    """
    from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

    path = Path(path)
    if storage not in STORAGES:
        raise BadDataset(f'bag storage {storage!r} is not one of {list(STORAGES)!r}')
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    if poses is not None:
        poses = np.asarray(poses, dtype=np.float64)
        if poses.shape != (stamps.shape[0], 4, 4):
            raise BadDataset(
                f'poses have shape {poses.shape!r}; expected ({stamps.shape[0]}, 4, 4) '
                f'to match the stamps'
            )
    if path.exists() and not (overwrite and (path / 'metadata.yaml').is_file()):
        reason = 'is not a bag folder' if overwrite else 'exists already (overwrite=False)'
        raise BadDataset(f'cannot write bag {str(path)!r}: it {reason}')

    path.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f'.{path.name}.', dir=path.parent))
    try:
        plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
        store = typestore()
        written = 0
        with Writer(staging / path.name, version=9, storage_plugin=plugin) as writer:
            cloud_connection = writer.add_connection(submap_topic, POINTCLOUD2, typestore=store)
            odom_connection = None
            if poses is not None:
                odom_connection = writer.add_connection(odom_topic, ODOMETRY, typestore=store)
            for index, cloud in enumerate(clouds):
                if index >= stamps.shape[0]:
                    raise BadDataset(f'more clouds than the {stamps.shape[0]} stamps')
                stamp = int(stamps[index])
                if odom_connection is not None:
                    odometry = _odometry_message(poses[index], stamp, world_frame_id, frame_id)
                    writer.write(odom_connection, stamp, store.serialize_cdr(odometry, ODOMETRY))
                message = _cloud_message(cloud, stamp, frame_id)
                writer.write(cloud_connection, stamp, store.serialize_cdr(message, POINTCLOUD2))
                written += 1
        if written != stamps.shape[0]:
            raise BadDataset(f'{written} clouds for {stamps.shape[0]} stamps')
        if path.exists():
            old = staging / '.old'
            os.replace(path, old)
        os.replace(staging / path.name, path)
    except WriterError as err:
        raise BadDataset(f'cannot write bag {str(path)!r}: {err}') from err
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return path


# --------------------------------------------------------------------------------------------
# Reading


@contextlib.contextmanager
def _open_reader(path: Path) -> Iterator[object]:
    from rosbags.rosbag2 import Reader, ReaderError

    if not path.exists():
        raise BadDataset(f'bag {str(path)!r} does not exist')
    try:
        reader = Reader(path)
        reader.open()
    except (ReaderError, OSError, ValueError, KeyError, TypeError) as err:
        raise BadDataset(f'cannot open bag {str(path)!r}: {err}') from err
    try:
        yield reader
    except (ReaderError, OSError) as err:
        raise BadDataset(f'cannot read bag {str(path)!r}: {err}') from err
    finally:
        reader.close()


def bag_topics(path: str | os.PathLike) -> dict[str, BagTopic]:
    """Topic name -> BagTopic(msgtype, count) for a bag folder (or a bare .mcap / .db3 file)."""
    with _open_reader(Path(path)) as reader:
        return {
            topic: BagTopic(info.msgtype, int(info.msgcount))
            for topic, info in sorted(reader.topics.items())
        }


def _stamp_ns(message: object, bag_time_ns: int) -> int:
    """Header stamp in ns; the bag time when the header stamp is zero (unset)."""
    stamp = message.header.stamp
    stamp_ns = join_ns(stamp.sec, stamp.nanosec)
    return stamp_ns if stamp_ns else int(bag_time_ns)


def _deserialize(rawdata: bytes, msgtype: str, topic: str, bag_time_ns: int, path: Path):
    from rosbags.serde import SerdeError

    try:
        return typestore().deserialize_cdr(rawdata, msgtype)
    except (SerdeError, ValueError, KeyError) as err:
        raise BadDataset(
            f'bag {str(path)!r}: {topic!r} message at {bag_time_ns} ns cannot be decoded: {err}'
        ) from err


def _read_poses(reader, topic: str, msgtype: str, path: Path) -> tuple[np.ndarray, np.ndarray]:
    connections = [c for c in reader.connections if c.topic == topic]
    stamps, positions, quaternions = [], [], []
    for _, bag_time, rawdata in reader.messages(connections=connections):
        message = _deserialize(rawdata, msgtype, topic, bag_time, path)
        pose = message.pose.pose if msgtype == ODOMETRY else message.pose
        stamps.append(_stamp_ns(message, bag_time))
        positions.append((pose.position.x, pose.position.y, pose.position.z))
        q = pose.orientation
        quaternions.append((q.x, q.y, q.z, q.w))
    if not stamps:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4))
    order = np.argsort(np.asarray(stamps, dtype=np.int64), kind='stable')
    try:
        poses = pose_from_xyz_quat(np.asarray(positions), np.asarray(quaternions))
    except ValueError as err:
        raise BadDataset(f'bag {str(path)!r}: {topic!r} holds a bad pose: {err}') from err
    return np.asarray(stamps, dtype=np.int64)[order], poses[order]


def read_bag_submaps(
    path: str | os.PathLike,
    topic: str = '/submap',
    odom_topic: str | None = '/odom',
    *,
    pose_tolerance_s: float = 0.01,
) -> Iterator[BagSubmap]:
    """Iterate the submaps of a bag in bag-time order -> BagSubmap(stamp_ns, points, pose).

    The bag and its topics are checked when this is called (BadDataset for a missing or
    unreadable bag, a missing ``topic`` or one that is not PointCloud2); the clouds are then
    decoded one at a time as the iterator advances. ``pose`` is the ``odom_topic`` pose whose
    stamp is nearest the submap's within ``pose_tolerance_s``, None otherwise (and always None
    when the bag has no such topic or ``odom_topic`` is None). A message whose cloud cannot be
    decoded raises BadDataset naming its stamp.
    """
    path = Path(path)
    tolerance_ns = int(round(pose_tolerance_s * NS_PER_S))
    with _open_reader(path) as reader:
        topics = reader.topics
        if topic not in topics:
            raise BadDataset(
                f'bag {str(path)!r} has no topic {topic!r}; its topics are {sorted(topics)!r}'
            )
        if topics[topic].msgtype != POINTCLOUD2:
            raise BadDataset(
                f'bag {str(path)!r} topic {topic!r} is {topics[topic].msgtype!r}, '
                f'not {POINTCLOUD2!r}'
            )
        pose_stamps, poses = np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4))
        if odom_topic is not None and odom_topic in topics:
            pose_type = topics[odom_topic].msgtype
            if pose_type not in POSE_TYPES:
                raise BadDataset(
                    f'bag {str(path)!r} topic {odom_topic!r} is {pose_type!r}, not one of '
                    f'{list(POSE_TYPES)!r}'
                )
            pose_stamps, poses = _read_poses(reader, odom_topic, pose_type, path)
    return _iterate_submaps(path, topic, pose_stamps, poses, tolerance_ns)


def _iterate_submaps(
    path: Path, topic: str, pose_stamps: np.ndarray, poses: np.ndarray, tolerance_ns: int
) -> Iterator[BagSubmap]:
    with _open_reader(path) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        for _, bag_time, rawdata in reader.messages(connections=connections):
            message = _deserialize(rawdata, POINTCLOUD2, topic, bag_time, path)
            stamp_ns = _stamp_ns(message, bag_time)
            try:
                points = cloud_to_xyz(message)
            except BadPointCloud as err:
                raise BadDataset(
                    f'bag {str(path)!r}: {topic!r} cloud at {stamp_ns} ns is bad: {err}'
                ) from err
            nearest = nearest_index(pose_stamps, stamp_ns, tolerance_ns)
            pose = None if nearest is None else poses[nearest].copy()
            yield BagSubmap(stamp_ns, points, pose)
