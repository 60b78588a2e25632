<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>silica_ros</name>
  <version>0.1.0</version>
  <description>ROS 2 node for the SILICA service: glass mask, glass-repaired depth and a point cloud for an RGB-D camera</description>
  <maintainer email="silica@example.com">SILICA maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <!-- paper.launch.py starts realsense2_camera and rviz2 when asked (camera:=true, rviz:=true) -->
  <!-- the SILICA SDK and silica_protocol.ros are pip packages, not rosdep keys: see docs/ros2.md -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
