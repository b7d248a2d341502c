"""launch/lpr_node.launch.py's arguments and decisions (forestlpr_ros.ros.launch_support):
described arguments, a user's DDS profile left alone, parameters only where given. The venv
has no ros2launch, so the launch file itself is checked as source."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from forestlpr_ros.errors import BadConfig
from forestlpr_ros.ros import launch_support
from forestlpr_ros.ros.launch_support import (
    ARGUMENTS,
    dds_profile_to_set,
    node_parameters,
    node_remappings,
)

LAUNCH_FILE = Path(__file__).resolve().parent.parent / 'launch' / 'lpr_node.launch.py'
PACKAGE_PROFILE = '/opt/ws/share/forestlpr_ros/config/fastdds.xml'


def _defaults(**given: str) -> dict[str, str]:
    values = {a.name: a.default if a.default is not None else '/p.yaml' for a in ARGUMENTS}
    values.update(given)
    return values


def test_every_argument_is_described_and_the_usual_ones_exist():
    names = [a.name for a in ARGUMENTS]
    for name in ('namespace', 'use_sim_time', 'params_file', 'submap_topic', 'odom_topic',
                 'lio_sam', 'fastdds_profile'):  # fmt: skip
        assert name in names
    assert len(set(names)) == len(names)
    assert all(len(a.description) > 20 for a in ARGUMENTS)


def test_a_users_dds_profile_is_kept():
    user = {'FASTRTPS_DEFAULT_PROFILES_FILE': '/home/me/multi_machine.xml'}
    assert dds_profile_to_set('auto', user, PACKAGE_PROFILE) is None
    assert dds_profile_to_set('auto', {}, PACKAGE_PROFILE) == PACKAGE_PROFILE
    assert dds_profile_to_set('auto', {'FASTRTPS_DEFAULT_PROFILES_FILE': ''}, PACKAGE_PROFILE) == (
        PACKAGE_PROFILE
    )
    assert dds_profile_to_set('/etc/dds.xml', user, PACKAGE_PROFILE) == '/etc/dds.xml'
    assert dds_profile_to_set('none', {}, PACKAGE_PROFILE) is None


def test_parameters_only_where_given_and_use_sim_time_typed():
    assert node_parameters(_defaults()) == {'use_sim_time': False}
    given = node_parameters(
        _defaults(use_sim_time='True', odom_topic='/lio_sam/mapping/odometry', database_path='m')
    )
    assert given == {
        'use_sim_time': True,
        'node.odom_topic': '/lio_sam/mapping/odometry',
        'node.database_path': 'm',
    }
    with pytest.raises(BadConfig, match='use_sim_time must be true or false'):
        node_parameters(_defaults(use_sim_time='maybe'))


def test_lio_sam_remaps_the_detection_topic():
    assert node_remappings(_defaults()) == []
    assert node_remappings(_defaults(lio_sam='true')) == [
        ('loop_closure_detection', '/lio_loop/loop_closure_detection')
    ]


def test_launch_file_declares_these_arguments_and_sets_no_profile_unconditionally():
    tree = ast.parse(LAUNCH_FILE.read_text())
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call)]

    def named(call: ast.Call) -> str:
        return getattr(call.func, 'id', getattr(call.func, 'attr', ''))

    declares = [c for c in calls if named(c) == 'DeclareLaunchArgument']
    assert declares and all(any(k.arg == 'description' for k in c.keywords) for c in declares)
    assert 'launch_support.ARGUMENTS' in ast.unparse(tree)
    # the environment variable is only set from inside the guarded launch-time function
    setters = [c for c in calls if named(c) == 'SetEnvironmentVariable']
    function = next(
        f for f in ast.walk(tree)
        if isinstance(f, ast.FunctionDef) and f.name == '_node_and_environment'
    )  # fmt: skip
    assert setters and all(s in list(ast.walk(function)) for s in setters)
    assert launch_support.PROFILE_VARIABLE == 'FASTRTPS_DEFAULT_PROFILES_FILE'
