"""End to end, as a user runs it: a simulated forest sequence with revisits is played over
real DDS (domain 63, loopback, the package's Fast DDS profile) into a real lpr_node process
running the shipped weights, with its LIO-SAM output remapped to
/lio_loop/loop_closure_detection and received the way LIO-SAM subscribes (BEST_EFFORT,
depth 1). The closures must carry the right stamps, find the expected share of the true
revisits, and contain no false one."""

from __future__ import annotations

import math
import os
import signal
import time

import numpy as np
import pytest

DOMAIN_ID = 63
EXCLUDE_RECENT_S = 30.0
# The share of ground-truth revisits (an eligible older submap within 3 m) the shipped
# weights must close on this sequence; none of the closures may be false.
MIN_RECALL = 0.5


def _simulate(tmp_path):
    from forestlpr_ros.config import with_overrides
    from forestlpr_ros.io.bag import write_sequence_bag
    from forestlpr_ros.sim.config import preset
    from forestlpr_ros.sim.dataset import simulate_sequence

    config = with_overrides(
        preset('anymal'), {'submap.keyframe_spacing_m': 5.0, 'route.min_extent_m': 20.0}
    )
    submaps = list(simulate_sequence(config, seed=3, submaps=24))
    stamps = np.array([s.stamp_ns for s in submaps], dtype=np.int64)
    poses = np.stack([s.pose for s in submaps])
    bag = write_sequence_bag(tmp_path / 'forest_bag', stamps, (s.points for s in submaps), poses)
    return bag, stamps, poses


@pytest.mark.slow
def test_lpr_node_closes_the_simulated_revisits_over_dds(tmp_path):
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    from forestlpr_ros.evaluation.closures import evaluate_closures
    from forestlpr_ros.model.checkpoint import default_checkpoint_path
    from forestlpr_ros.ros.messages import decode_loop_closures, ns_to_s
    from forestlpr_ros.ros.player import play_bag
    from forestlpr_ros.ros.session import (
        NodeProcess,
        Spinner,
        create_listener,
        latest_diagnostics,
        use_ros_environment,
        wait_until,
    )

    assert default_checkpoint_path().is_file(), 'the shipped weights are missing'
    saved_env = dict(os.environ)
    use_ros_environment(DOMAIN_ID)
    process = NodeProcess(
        DOMAIN_ID,
        parameters={
            'node.odom_topic': 'odom',
            'node.queue_size': 64,
            'node.diagnostics_period_s': 0.25,
            'database.exclude_recent_s': EXCLUDE_RECENT_S,
        },
        remaps={'loop_closure_detection': '/lio_loop/loop_closure_detection'},
        log_path=tmp_path / 'lpr_node.log',
    )
    process.start()  # loads the model while the forest is simulated
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    node = Node('e2e_driver', context=context)
    try:
        bag, stamps, poses = _simulate(tmp_path)
        state = create_listener(node)  # rich records and diagnostics
        lio_sam = []
        node.create_subscription(
            Float64MultiArray,
            '/lio_loop/loop_closure_detection',
            lio_sam.append,
            QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT),  # as LIO-SAM
        )
        with Spinner([node], context=context):
            stats = play_bag(node, bag, rate=10.0, wait_for_subscribers_s=120.0)
            assert stats.published == {'/odom': 24, '/submap': 24}

            def done():
                return latest_diagnostics(state).get('processed') == str(len(stamps))

            assert wait_until(done, 240, alive=process.alive), process.log_text()[-3000:]
            time.sleep(1.0)
            diagnostics = latest_diagnostics(state)
        assert process.stop(signal.SIGINT) == 0
    finally:
        process.stop(signal.SIGKILL)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        os.environ.clear()
        os.environ.update(saved_env)

    assert diagnostics['dropped'] == '0' and diagnostics['bad_messages'] == '0'
    records = [r for received in state.closures for r in decode_loop_closures(received.msg)]
    # LIO-SAM messages: [newer, older] stamps of real submaps, one per rich record
    pairs = [(r.query_stamp_ns, r.match_stamp_ns) for r in records]
    assert len(lio_sam) == len(pairs)
    stamp_s = {ns_to_s(s): int(s) for s in stamps}
    for msg, (newer, older) in zip(lio_sam, pairs):
        assert len(msg.data) == 2
        assert msg.data[0] == pytest.approx(ns_to_s(newer), abs=1e-6)
        assert msg.data[1] == pytest.approx(ns_to_s(older), abs=1e-6)
        assert min(abs(msg.data[0] - s) for s in stamp_s) < 1e-6
        assert min(abs(msg.data[1] - s) for s in stamp_s) < 1e-6
        assert msg.data[0] - msg.data[1] >= EXCLUDE_RECENT_S
    evaluation = evaluate_closures(stamps, poses, records, exclude_recent_s=EXCLUDE_RECENT_S)
    assert evaluation.num_revisits >= 8  # the sequence laps its route
    assert evaluation.false_closures == 0, evaluation.summary()
    assert evaluation.found_revisits >= math.ceil(MIN_RECALL * evaluation.num_revisits), (
        evaluation.summary()
    )
