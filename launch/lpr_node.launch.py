"""Launch lpr_node with the package's parameters file (needs a full ROS 2 install with
ros2launch; the venv has no launch package, use `lpr_node --ros-args ...` there).

    ros2 launch forestlpr_ros lpr_node.launch.py
    ros2 launch forestlpr_ros lpr_node.launch.py namespace:=robot1 use_sim_time:=true \
        submap_topic:=/lio_sam/submap odom_topic:=/lio_sam/mapping/odometry lio_sam:=true
    ros2 launch forestlpr_ros lpr_node.launch.py --show-args   # every argument, described

With ``lio_sam:=true`` the LIO-SAM output is remapped to /lio_loop/loop_closure_detection.
FASTRTPS_DEFAULT_PROFILES_FILE is only set when the environment has none
(``fastdds_profile``); the arguments are defined in forestlpr_ros.ros.launch_support.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, OpaqueFunction, SetEnvironmentVariable
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from forestlpr_ros.ros import launch_support
from launch import LaunchDescription


def _share() -> str:
    return get_package_share_directory('forestlpr_ros')


def _node_and_environment(context, *args, **kwargs):
    values = {
        argument.name: LaunchConfiguration(argument.name).perform(context)
        for argument in launch_support.ARGUMENTS
    }
    actions = []
    environment = getattr(context, 'environment', os.environ)
    profile = launch_support.dds_profile_to_set(
        values['fastdds_profile'], environment, os.path.join(_share(), 'config', 'fastdds.xml')
    )
    if profile is not None:
        actions.append(SetEnvironmentVariable(launch_support.PROFILE_VARIABLE, profile))
    actions.append(
        Node(
            package='forestlpr_ros',
            executable='lpr_node',
            name='lpr_node',
            namespace=values['namespace'],
            output='screen',
            parameters=[values['params_file'], launch_support.node_parameters(values)],
            remappings=launch_support.node_remappings(values),
        )
    )
    return actions


def generate_launch_description() -> LaunchDescription:
    defaults = {'params_file': os.path.join(_share(), 'config', 'lpr_node.yaml')}
    declared = [
        DeclareLaunchArgument(
            argument.name,
            default_value=defaults.get(argument.name, argument.default),
            description=argument.description,
        )
        for argument in launch_support.ARGUMENTS
    ]
    return LaunchDescription([*declared, OpaqueFunction(function=_node_and_environment)])
