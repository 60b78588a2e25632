"""``ros2 launch silica_ros paper.launch.py url:=http://gpu-host:8000 [camera:=true] [rviz:=false]``: what the
paper authors' launch file starts, with this node: a RealSense (``realsense2_camera``'s rs_launch.py, camera
and namespace ``camera1``) unless ``camera:=false``, ``silica_node`` under that node's name with
config/params.yaml (their parameters plus ``url``; or ``params_file``), and RViz when ``rviz:=true``."""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, IncludeLaunchDescription, OpaqueFunction
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def _actions(context):
    actions = []
    if LaunchConfiguration("camera").perform(context).lower() == "true":
        rs = os.path.join(get_package_share_directory("realsense2_camera"), "launch", "rs_launch.py")
        actions.append(IncludeLaunchDescription(PythonLaunchDescriptionSource(rs), launch_arguments={
            "camera_name": "camera1", "camera_namespace": "camera1"}.items()))
    params = [LaunchConfiguration("params_file").perform(context)]
    url = LaunchConfiguration("url").perform(context)
    if url:
        params.append({"url": url})
    actions.append(Node(package="silica_ros", executable="silica_node", name="silica_node", output="screen",
                        parameters=params))
    if LaunchConfiguration("rviz").perform(context).lower() == "true":
        actions.append(Node(package="rviz2", executable="rviz2", name="rviz2", output="screen"))
    return actions


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory("silica_ros"), "config", "params.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="node parameters (YAML, the paper's names)"),
        DeclareLaunchArgument("url", default_value="", description="the SILICA service (default: the file's)"),
        DeclareLaunchArgument("camera", default_value="true", description="start realsense2_camera as camera1"),
        DeclareLaunchArgument("rviz", default_value="false", description="start RViz"),
        OpaqueFunction(function=_actions),
    ])
