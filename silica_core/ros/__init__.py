"""ROS glue: ``sensor_msgs`` conversion (:mod:`.messages`), colour/depth pairing (:mod:`.pairing`), frames in
and result messages out (:mod:`.frames`), the two ways to compute a frame (:mod:`.backends`), recorded bags
(:mod:`.bag`, needs ``rosbags``) and the live node's logic (:mod:`.live`). Nothing here imports ROS: the same
code serves ``silica bag`` and the rclpy node in ``clients/ros2`` (docs/ros2.md)."""
