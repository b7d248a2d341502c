"""QoS profiles of lpr_node's topics, in one place so the node, `forestlpr play` and the tests
agree.

Why submaps are RELIABLE by default: a submap PointCloud2 is > 1 MB, and with
Fast DDS's default settings a best-effort subscriber never receives a message that large (it
is fragmented and one lost fragment loses the whole sample). A reliable subscriber still
matches a best-effort publisher's *offer* only if the publisher is reliable too, so a sensor
driver publishing best effort needs ``node.reliability: best_effort`` here.

The LIO-SAM topic is published RELIABLE: LIO-SAM subscribes BEST_EFFORT depth 1, and a
reliable publisher is compatible with both kinds of subscriber. The marker array is a state
topic (the whole picture in every message), so it is TRANSIENT_LOCAL depth 1: an RViz or
Foxglove started later still gets the closures found so far.
"""

from __future__ import annotations

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

from forestlpr_ros.errors import BadConfig
from forestlpr_ros.ros.node_config import NodeConfig

RELIABILITY = {
    'reliable': ReliabilityPolicy.RELIABLE,
    'best_effort': ReliabilityPolicy.BEST_EFFORT,
}


def _keep_last(
    depth: int,
    reliability: ReliabilityPolicy,
    durability: DurabilityPolicy = DurabilityPolicy.VOLATILE,
) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=reliability,
        durability=durability,
    )


def reliability_policy(name: str) -> ReliabilityPolicy:
    """``'reliable'`` / ``'best_effort'`` -> the rclpy enum; anything else is BadConfig."""
    try:
        return RELIABILITY[name]
    except KeyError:
        raise BadConfig(
            f'node.reliability must be one of {sorted(RELIABILITY)!r}, got {name!r}'
        ) from None


def submap_qos(config: NodeConfig) -> QoSProfile:
    """Subscription QoS for submaps: KEEP_LAST ``qos_depth``, VOLATILE, configurable
    reliability (RELIABLE by default)."""
    return _keep_last(max(1, int(config.qos_depth)), reliability_policy(config.reliability))


def odom_qos() -> QoSProfile:
    """Odometry is small and frequent: best effort matches every publisher, depth 50 keeps a
    burst between two executor wake-ups."""
    return _keep_last(50, ReliabilityPolicy.BEST_EFFORT)


def result_qos() -> QoSProfile:
    """Loop-closure outputs (LIO-SAM array and rich record): RELIABLE, depth 100, VOLATILE;
    compatible with reliable and best-effort subscribers."""
    return _keep_last(100, ReliabilityPolicy.RELIABLE)


def latched_qos() -> QoSProfile:
    """State topics (markers): RELIABLE, TRANSIENT_LOCAL, depth 1."""
    return _keep_last(1, ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)


def diagnostics_qos() -> QoSProfile:
    """The conventional /diagnostics QoS (what diagnostic_updater uses): reliable, depth 10."""
    return _keep_last(10, ReliabilityPolicy.RELIABLE)


def clock_qos() -> QoSProfile:
    """/clock as rclcpp's ClockQoS and ``ros2 bag play --clock`` publish it: best effort,
    depth 1 (rclpy's time source subscribes so)."""
    return _keep_last(1, ReliabilityPolicy.BEST_EFFORT)


def player_qos(reliability: str = 'reliable', depth: int = 10) -> QoSProfile:
    """Publisher QoS of `forestlpr play`: reliable by default so big clouds arrive."""
    return _keep_last(max(1, int(depth)), reliability_policy(reliability))
