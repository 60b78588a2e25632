"""The SDK's side of ROS: the ROS 2 node's logic without rclpy (:mod:`.live`) and ``silica bag --url``'s frame
backend (:mod:`.backend`), both over the robot stream. The message conversions, the colour / depth pairing and
the bag reading they share are the protocol's (:mod:`silica_protocol.ros`); nothing here imports ROS either."""
