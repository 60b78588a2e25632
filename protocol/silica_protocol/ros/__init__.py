"""ROS glue the robot and the service share: ``sensor_msgs`` conversion (:mod:`.messages`), colour/depth pairing
(:mod:`.pairing`), frames in and result messages out (:mod:`.frames`) and recorded bags (:mod:`.bag`, needs
``rosbags``; it computes frames through a backend it is given). Nothing here imports ROS, the SDK or the model:
``silica bag`` (with the local model's backend, :mod:`silica_core.local_backend`, or the service's,
:mod:`silica_client.ros.backend`) and the rclpy node in ``clients/ros2`` (:mod:`silica_client.ros.live`) share
it (docs/ros2.md)."""
