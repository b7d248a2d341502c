"""lpr_node's plumbing that needs no node: the bounded submap queue, the odometry pose
buffer, the latency window and the PointCloud2 / Pose conversions with their checks.

Kept apart from forestlpr_ros.ros.node so that each is unit-tested directly, without a
ROS graph; only :func:`submap_points` and :func:`pose_to_matrix` read ROS message fields.
"""

from __future__ import annotations

import bisect
import collections
import math
import threading
from typing import Any, NamedTuple

import numpy as np

from forestlpr_ros.errors import BadConfig, BadPointCloud
from forestlpr_ros.io.stamps import nearest_index


class SubmapItem(NamedTuple):
    """A validated submap waiting for the detector."""

    stamp_ns: int
    points: np.ndarray  # (N, 3) float32, submap frame, metres
    frame_id: str
    received: float  # time.monotonic() when the message arrived


class BoundedQueue:
    """Thread-safe FIFO of at most ``capacity`` items. ``put`` never blocks: when full it drops
    the oldest item (a late submap is worth more than a stale one) and returns it."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise BadConfig(f'queue capacity must be >= 1, got {capacity!r}')
        self.capacity = int(capacity)
        self._items: collections.deque = collections.deque()
        self._cond = threading.Condition()
        self._closed = False

    def put(self, item: Any) -> Any | None:
        with self._cond:
            dropped = None
            if len(self._items) >= self.capacity:
                dropped = self._items.popleft()
            self._items.append(item)
            self._cond.notify()
            return dropped

    def get(self, timeout: float | None = None) -> Any | None:
        """The oldest item, or None after ``timeout`` seconds or once closed and empty."""
        with self._cond:
            if not self._items and not self._closed:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    def clear(self) -> int:
        with self._cond:
            count = len(self._items)
            self._items.clear()
            return count

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class PoseBuffer:
    """Recent odometry poses by stamp, for attaching a pose to a submap by nearest stamp."""

    def __init__(self, max_len: int = 20_000) -> None:
        self._stamps: list[int] = []
        self._poses: list[np.ndarray] = []
        self._max_len = max_len
        self._lock = threading.Lock()

    def add(self, stamp_ns: int, pose: np.ndarray) -> None:
        with self._lock:
            index = bisect.bisect_right(self._stamps, stamp_ns)
            self._stamps.insert(index, int(stamp_ns))
            self._poses.insert(index, pose)
            if len(self._stamps) > self._max_len:
                cut = len(self._stamps) - self._max_len
                del self._stamps[:cut]
                del self._poses[:cut]

    def nearest(self, stamp_ns: int, tolerance_ns: int) -> np.ndarray | None:
        """The pose whose stamp is nearest ``stamp_ns`` if within ``tolerance_ns``, else None."""
        with self._lock:
            best = nearest_index(self._stamps, stamp_ns, tolerance_ns)
            return None if best is None else self._poses[best].copy()

    def __len__(self) -> int:
        return len(self._stamps)


def pose_to_matrix(pose: Any) -> np.ndarray:
    """geometry_msgs/Pose -> (4, 4) float64 world_T_child."""
    from scipy.spatial.transform import Rotation

    q = pose.orientation
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    norm = np.linalg.norm(quat)
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f'odometry orientation is not a rotation: {quat.tolist()!r}')
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_quat(quat / norm).as_matrix()
    matrix[:3, 3] = (pose.position.x, pose.position.y, pose.position.z)
    if not np.all(np.isfinite(matrix)):
        raise ValueError('odometry position is not finite')
    return matrix


def submap_points(msg: Any, max_points: int) -> np.ndarray:
    """A PointCloud2 -> (N, 3) float32 finite points, or BadPointCloud with the reason.

    The point count is checked against ``max_points`` before any conversion, so a 10M-point
    cloud costs nothing but its deserialisation. NaN/inf points are dropped; a cloud with no
    finite point left is rejected.
    """
    from forestlpr_ros.io.pointcloud2 import cloud_to_xyz

    declared = int(msg.width) * int(msg.height)
    if declared > max_points:
        raise BadPointCloud(
            f'{declared!r} points ({msg.width!r} x {msg.height!r}) exceed node.max_points '
            f'{max_points!r}'
        )
    if declared == 0:
        raise BadPointCloud('empty cloud (width * height = 0)')
    try:
        points = cloud_to_xyz(msg)
    except BadPointCloud:
        raise
    except Exception as err:  # a malformed message must never reach the executor
        raise BadPointCloud(f'unreadable PointCloud2 ({type(err).__name__}: {err})') from err
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if points.shape[0] == 0:
        raise BadPointCloud(f'no finite point among {declared!r}')
    return points


class LatencyWindow:
    """The last ``size`` values of each named latency, for p50 / p95 in diagnostics."""

    def __init__(self, size: int = 200) -> None:
        self._values: dict[str, collections.deque] = {}
        self._size = size
        self._lock = threading.Lock()

    def add(self, name: str, value_ms: float) -> None:
        with self._lock:
            window = self._values.setdefault(name, collections.deque(maxlen=self._size))
            window.append(float(value_ms))

    def percentile(self, name: str, q: float) -> float:
        with self._lock:
            values = list(self._values.get(name, ()))
        return float(np.percentile(values, q)) if values else math.nan

    def names(self) -> list[str]:
        with self._lock:
            return list(self._values)
