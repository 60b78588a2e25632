"""``silica_node``: subscribes to an RGB-D camera (colour, registered depth, camera info) through
message_filters' ApproximateTimeSynchronizer, streams each triple to the SILICA service (latest frame wins)
and publishes ``<prefix>/glass_mask``, ``fused_depth``, ``aligned_depth``, ``points`` and ``camera_info``
under the colour image's header, plus ``/diagnostics`` (result age, drops).

Everything but the ROS plumbing is ``silica_client.ros.live.LiveBridge``, which is tested without ROS;
this file was not run where it was written (no rclpy there): docs/ros2.md says what was.
"""

from __future__ import annotations

import array
import os

import message_filters
import rclpy
import rclpy.executors
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField, RegionOfInterest
from std_msgs.msg import Header

from silica_client.ros.live import LiveBridge
from silica_protocol.ros.frames import OUTPUT_TYPES, OUTPUTS, check_outputs
from silica_protocol.ros.messages import build_message

#: parameter -> default (config/silica.yaml lists the same)
PARAMETERS = {
    "url": "http://127.0.0.1:8000",
    "api_key": "",
    "color_topic": "/camera/color/image_raw",
    "color_transport": "raw",
    "depth_topic": "/camera/aligned_depth_to_color/image_raw",
    "depth_transport": "raw",
    "info_topic": "/camera/color/camera_info",
    "outputs": list(OUTPUTS),
    "output_prefix": "/silica",
    "depth_encoding": "input",
    "rectified": False,
    "point_stride": 1,
    "slop": 0.05,
    "queue_size": 10,
    "image_encoding": "jpeg",
    "deadline_ms": 500,
    "fusion": "replace",
    "diagnostics_period": 1.0,
    "max_result_age": 1.0,
}
#: ``*_transport`` parameter -> message class subscribed to
COLOR_TRANSPORTS = {"raw": Image, "compressed": CompressedImage}
DEPTH_TRANSPORTS = {"raw": Image, "compressedDepth": CompressedImage}
TYPES = {"builtin_interfaces/msg/Time": Time, "std_msgs/msg/Header": Header, "sensor_msgs/msg/Image": Image,
         "sensor_msgs/msg/PointCloud2": PointCloud2, "sensor_msgs/msg/PointField": PointField,
         "sensor_msgs/msg/CameraInfo": CameraInfo, "sensor_msgs/msg/RegionOfInterest": RegionOfInterest}
LEVELS = {"OK": DiagnosticStatus.OK, "WARN": DiagnosticStatus.WARN, "ERROR": DiagnosticStatus.ERROR}


def rclpy_array(name: str, values):
    """numpy -> what rclpy's generated setters take: array.array for sequences, lists for fixed arrays."""
    if name == "data":
        return array.array("B", values.tobytes())
    if name == "d":
        return array.array("d", values.astype("float64").tobytes())
    return [float(x) for x in values]


def _choice(name: str, value: str, options: dict):
    if value not in options:
        raise ValueError(f"parameter {name} must be one of {', '.join(options)}, not {value!r}")
    return options[value]


class SilicaNode(Node):
    def __init__(self):
        super().__init__("silica")
        for name, default in PARAMETERS.items():
            self.declare_parameter(name, default)
        p = {name: self.get_parameter(name).value for name in PARAMETERS}
        outputs = check_outputs(p["outputs"])
        prefix = p["output_prefix"].rstrip("/")
        self._pubs = {n: self.create_publisher(TYPES[OUTPUT_TYPES[n]], f"{prefix}/{n}", 10) for n in outputs}
        self._diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.url = p["url"]
        self.bridge = LiveBridge(
            p["url"], self._publish, api_key=p["api_key"] or os.environ.get("SILICA_API_KEY") or None,
            outputs=outputs, depth_encoding=None if p["depth_encoding"] == "input" else p["depth_encoding"],
            rectified=p["rectified"], point_stride=p["point_stride"], image_encoding=p["image_encoding"],
            deadline_ms=p["deadline_ms"] or None, fusion=p["fusion"], clock=self._now, max_age_s=p["max_result_age"])
        subs = [
            message_filters.Subscriber(self, _choice("color_transport", p["color_transport"], COLOR_TRANSPORTS),
                                       p["color_topic"], qos_profile=qos_profile_sensor_data),
            message_filters.Subscriber(self, _choice("depth_transport", p["depth_transport"], DEPTH_TRANSPORTS),
                                       p["depth_topic"], qos_profile=qos_profile_sensor_data),
            message_filters.Subscriber(self, CameraInfo, p["info_topic"], qos_profile=qos_profile_sensor_data),
        ]
        self._sync = message_filters.ApproximateTimeSynchronizer(subs, p["queue_size"], p["slop"])
        self._sync.registerCallback(self.bridge.submit)
        self.create_timer(p["diagnostics_period"], self._report)
        if not self.bridge.try_start():
            self.get_logger().error(f"{self.bridge.last_error}; retrying every {p['diagnostics_period']} s")
        self.get_logger().info(f"{p['color_topic']} + {p['depth_topic']} + {p['info_topic']} -> {self.url} -> "
                               f"{', '.join(f'{prefix}/{n}' for n in outputs)}")

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _publish(self, name: str, fields: dict) -> None:  # on the stream's thread
        self._pubs[name].publish(build_message(TYPES, OUTPUT_TYPES[name], fields, rclpy_array))

    def _report(self) -> None:
        if not self.bridge.try_start():
            self.get_logger().warning(self.bridge.last_error, throttle_duration_sec=10.0)
        level, message, values = self.bridge.diagnostics()
        status = DiagnosticStatus(level=LEVELS[level], name="silica: stream", message=message, hardware_id=self.url,
                                  values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag.publish(msg)


def main(args=None) -> None:
    rclpy.init(args=args)
    node = SilicaNode()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, getattr(rclpy.executors, "ExternalShutdownException", KeyboardInterrupt)):
        pass
    finally:
        node.bridge.close()
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    main()
