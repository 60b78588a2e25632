"""``ros2 launch silica_ros silica.launch.py [params_file:=my.yaml] [url:=http://host:8000]``: the node with
config/silica.yaml (or ``params_file``); ``url``, when given, overrides the file's."""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def _node(context):
    params = [LaunchConfiguration("params_file").perform(context)]
    url = LaunchConfiguration("url").perform(context)
    if url:
        params.append({"url": url})
    return [Node(package="silica_ros", executable="silica_node", name="silica", output="screen", parameters=params)]


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory("silica_ros"), "config", "silica.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params, description="node parameters (YAML)"),
        DeclareLaunchArgument("url", default_value="", description="the SILICA service (default: the file's)"),
        OpaqueFunction(function=_node),
    ])
