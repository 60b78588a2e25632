"""The SILICA ROS 2 node: a thin rclpy layer over silica_protocol.ros (docs/ros2.md)."""
