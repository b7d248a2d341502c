"""lpr_node: its plumbing by value (no DDS), then a real node process over real DDS
(domain 61, loopback) that must survive a flood of malformed clouds, find a closure in the
next valid one, serve its services and save on SIGTERM."""

from __future__ import annotations

import array
import signal
import threading
import time

import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2, PointField

from forestlpr_ros.errors import BadPointCloud
from forestlpr_ros.ros.node_plumbing import BoundedQueue, LatencyWindow, PoseBuffer, submap_points
from forestlpr_ros.ros.pointcloud2 import numpy_to_pointcloud2
from forestlpr_ros.ros.session import Participant

DOMAIN_ID = 61


# ---------------------------------------------------------------------------------------------
# plumbing


def test_bounded_queue_drops_the_oldest_and_never_blocks():
    queue = BoundedQueue(3)
    assert [queue.put(i) for i in range(3)] == [None, None, None]
    assert queue.put(3) == 0  # the oldest goes
    assert queue.put(4) == 1
    assert len(queue) == 3
    assert [queue.get(0) for _ in range(3)] == [2, 3, 4]
    started = time.monotonic()
    assert queue.get(timeout=0.05) is None
    assert time.monotonic() - started < 1.0


def test_bounded_queue_close_wakes_a_waiting_reader():
    queue = BoundedQueue(1)
    result = []
    reader = threading.Thread(target=lambda: result.append(queue.get(timeout=10)))
    reader.start()
    time.sleep(0.05)
    queue.close()
    reader.join(2)
    assert not reader.is_alive() and result == [None]


def test_pose_buffer_nearest_within_tolerance():
    buffer = PoseBuffer(max_len=3)
    for stamp in [100, 300, 200, 400]:  # out of order on purpose
        pose = np.eye(4)
        pose[0, 3] = stamp
        buffer.add(stamp, pose)
    assert len(buffer) == 3  # 100 fell out
    assert buffer.nearest(310, 50)[0, 3] == 300
    assert buffer.nearest(251, 100)[0, 3] == 300
    assert buffer.nearest(249, 100)[0, 3] == 200
    assert buffer.nearest(100, 50) is None
    assert buffer.nearest(1000, 100) is None


def test_latency_window_percentiles():
    window = LatencyWindow(size=100)
    for value in range(1, 201):
        window.add('total', float(value))
    assert window.percentile('total', 50) == pytest.approx(150.5)
    assert np.isnan(window.percentile('missing', 50))


def _cloud(points: np.ndarray, stamp_ns: int = 1_000_000_000) -> PointCloud2:
    return numpy_to_pointcloud2(points.astype(np.float32), stamp_ns=stamp_ns)


def malformed_clouds() -> list[tuple[str, PointCloud2]]:
    """(expected reason fragment, message) for each kind of malformed cloud."""
    good = np.random.default_rng(0).normal(0, 5, (1000, 3)).astype(np.float32)
    cases = []

    msg = _cloud(good)
    msg.fields = [PointField(name=n, offset=4 * i, datatype=7, count=1) for i, n in
                  enumerate('abc')]  # fmt: skip
    cases.append(('no field', msg))

    msg = _cloud(good)
    msg.fields[0].datatype = 42
    cases.append(('datatype', msg))

    msg = _cloud(good)
    msg.fields[2].datatype = 0
    cases.append(('datatype', msg))

    msg = _cloud(good)
    msg.data = array.array('B', bytes(msg.data)[: len(msg.data) // 2])
    cases.append(('truncated', msg))

    msg = _cloud(good)
    msg.row_step = 4
    cases.append(('row_step', msg))

    cases.append(('no finite point', _cloud(np.full((500, 3), np.nan))))
    cases.append(('empty', _cloud(np.zeros((0, 3)))))

    msg = _cloud(good[:10])
    msg.width = 10_000_000  # claims 10M points
    cases.append(('exceed node.max_points', msg))
    return cases


@pytest.mark.parametrize('reason, msg', malformed_clouds(), ids=lambda v: str(v)[:20])
def test_malformed_clouds_are_rejected_with_their_reason(reason, msg):
    with pytest.raises(BadPointCloud, match=reason):
        submap_points(msg, max_points=5_000_000)


def test_real_10m_point_cloud_is_rejected_before_conversion():
    msg = PointCloud2()
    msg.height, msg.width = 1, 10_000_000
    msg.fields = [PointField(name=n, offset=4 * i, datatype=7, count=1) for i, n in
                  enumerate('xyz')]  # fmt: skip
    msg.point_step, msg.row_step = 12, 12 * 10_000_000
    msg.data = array.array('B', bytes(12 * 10_000_000))
    started = time.perf_counter()
    with pytest.raises(BadPointCloud, match='10000000 points'):
        submap_points(msg, max_points=5_000_000)
    assert time.perf_counter() - started < 0.5


def test_nan_points_are_dropped_and_the_rest_kept():
    points = np.arange(30, dtype=np.float32).reshape(10, 3)
    points[3, 1] = np.nan
    points[7, 2] = np.inf
    out = submap_points(_cloud(points), max_points=100)
    np.testing.assert_array_equal(out, np.delete(points, [3, 7], axis=0))


# ---------------------------------------------------------------------------------------------
# a real lpr_node process over real DDS


def node_checkpoint(tmp_dir) -> str:
    """The shipped weights when present, else a fresh cpu-preset model (the plumbing under
    test does not depend on what the weights learned)."""
    from forestlpr_ros.model.checkpoint import default_checkpoint_path

    path = default_checkpoint_path()
    if path.is_file():
        return str(path)
    import torch

    from forestlpr_ros.config import ForestLPRConfig
    from forestlpr_ros.model.checkpoint import save_checkpoint
    from forestlpr_ros.model.network import ForestLPR
    from forestlpr_ros.model.presets import model_preset

    torch.manual_seed(0)
    config = ForestLPRConfig(model=model_preset('cpu'))
    path = tmp_dir / 'untrained_cpu.pt'
    save_checkpoint(path, ForestLPR(config.model, config.bev.num_slices), config, {})
    return str(path)


class Session(Participant):
    """This process's side on DOMAIN_ID: submap and odometry publishers, the listener."""

    def __init__(self) -> None:
        super().__init__(DOMAIN_ID, 'test_node_driver')

    def setup(self) -> None:
        from nav_msgs.msg import Odometry
        from visualization_msgs.msg import MarkerArray

        from forestlpr_ros.ros import qos

        self.markers = []
        self.node.create_subscription(
            MarkerArray, 'loop_closure_markers', self.markers.append, qos.latched_qos()
        )
        self.submaps = self.node.create_publisher(
            PointCloud2, 'submap', qos.player_qos('reliable', 1000)
        )
        self.odom = self.node.create_publisher(Odometry, 'odom', qos.player_qos('reliable', 10))

    def publish_odom(self, stamp_ns: int, x: float) -> None:
        from nav_msgs.msg import Odometry

        from forestlpr_ros.ros.messages import ns_to_time

        msg = Odometry()
        msg.header.stamp = ns_to_time(stamp_ns)
        msg.header.frame_id = 'map'
        msg.child_frame_id = 'submap'
        msg.pose.pose.position.x = x
        msg.pose.pose.orientation.w = 1.0
        self.odom.publish(msg)


def _wait(condition, timeout_s, process, session=None):
    from forestlpr_ros.ros.session import wait_until

    ok = wait_until(condition, timeout_s, alive=process.alive)
    seen = session.diagnostics() if session is not None else {}
    assert ok, f'timed out; diagnostics {seen}; node log:\n{process.log_text()[-3000:]}'


@pytest.fixture(scope='module')
def forest_cloud():
    from forestlpr_ros.bench.clouds import forest_like_cloud

    return forest_like_cloud(num_points=80_000, seed=4).astype(np.float32)


@pytest.mark.slow
def test_node_process_robustness_services_and_shutdown(tmp_path, forest_cloud):
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    from forestlpr_ros.database.place_db import PlaceDatabase
    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.ros.messages import decode_loop_closures, ns_to_s
    from forestlpr_ros.ros.session import NodeProcess

    checkpoint = node_checkpoint(tmp_path)
    identity = load_checkpoint(checkpoint).identity
    database = tmp_path / 'db'
    params_file = tmp_path / 'params.yaml'
    params_file.write_text(
        'lpr_node:\n  ros__parameters:\n'
        '    database:\n      exclude_recent_s: 5.0\n'
        '    node:\n      odom_topic: odom\n      qos_depth: 1000\n'
        '      diagnostics_period_s: 0.2\n'
    )
    process = NodeProcess(
        DOMAIN_ID,
        params_file=params_file,
        parameters={
            'node.checkpoint': checkpoint,
            'node.database_path': str(database),
        },
        log_path=tmp_path / 'node.log',
    )
    session = Session()
    try:
        process.start()
        _wait(lambda: session.submaps.get_subscription_count() > 0, 120, process)
        t0, t1, t2 = ((1_700_000_000 + k * 20) * 1_000_000_000 + 5 for k in range(3))
        session.publish_odom(t0, 0.0)
        time.sleep(0.2)
        session.submaps.publish(_cloud(forest_cloud, t0))
        _wait(lambda: session.diagnostics().get('processed') == '1', 60, process)

        # 1000 malformed clouds in a row, of every kind
        kinds = [msg for _, msg in malformed_clouds()]
        for k in range(1000):
            msg = kinds[k % len(kinds)]
            msg.header.stamp.nanosec = k
            session.submaps.publish(msg)
            if k % 50 == 49:
                time.sleep(0.05)
        _wait(lambda: session.diagnostics().get('bad_messages') == '1000', 60, process, session)

        # ... then the same place again: the next valid cloud is processed correctly
        session.publish_odom(t1, 1.0)
        time.sleep(0.2)
        session.submaps.publish(_cloud(forest_cloud, t1))
        _wait(lambda: len(session.state.lio_sam) >= 1 and session.state.closures, 60, process)
        assert list(session.state.lio_sam[0].msg.data) == pytest.approx(
            [ns_to_s(t1), ns_to_s(t0)], abs=1e-6
        )
        (record,) = decode_loop_closures(session.state.closures[0].msg)
        assert (record.query_id, record.match_id) == (1, 0)
        assert (record.query_stamp_ns, record.match_stamp_ns) == (t1, t0)
        assert record.distance < 0.01 and record.verified
        np.testing.assert_allclose(record.transform[:3, 3], 0.0, atol=0.1)
        _wait(lambda: bool(session.markers), 10, process)
        lines = session.markers[-1].markers[0]
        assert [(p.x, p.y) for p in lines.points] == [(1.0, 0.0), (0.0, 0.0)]
        assert lines.header.frame_id == 'map'
        _wait(lambda: session.diagnostics().get('processed') == '2', 10, process, session)
        values = session.diagnostics()
        assert values['received'] == '1002' and values['bad_messages'] == '1000'
        assert values['dropped'] == '0' and values['database_size'] == '2'
        assert float(values['latency_ms.total.p50']) > 0

        # parameters: run-time ones change, baked-in ones are read-only
        client = AsyncParameterClient(session.node, 'lpr_node')
        assert client.wait_for_services(timeout_sec=10)

        def settle(future):
            _wait(future.done, 10, process)
            return future.result()

        result = settle(client.set_parameters([Parameter('policy.distance_threshold',
                                                         value=0.3)]))  # fmt: skip
        assert result.results[0].successful
        result = settle(client.set_parameters([Parameter('model.depth', value=2)]))
        assert not result.results[0].successful
        assert 'read-only' in result.results[0].reason
        got = settle(client.get_parameters(['database.exclude_recent_s', 'node.qos_depth']))
        assert [v.double_value for v in got.values[:1]] == [5.0]
        assert got.values[1].integer_value == 1000
        described = settle(client.describe_parameters(['preprocess.csf.cloth_resolution']))
        descriptor = described.descriptors[0]
        assert descriptor.read_only and descriptor.description
        assert descriptor.floating_point_range[0].from_value == 0.05

        # services
        saved = session.call_trigger('/lpr_node/save_database')
        assert saved.success, saved.message
        assert len(PlaceDatabase.load(database, identity)) == 2
        reset = session.call_trigger('/lpr_node/reset')
        assert reset.success
        _wait(lambda: session.diagnostics().get('database_size') == '0', 10, process)
        session.submaps.publish(_cloud(forest_cloud, t2))
        _wait(lambda: session.diagnostics().get('database_size') == '1', 60, process)

        # SIGTERM: clean exit with a final save
        assert process.stop(signal.SIGTERM, timeout_s=30) == 0
        assert 'final save' in process.log_text()
        assert len(PlaceDatabase.load(database, identity)) == 1
    finally:
        process.stop(signal.SIGKILL)
        session.close()


# ---------------------------------------------------------------------------------------------
# parameters (in-process node, no other participant needed)


def test_every_config_field_is_a_declared_parameter_with_a_descriptor():
    import rclpy
    from rcl_interfaces.msg import ParameterType
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from forestlpr_ros.config import ForestLPRConfig, flatten
    from forestlpr_ros.ros import params

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    node = Node('params_probe', context=context)
    try:
        defaults = ForestLPRConfig()
        names = params.declare_config_parameters(node, defaults)
        assert names == list(flatten(defaults))
        assert params.config_from_parameters(node, defaults) == defaults
        descriptors = {d.name: d for d in node.describe_parameters(names)}
        assert all(d.description for d in descriptors.values())
        assert descriptors['preprocess.csf.cloth_resolution'].read_only
        assert descriptors['model.variant'].read_only
        assert descriptors['node.submap_topic'].read_only
        assert not descriptors['policy.distance_threshold'].read_only
        assert not descriptors['verification.min_fitness'].read_only
        assert 'one of' in descriptors['model.variant'].additional_constraints
        assert descriptors['model.levels'].type == ParameterType.PARAMETER_INTEGER_ARRAY
        ranged = descriptors['policy.distance_threshold'].floating_point_range[0]
        assert (ranged.from_value, ranged.to_value) == (0.0, 2.0)
        assert descriptors['node.queue_size'].integer_range[0].from_value == 1
        # ranges and read-only are enforced by rclpy itself
        (ok,) = node.set_parameters([Parameter('policy.distance_threshold', value=0.25)])
        (too_big,) = node.set_parameters([Parameter('policy.distance_threshold', value=3.0)])
        (baked,) = node.set_parameters([Parameter('bev.num_slices', value=3)])
        assert ok.successful and not too_big.successful and not baked.successful
        config = params.config_from_parameters(node, defaults)
        assert config.policy.distance_threshold == 0.25
        assert params.changed_fields(defaults, config) == {'policy.distance_threshold': 0.25}
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_parameter_changes_are_validated_by_the_configuration():
    from rclpy.parameter import Parameter

    from forestlpr_ros.config import ForestLPRConfig
    from forestlpr_ros.errors import BadConfig
    from forestlpr_ros.ros import params

    config = ForestLPRConfig()
    changed = params.config_with_parameter_changes(
        config, [Parameter('verification.min_fitness', value=0.5), Parameter('other', value=1)]
    )
    assert changed.verification.min_fitness == 0.5
    with pytest.raises(BadConfig):  # crosses another field's bound
        params.config_with_parameter_changes(
            config, [Parameter('database.ivf_nprobe', value=config.database.ivf_nlist + 1)]
        )


def test_shipped_params_file_is_valid_for_the_node():
    import yaml

    from forestlpr_ros.config import ForestLPRConfig, flatten

    data = yaml.safe_load(open('config/lpr_node.yaml'))
    values = data['lpr_node']['ros__parameters']
    flat = {}

    def walk(prefix, value):
        if isinstance(value, dict):
            for key, item in value.items():
                walk(f'{prefix}.{key}' if prefix else key, item)
        else:
            flat[prefix] = value

    walk('', values)
    defaults = flatten(ForestLPRConfig())
    unknown = sorted(set(flat) - set(defaults))
    assert not unknown, f'config/lpr_node.yaml names unknown parameters {unknown}'
    assert flat == {k: defaults[k] for k in flat}
    assert not any(k.startswith(('model.', 'bev.')) for k in flat)  # from the checkpoint


def test_start_values_are_coerced_and_checked_before_anything_slow():
    from rclpy.parameter import Parameter

    from forestlpr_ros.errors import BadConfig
    from forestlpr_ros.ros import params

    checked = params.checked_start_values(
        {
            'database.exclude_recent_s': 30,  # an integer for a double
            'node.queue_size': 8.0,  # a whole double for an integer
            'model.levels': [1, 2],
            'use_sim_time': True,  # not ours: left out
            'qos_overrides./submap.subscription.depth': 3,
        }
    )
    assert checked == {'database.exclude_recent_s': 30.0, 'node.queue_size': 8,
                       'model.levels': (1, 2)}  # fmt: skip
    assert isinstance(checked['database.exclude_recent_s'], float)
    bad = [
        ({'node.reliability': 'bogus'}, "node.reliability must be one of .*'bogus'"),
        ({'database.exclude_recent_s': 'abc'}, 'database.exclude_recent_s must be a number'),
        ({'node.queue_size': 0}, r'node.queue_size must be in \[1, 10000\], got 0'),
        ({'policy.distance_threshold': 2.5}, 'policy.distance_threshold must be in'),
        ({'node.queue_size': 2.5}, 'node.queue_size must be an integer'),
        ({'database.exclude_recnt_s': 3}, "did you mean 'database.exclude_recent_s'"),
        ({'verification.enabled': 1}, 'verification.enabled must be true or false'),
    ]
    for values, message in bad:
        with pytest.raises(BadConfig, match=message):
            params.checked_start_values(values)

    converted = params.as_declared_types(
        [
            Parameter('policy.min_spacing_s', value=5),
            Parameter('node.queue_size', value=3.0),
            Parameter('database.top_k', value=2.5),  # not whole: left to the type check
            Parameter('other', value=1),
        ]
    )
    assert [(p.type_, p.value) for p in converted] == [
        (Parameter.Type.DOUBLE, 5.0),
        (Parameter.Type.INTEGER, 3),
        (Parameter.Type.DOUBLE, 2.5),
        (Parameter.Type.INTEGER, 1),
    ]


def test_autosave_needs_a_database_path():
    from forestlpr_ros.config import NodeConfig
    from forestlpr_ros.errors import BadConfig

    with pytest.raises(BadConfig, match='autosave_period_s is 5.0 but node.database_path'):
        NodeConfig(autosave_period_s=5.0)
    assert NodeConfig(autosave_period_s=5.0, database_path='maps/db').autosave_period_s == 5.0
