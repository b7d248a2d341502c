"""`forestlpr play`: publish a rosbag2's messages on their topics, for machines without
``ros2 bag play`` (our bags stay playable with it on a full ROS install).

The bag is read with rosbags' rosbag2 reader (MCAP or sqlite3; ROS 1 bags are not played)
and every message is published as the raw CDR bytes stored in the bag (rosbag2 keeps them
serialised, encapsulation header included) through an rclpy publisher of the real message
type: no deserialisation, so a 300k-point cloud costs only its copy. Messages are paced by
their bag timestamps divided by ``rate``. The publishers are RELIABLE by default, so large
clouds arrive (a lost fragment of a best-effort sample loses the whole cloud).

As ``ros2 bag play`` does: ``clock_hz`` publishes ``/clock`` (rosgraph_msgs/Clock, best
effort depth 1 like rclcpp's ClockQoS) with the bag time of the moment, so nodes with
``use_sim_time`` run their timers on it; ``remaps`` renames topics (``/submap`` ->
``/robot/submap`` feeds a namespaced node); ``loop`` plays the bag again and again, its
time starting over each pass.
"""

from __future__ import annotations

import importlib
import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from forestlpr_ros.errors import BadConfig, BadDataset
from forestlpr_ros.io.stamps import NS_PER_S
from forestlpr_ros.ros import qos

LOGGER = logging.getLogger(__name__)


@dataclass
class PlayStats:
    """What one playback did."""

    published: dict[str, int] = field(default_factory=dict)  # topic -> messages
    skipped_topics: list[str] = field(default_factory=list)  # types rclpy cannot import
    duration_s: float = 0.0  # wall time of the playback
    bag_duration_s: float = 0.0  # first to last message in the bag
    passes: int = 0  # complete passes through the bag
    clock_messages: int = 0  # /clock messages published

    @property
    def total(self) -> int:
        return sum(self.published.values())


def message_class(msgtype: str) -> type:
    """``'sensor_msgs/msg/PointCloud2'`` -> the rclpy message class (ImportError if absent)."""
    parts = msgtype.split('/')
    if len(parts) == 2:  # ROS 1 style 'pkg/Name'
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3:
        raise ImportError(f'not a ROS 2 message type name: {msgtype!r}')
    package, kind, name = parts
    module = importlib.import_module(f'{package}.{kind}')
    try:
        return getattr(module, name)
    except AttributeError:
        raise ImportError(f'{package}.{kind} has no {name!r}') from None


def parse_remap(text: str) -> tuple[str, str]:
    """``'/submap:=/robot/submap'`` -> ``('/submap', '/robot/submap')``; bag topics are
    absolute, so a FROM without a leading slash gets one."""
    source, separator, target = text.partition(':=')
    if not separator or not source.strip() or not target.strip():
        raise BadConfig(f'a remap must look like FROM:=TO, got {text!r}')
    source = source.strip()
    return (source if source.startswith('/') else f'/{source}'), target.strip()


class BagClock:
    """``/clock`` at ``hz`` in a thread: the bag time that corresponds to this moment of the
    playback (held at the pass's first stamp until :meth:`start_pass`)."""

    def __init__(self, node: Any, hz: float, rate: float) -> None:
        from rosgraph_msgs.msg import Clock

        if not hz > 0:
            raise BadConfig(f'--clock must be > 0 Hz, got {hz!r}')
        self._message = Clock
        self._publisher = node.create_publisher(Clock, '/clock', qos.clock_qos())
        self._period_s = 1.0 / hz
        self._rate = rate
        self._origin: tuple[int, float | None] = (0, None)  # (bag ns, wall s or None: held)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name='bag_clock', daemon=True)
        self.published = 0

    def hold(self, bag_ns: int) -> None:
        with self._lock:
            self._origin = (int(bag_ns), None)

    def start_pass(self, bag_ns: int, wall_s: float) -> None:
        with self._lock:
            self._origin = (int(bag_ns), wall_s)
        self.publish()

    def now_ns(self) -> int:
        with self._lock:
            bag_ns, wall_s = self._origin
        if wall_s is None:
            return bag_ns
        return bag_ns + int((time.monotonic() - wall_s) * self._rate * NS_PER_S)

    def publish(self, stamp_ns: int | None = None) -> None:
        from forestlpr_ros.ros.messages import ns_to_time

        stamp = ns_to_time(max(0, self.now_ns() if stamp_ns is None else stamp_ns))
        self._publisher.publish(self._message(clock=stamp))
        self.published += 1

    def _run(self) -> None:
        while not self._stop.wait(self._period_s):
            try:
                self.publish()
            except Exception:  # the context was shut down (Ctrl-C): the playback ends too
                return

    def __enter__(self) -> BagClock:
        self.publish()
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join(2.0)


def play_bag(
    node: Any,
    path: str | Path,
    *,
    rate: float = 1.0,
    topics: Sequence[str] | None = None,
    reliability: str = 'reliable',
    wait_for_subscribers_s: float = 0.0,
    ack_timeout_s: float = 5.0,
    remaps: Mapping[str, str] | None = None,
    clock_hz: float = 0.0,
    loop: bool = False,
    on_message: Callable[[str, int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> PlayStats:
    """Publish the bag at ``path`` through ``node`` (an rclpy Node); returns PlayStats.

    rate: playback speed (2.0 = twice as fast); must be > 0.
    topics: only these bag topics (default: all).
    wait_for_subscribers_s: before the first message, wait up to this long until every topic
        has a subscriber (0: start at once, like ``ros2 bag play``).
    ack_timeout_s: at the end, wait up to this long until reliable subscribers acknowledged
        everything, so the last messages are not lost when the process exits.
    remaps: bag topic -> topic to publish it on.
    clock_hz: publish /clock (the bag time) this often; 0: no /clock.
    loop: start over after the last message, until ``should_stop`` says so.
    on_message(topic, stamp_ns): called after each publish with the bag topic (progress,
        tests).
    """
    from rosbags.rosbag2 import Reader

    if not rate > 0:
        raise BadConfig(f'--rate must be > 0, got {rate!r}')
    path = Path(path)
    if not path.exists():
        raise BadDataset(f'bag not found: {str(path)!r}')
    remaps = dict(remaps or {})
    stats = PlayStats()
    try:
        reader = Reader(path)
        reader.open()
    except Exception as err:  # rosbags raises its own family; give one clear message
        raise BadDataset(f'cannot open bag {str(path)!r}: {err}') from err
    try:
        bag_topics = {c.topic for c in reader.connections}
        unknown = sorted(set(remaps) - bag_topics)
        if unknown:
            raise BadDataset(f'bag {str(path)!r} has no topic(s) {unknown!r} to remap')
        wanted = set(topics) if topics else None
        if wanted is not None:
            missing = sorted(wanted - bag_topics)
            if missing:
                raise BadDataset(f'bag {str(path)!r} has no topic(s) {missing!r}')
        publishers, by_topic = _create_publishers(node, reader, wanted, remaps, reliability, stats)
        clock = BagClock(node, clock_hz, rate) if clock_hz else None
        if clock is not None:
            clock.hold(reader.start_time)
            clock.__enter__()
        try:
            _wait_for_subscribers(by_topic, wait_for_subscribers_s)
            connections = [c for c in reader.connections if c.id in publishers]
            start_wall = time.monotonic()
            stopped = False
            while True:
                span = _play_pass(reader, connections, publishers, rate, clock, stats,
                                  on_message, should_stop)  # fmt: skip
                if span is not None:  # a pass cut short spans less than the bag
                    stats.bag_duration_s = max(stats.bag_duration_s, span)
                stopped = should_stop is not None and should_stop()
                if span is None or stopped or not loop:
                    break
            if not stopped:
                for publisher in by_topic.values():
                    publisher.wait_for_all_acked(_duration(ack_timeout_s))
            stats.duration_s = time.monotonic() - start_wall
        finally:
            if clock is not None:
                clock.__exit__(None, None, None)
                stats.clock_messages = clock.published
    finally:
        reader.close()
    return stats


def _create_publishers(
    node: Any,
    reader: Any,
    wanted: set[str] | None,
    remaps: Mapping[str, str],
    reliability: str,
    stats: PlayStats,
) -> tuple[dict[int, Any], dict[str, Any]]:
    """One publisher per bag topic (``remaps`` applied): (by connection id, by bag topic)."""
    publishers: dict[int, Any] = {}
    by_topic: dict[str, Any] = {}
    for connection in reader.connections:
        if wanted is not None and connection.topic not in wanted:
            continue
        if connection.topic in by_topic:
            publishers[connection.id] = by_topic[connection.topic]
            continue
        try:
            msg_class = message_class(connection.msgtype)
        except ImportError as err:
            LOGGER.warning('skipping %s: %s', connection.topic, err)
            stats.skipped_topics.append(connection.topic)
            continue
        target = remaps.get(connection.topic, connection.topic)
        publisher = node.create_publisher(msg_class, target, qos.player_qos(reliability))
        publishers[connection.id] = by_topic[connection.topic] = publisher
        stats.published[connection.topic] = 0
    return publishers, by_topic


def _wait_for_subscribers(by_topic: Mapping[str, Any], timeout_s: float) -> None:
    if timeout_s <= 0 or not by_topic:
        return
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if all(p.get_subscription_count() > 0 for p in by_topic.values()):
            return
        time.sleep(0.05)


def _play_pass(
    reader: Any,
    connections: list[Any],
    publishers: Mapping[int, Any],
    rate: float,
    clock: BagClock | None,
    stats: PlayStats,
    on_message: Callable[[str, int], None] | None,
    should_stop: Callable[[], bool] | None,
) -> float | None:
    """One pass through the bag, paced from now; returns the span of its stamps (s), None
    when it had no message."""
    start_wall = time.monotonic()
    first_ns = last_ns = None
    for connection, stamp_ns, raw in reader.messages(connections=connections):
        if should_stop is not None and should_stop():
            return None if first_ns is None else (last_ns - first_ns) / NS_PER_S
        if first_ns is None:
            first_ns = stamp_ns
            if clock is not None:
                clock.start_pass(first_ns, start_wall)
        last_ns = stamp_ns
        target = start_wall + (stamp_ns - first_ns) / NS_PER_S / rate
        delay = target - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        try:
            publishers[connection.id].publish(bytes(raw))
        except Exception:  # the context shut down between the check and the publish
            if should_stop is not None and should_stop():
                return (last_ns - first_ns) / NS_PER_S
            raise
        stats.published[connection.topic] += 1
        if on_message is not None:
            on_message(connection.topic, stamp_ns)
    if first_ns is None:
        return None
    stats.passes += 1
    return (last_ns - first_ns) / NS_PER_S


def _duration(seconds: float) -> Any:
    from rclpy.duration import Duration

    return Duration(nanoseconds=int(seconds * NS_PER_S))
