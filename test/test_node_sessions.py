"""lpr_node as a ROS user drives it, over real DDS (domain 64, loopback, the package's Fast
DDS profile), with the shipped weights: integers for double parameters on the command line
and in a params file, the same bag played twice into one node, save -> reset -> stop, a
database of earlier sessions loaded from its backup, `forestlpr play --clock` driving a
use_sim_time node's timers, and bad parameters failing fast with one line."""

from __future__ import annotations

import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from forestlpr_ros.ros.session import Participant

DOMAIN_ID = 64
SECOND = 1_000_000_000
T0 = 1_640_995_200 * SECOND  # the stamps of the report
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope='module')
def places():
    from forestlpr_ros.bench.clouds import forest_like_cloud

    return [forest_like_cloud(num_points=80_000, seed=seed).astype(np.float32) for seed in (4, 5)]


def _bag(path: Path, places, order: list[int]) -> Path:
    """Submaps of the given places 10 s apart from T0; place k sits at x = 50 k."""
    from forestlpr_ros.io.bag import write_sequence_bag

    stamps = T0 + np.arange(len(order), dtype=np.int64) * 10 * SECOND
    poses = np.tile(np.eye(4), (len(order), 1, 1))
    poses[:, 0, 3] = [50.0 * k for k in order]
    return write_sequence_bag(path, stamps, (places[k] for k in order), poses)


class Driver(Participant):
    """This process's side: lpr_node's outputs, LIO-SAM's topic as LIO-SAM subscribes."""

    def __init__(self) -> None:
        super().__init__(DOMAIN_ID, 'sessions_driver')

    def setup(self) -> None:
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Float64MultiArray

        self.lio_sam: list = []  # BEST_EFFORT, depth 1, as LIO-SAM subscribes
        self.lio_sam_sub = self.node.create_subscription(
            Float64MultiArray,
            '/lio_loop/loop_closure_detection',
            self.lio_sam.append,
            QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT),
        )

    def records(self) -> list:
        from forestlpr_ros.ros.messages import decode_loop_closures

        return [r for received in self.state.closures for r in decode_loop_closures(received.msg)]

    def settle(self, future, process, timeout_s: float = 10.0):
        _wait(future.done, timeout_s, process)
        return future.result()


def _wait(condition, timeout_s, process, driver=None):
    from forestlpr_ros.ros.session import wait_until

    ok = wait_until(condition, timeout_s, alive=process.alive)
    seen = driver.diagnostics() if driver is not None else {}
    assert ok, f'timed out; diagnostics {seen}; node log:\n{process.log_text()[-4000:]}'


def _node(tmp_path: Path, name: str, **kwargs):
    from forestlpr_ros.ros.session import NodeProcess

    return NodeProcess(
        DOMAIN_ID,
        remaps={'loop_closure_detection': '/lio_loop/loop_closure_detection'},
        log_path=tmp_path / f'{name}.log',
        **kwargs,
    )


def _assert_lio_sam_only_got_same_session_closures(driver, records) -> None:
    from forestlpr_ros.ros.messages import ns_to_s

    same = [r for r in records if r.query_session == r.match_session]
    expected = [ns_to_s(s) for r in same for s in (r.query_stamp_ns, r.match_stamp_ns)]
    got = [value for msg in driver.lio_sam for value in msg.data]
    assert got == pytest.approx(expected, abs=1e-6)
    assert all(newer > older for newer, older in zip(got[::2], got[1::2]))


@pytest.mark.slow
def test_a_bag_played_twice_and_a_reset_never_lose_the_map(tmp_path, places):
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    from forestlpr_ros.database.place_db import PlaceDatabase
    from forestlpr_ros.database.snapshot import backups, stored_count
    from forestlpr_ros.ros.player import play_bag

    bag = _bag(tmp_path / 'forest_bag', places, [0, 1, 0])
    database = tmp_path / 'map'
    params_file = tmp_path / 'params.yaml'
    params_file.write_text(
        'lpr_node:\n  ros__parameters:\n'
        '    database:\n      exclude_recent_s: 5\n'  # an integer for a double
        '    node:\n      odom_topic: odom\n      diagnostics_period_s: 0.2\n'
        f'      database_path: {database}\n      autosave_period_s: 3600\n'
    )
    process = _node(
        tmp_path,
        'first',
        params_file=params_file,
        parameters={'policy.min_spacing_s': 0, 'node.session_jump_s': 5},  # integers too
    )
    driver = Driver()
    try:
        process.start()
        _wait(lambda: driver.lio_sam_sub.get_publisher_count() > 0, 120, process)
        for _ in range(2):  # the same bag twice, as `ros2 bag play` would
            play_bag(driver.node, bag, rate=5.0, wait_for_subscribers_s=30.0)
            _wait(lambda: driver.diagnostics().get('queue_depth') == '0', 60, process, driver)
        _wait(lambda: driver.diagnostics().get('processed') == '6', 60, process, driver)
        time.sleep(0.5)  # the last records and LIO-SAM messages are on their way
        values = driver.diagnostics()
        assert values['bad_messages'] == '0' and values['dropped'] == '0', values
        assert (values['session'], values['sessions_started']) == ('1', '1')
        assert 'time jumped back 20.0 s' in process.log_text()
        records = driver.records()
        second_pass = [r for r in records if r.query_session == 1]
        cross = [r for r in records if r.query_session != r.match_session]
        # the second pass's first two submaps can only match the first pass's
        assert len(second_pass) >= 2 and len(cross) >= 2
        assert all(r.match_session == 0 for r in second_pass[:2])
        assert values['cross_session_closures'] == str(len(cross))
        assert any(r.query_session == r.match_session == 0 for r in records)  # A -> A, pass 1
        _assert_lio_sam_only_got_same_session_closures(driver, records)
        assert values['lio_sam_closures'] == str(len(driver.lio_sam)) != '0'

        # integers given for doubles are doubles, at start and at run time
        client = AsyncParameterClient(driver.node, 'lpr_node')
        assert client.wait_for_services(timeout_sec=10)
        got = driver.settle(client.get_parameters(['database.exclude_recent_s',
                                                   'policy.min_spacing_s']), process)  # fmt: skip
        assert [(v.type, v.double_value) for v in got.values] == [(3, 5.0), (3, 0.0)]
        result = driver.settle(
            client.set_parameters([Parameter('policy.min_spacing_s', value=1)]), process
        )
        assert result.results[0].successful, result.results[0].reason
        got = driver.settle(client.get_parameters(['policy.min_spacing_s']), process)
        assert (got.values[0].type, got.values[0].double_value) == (3, 1.0)

        # save -> reset -> stop: the map stays on disk
        saved = driver.call_trigger('/lpr_node/save_database')
        assert saved.success and stored_count(database) == 6, saved.message
        reset = driver.call_trigger('/lpr_node/reset')
        assert reset.success and 'untouched' in reset.message, reset.message
        _wait(lambda: driver.diagnostics().get('database_size') == '0', 10, process)
        assert stored_count(database) == 6  # a reset touches memory only
        assert process.stop(signal.SIGINT) == 0
    finally:
        process.stop(signal.SIGKILL)
        driver.close()
    log = process.log_text()
    assert 'final save: saved 0 submaps' in log and 'kept in' in log, log[-3000:]
    (backup,) = backups(database)
    assert str(backup) in log
    kept = PlaceDatabase.load(backup)
    assert len(kept) == 6 and kept.run_ids == [0, 1]
    assert stored_count(database) == 0  # what the user reset to

    # the second run: the map restored from its backup, fed by `forestlpr play --clock` into a
    # node on simulated time
    restored = tmp_path / 'restored'
    shutil.copytree(backup, restored)
    _loaded_database_and_sim_time(tmp_path, places, restored)


def _loaded_database_and_sim_time(tmp_path: Path, places, restored: Path) -> None:
    from rosgraph_msgs.msg import Clock

    from forestlpr_ros.database.place_db import PlaceDatabase
    from forestlpr_ros.ros import qos
    from forestlpr_ros.ros.messages import ns_to_time, time_to_ns
    from forestlpr_ros.ros.session import ros_environment

    bag = _bag(tmp_path / 'revisit_bag', places, [0, 1])  # both places: earlier sessions only
    process = _node(
        tmp_path,
        'second',
        parameters={
            'use_sim_time': True,
            'node.odom_topic': 'odom',
            'node.database_path': str(restored),
            'node.diagnostics_period_s': 0.5,
            'node.autosave_period_s': 2,
            'database.exclude_recent_s': 5,
        },
    )
    driver = Driver()
    try:
        process.start()
        _wait(lambda: driver.lio_sam_sub.get_publisher_count() > 0, 120, process)
        assert 'sessions [0, 1]); live submaps are session 2' in process.log_text()
        time.sleep(1.5)
        assert driver.state.diagnostics == []  # no /clock yet: simulated time stands still
        player = subprocess.run(
            [sys.executable, '-m', 'forestlpr_ros.cli.main', 'play', str(bag), '--clock',
             '--rate', '2', '--wait', '30', '--quiet'],
            env={**ros_environment(DOMAIN_ID), 'PYTHONPATH': str(REPO)},
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert player.returncode == 0, player.stderr
        assert '/clock' in player.stdout
        _wait(lambda: len(driver.records()) >= 2, 60, process, driver)
        stamps = [time_to_ns(r.msg.header.stamp) for r in driver.state.diagnostics]
        # the player is gone and simulated time stands still again: move it on from here so
        # the diagnostics timer reports the last submap
        clock = driver.node.create_publisher(Clock, '/clock', qos.clock_qos())

        def reported() -> bool:
            clock.publish(Clock(clock=ns_to_time(T0 + 30 * SECOND)))
            return driver.diagnostics().get('processed') == '2'

        _wait(reported, 30, process, driver)
        log_before_stop = process.log_text()
        assert process.stop(signal.SIGINT) == 0
    finally:
        process.stop(signal.SIGKILL)
        driver.close()
    # the timers ran on the bag's clock: diagnostics stamped with bag time, an autosave
    assert len(stamps) >= 3 and all(T0 <= s <= T0 + 60 * SECOND for s in stamps), stamps
    assert re.search(r'saved [78] submaps', log_before_stop), log_before_stop[-3000:]
    records = driver.records()
    assert [(r.query_session, r.match_session in (0, 1)) for r in records] == [(2, True)] * 2
    assert driver.lio_sam == []  # no closure of an earlier session reaches LIO-SAM
    values = driver.diagnostics()
    assert values['cross_session_closures'] == '2' and values['lio_sam_closures'] == '0'
    assert len(PlaceDatabase.load(restored)) == 8  # saved into the restored folder


@pytest.mark.slow
def test_a_bad_parameter_fails_fast_with_one_line(tmp_path):
    from forestlpr_ros.ros.session import NodeProcess

    bad_file = tmp_path / 'bad.yaml'
    bad_file.write_text('lpr_node:\n  ros__parameters:\n    database:\n      top_k: many\n')
    cases = [
        ({'parameters': {'node.reliability': 'bogus'}}, 'node.reliability must be one of'),
        ({'params_file': bad_file}, 'database.top_k must be an integer'),
        ({'parameters': {'node.queue_size': 0}}, 'node.queue_size must be in [1, 10000]'),
        ({'parameters': {'node.autosave_period_s': 10}}, 'node.database_path is empty'),
        # against the checkpoint's own configuration, read without torch
        ({'parameters': {'preprocess.h_min': 7.0}}, 'preprocess.h_max must be > preprocess.h_min'),
        ({'parameters': {'model.depth': 2}}, 'model.levels must lie in [1, depth=2]'),
    ]
    for kwargs, message in cases:
        process = NodeProcess(DOMAIN_ID, log_path=tmp_path / 'bad.log', **kwargs)
        started = time.monotonic()
        process.start()
        try:
            code = process.process.wait(30)
        finally:
            process.stop(signal.SIGKILL)
        elapsed = time.monotonic() - started
        lines = [line for line in process.log_text().splitlines() if line.strip()]
        assert code == 1, lines
        assert elapsed < 5.0, (elapsed, lines)
        assert len(lines) == 1 and 'cannot start' in lines[0] and message in lines[0], lines
