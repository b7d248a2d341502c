"""`forestlpr play` over real DDS (domain 62, loopback): a bag written with our own writer is
published with the real message types and arrives intact."""

from __future__ import annotations

import os

import numpy as np
import pytest

from forestlpr_ros.io.bag import write_sequence_bag
from forestlpr_ros.ros.session import Spinner, wait_until

DOMAIN_ID = 62


@pytest.fixture
def ros_context():
    import rclpy

    from forestlpr_ros.ros.session import use_ros_environment

    saved = dict(os.environ)
    use_ros_environment(DOMAIN_ID)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)
        os.environ.clear()
        os.environ.update(saved)


def _sequence(count: int = 4, points: int = 20_000):
    rng = np.random.default_rng(3)
    stamps = 1_700_000_000_000_000_000 + np.arange(count, dtype=np.int64) * 250_000_000
    clouds = [rng.normal(0, 10, (points, 3)).astype(np.float32) for _ in range(count)]
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, 0, 3] = np.arange(count) * 2.0
    return stamps, clouds, poses


def test_play_publishes_bag_messages_with_their_types(tmp_path, ros_context):
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2

    from forestlpr_ros.io.pointcloud2 import cloud_to_xyz
    from forestlpr_ros.ros import qos
    from forestlpr_ros.ros.messages import time_to_ns
    from forestlpr_ros.ros.player import play_bag

    stamps, clouds, poses = _sequence()
    bag = write_sequence_bag(tmp_path / 'seq.bag', stamps, clouds, poses)

    listener = Node('player_listener', context=ros_context)
    clouds_seen, odom_seen = [], []
    listener.create_subscription(
        PointCloud2, '/submap', clouds_seen.append, qos.player_qos('reliable', 10)
    )
    listener.create_subscription(Odometry, '/odom', odom_seen.append, qos.player_qos())
    player = Node('player', context=ros_context)
    try:
        with Spinner([listener], context=ros_context):
            published = []
            stats = play_bag(
                player,
                bag,
                rate=20.0,
                wait_for_subscribers_s=10.0,
                on_message=lambda topic, stamp: published.append((topic, stamp)),
            )
            wait_until(lambda: len(clouds_seen) >= len(stamps), 10.0)
    finally:
        listener.destroy_node()
        player.destroy_node()

    assert stats.published == {'/submap': 4, '/odom': 4}
    assert stats.bag_duration_s == pytest.approx(0.75)
    # paced: 0.75 s of bag at rate 20 takes at least ~37 ms
    assert stats.duration_s >= 0.03
    assert [time_to_ns(m.header.stamp) for m in clouds_seen] == stamps.tolist()
    for msg, cloud in zip(clouds_seen, clouds):
        np.testing.assert_array_equal(cloud_to_xyz(msg), cloud)
    assert len(odom_seen) == 4
    assert [m.pose.pose.position.x for m in odom_seen] == [0.0, 2.0, 4.0, 6.0]


def test_play_rejects_bad_rate_and_missing_topic(tmp_path, ros_context):
    from rclpy.node import Node

    from forestlpr_ros.errors import BadConfig, BadDataset
    from forestlpr_ros.ros.player import play_bag

    stamps, clouds, poses = _sequence(2, 100)
    bag = write_sequence_bag(tmp_path / 'seq.bag', stamps, clouds, poses)
    node = Node('player_bad', context=ros_context)
    try:
        with pytest.raises(BadConfig, match='rate'):
            play_bag(node, bag, rate=0.0)
        with pytest.raises(BadDataset, match="'/nope'"):
            play_bag(node, bag, topics=['/nope'])
        with pytest.raises(BadDataset, match='not found'):
            play_bag(node, tmp_path / 'missing.bag')
    finally:
        node.destroy_node()


def test_message_class_resolves_ros_types():
    from sensor_msgs.msg import PointCloud2

    from forestlpr_ros.ros.player import message_class

    assert message_class('sensor_msgs/msg/PointCloud2') is PointCloud2
    assert message_class('sensor_msgs/PointCloud2') is PointCloud2
    with pytest.raises(ImportError):
        message_class('no_such_pkg/msg/Thing')


def test_play_remaps_loops_and_publishes_the_bag_clock(tmp_path, ros_context):
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import PointCloud2

    from forestlpr_ros.ros import qos
    from forestlpr_ros.ros.messages import time_to_ns
    from forestlpr_ros.ros.player import play_bag

    stamps, clouds, poses = _sequence(count=3, points=1000)
    bag = write_sequence_bag(tmp_path / 'seq.bag', stamps, clouds, poses)
    listener = Node('loop_listener', context=ros_context)
    remapped, original, clock = [], [], []
    listener.create_subscription(
        PointCloud2, '/robot/submap', remapped.append, qos.player_qos('reliable', 10)
    )
    listener.create_subscription(
        PointCloud2, '/submap', original.append, qos.player_qos('reliable', 10)
    )
    listener.create_subscription(
        Clock, '/clock', lambda msg: clock.append(time_to_ns(msg.clock)), qos.clock_qos()
    )
    player = Node('loop_player', context=ros_context)
    published = []
    try:
        with Spinner([listener], context=ros_context):
            stats = play_bag(
                player,
                bag,
                topics=['/submap'],
                remaps={'/submap': '/robot/submap'},
                clock_hz=50.0,
                loop=True,
                wait_for_subscribers_s=10.0,
                on_message=lambda topic, stamp: published.append(stamp),
                should_stop=lambda: len(published) >= 6,  # two passes
            )
            wait_until(lambda: len(remapped) >= 6, 10.0)
    finally:
        listener.destroy_node()
        player.destroy_node()

    assert stats.passes == 2 and stats.published == {'/submap': 6}
    assert [time_to_ns(m.header.stamp) for m in remapped] == stamps.tolist() * 2
    assert original == []  # nothing on the bag's own name
    assert stats.clock_messages >= 20 and len(clock) >= 10  # ~1 s at 50 Hz
    first, last = int(stamps[0]), int(stamps[-1])
    assert all(first <= t <= last + 2_000_000_000 for t in clock), (min(clock), max(clock))
    backwards = [i for i in range(1, len(clock)) if clock[i] < clock[i - 1]]
    assert len(backwards) == 1  # the bag time starts over once, at the second pass
    assert max(clock[: backwards[0]]) >= last - 100_000_000  # the first pass reached its end


def test_remap_rules_are_parsed_and_checked(tmp_path, ros_context):
    from rclpy.node import Node

    from forestlpr_ros.errors import BadConfig, BadDataset
    from forestlpr_ros.ros.player import parse_remap, play_bag

    assert parse_remap('/submap:=/robot/submap') == ('/submap', '/robot/submap')
    assert parse_remap('odom:=robot/odom') == ('/odom', 'robot/odom')
    for bad in ('/submap', ':=/x', '/submap:='):
        with pytest.raises(BadConfig, match='FROM:=TO'):
            parse_remap(bad)
    stamps, clouds, poses = _sequence(2, 100)
    bag = write_sequence_bag(tmp_path / 'seq.bag', stamps, clouds, poses)
    node = Node('remap_bad', context=ros_context)
    try:
        with pytest.raises(BadDataset, match="'/points'.*remap"):
            play_bag(node, bag, remaps={'/points': '/x'})
        with pytest.raises(BadConfig, match='clock'):
            play_bag(node, bag, clock_hz=-1.0)
    finally:
        node.destroy_node()
