"""The arguments of ``launch/lpr_node.launch.py`` and what it makes of them, in plain Python
(the launch file only wires them into launch actions), so they are tested without ros2launch.

The Fast DDS profile: the package's ``config/fastdds.xml`` keeps DDS on the loopback
interface. A user who has set ``FASTRTPS_DEFAULT_PROFILES_FILE`` (a multi-machine copy of
it, say) keeps theirs: with ``fastdds_profile:=auto`` the launch sets the package's only when
the environment names none; a path sets that file; ``none`` leaves the environment alone.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

from forestlpr_ros.errors import BadConfig

PROFILE_VARIABLE = 'FASTRTPS_DEFAULT_PROFILES_FILE'
LIO_SAM_TOPIC = '/lio_loop/loop_closure_detection'


class LaunchArgument(NamedTuple):
    name: str
    default: str | None  # None: computed by the launch file (a path in the package's share)
    description: str


ARGUMENTS: tuple[LaunchArgument, ...] = (
    LaunchArgument(
        'namespace', '', 'namespace of the node: its topics, services and parameters follow it'
    ),
    LaunchArgument(
        'use_sim_time', 'false', 'true: the node runs on /clock (a bag played with --clock)'
    ),
    LaunchArgument(
        'params_file', None, "ROS params file of lpr_node (default: the package's lpr_node.yaml)"
    ),
    LaunchArgument(
        'submap_topic', '', 'PointCloud2 submap topic (empty: what params_file says, "submap")'
    ),
    LaunchArgument(
        'odom_topic', '', 'nav_msgs/Odometry topic for submap poses (empty: what params_file says)'
    ),
    LaunchArgument(
        'database_path',
        '',
        'place database folder, loaded at start and saved to (empty: what params_file says)',
    ),
    LaunchArgument('lio_sam', 'false', f'true: publish LIO-SAM closures on {LIO_SAM_TOPIC}'),
    LaunchArgument(
        'fastdds_profile',
        'auto',
        f"Fast DDS profile: auto = the package's loopback one unless {PROFILE_VARIABLE} is "
        'already set, a path = that file, none = leave the environment alone',
    ),
)

_TOPIC_PARAMETERS = {
    'submap_topic': 'node.submap_topic',
    'odom_topic': 'node.odom_topic',
    'database_path': 'node.database_path',
}


def parse_bool(name: str, text: str) -> bool:
    """A launch argument's 'true' / 'false' (as launch's own conditions accept them)."""
    value = str(text).strip().lower()
    if value in ('true', '1', 'yes', 'on'):
        return True
    if value in ('false', '0', 'no', 'off'):
        return False
    raise BadConfig(f'launch argument {name} must be true or false, got {text!r}')


def dds_profile_to_set(
    requested: str, environment: Mapping[str, str], package_profile: str
) -> str | None:
    """The value the launch gives FASTRTPS_DEFAULT_PROFILES_FILE, None to leave it as it is."""
    choice = str(requested).strip()
    if choice.lower() in ('none', ''):
        return None
    if choice.lower() == 'auto':
        return None if environment.get(PROFILE_VARIABLE) else package_profile
    return choice


def node_parameters(values: Mapping[str, str]) -> dict[str, Any]:
    """The parameters the launch arguments set on top of the params file: use_sim_time
    always, topics and database path only where given (so the params file's stand)."""
    use_sim_time = parse_bool('use_sim_time', values['use_sim_time'])
    parameters: dict[str, Any] = {'use_sim_time': use_sim_time}
    for argument, parameter in _TOPIC_PARAMETERS.items():
        if values.get(argument):
            parameters[parameter] = values[argument]
    return parameters


def node_remappings(values: Mapping[str, str]) -> list[tuple[str, str]]:
    if parse_bool('lio_sam', values['lio_sam']):
        return [('loop_closure_detection', LIO_SAM_TOPIC)]
    return []
