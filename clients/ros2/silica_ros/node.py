"""``silica_node``: subscribes to an RGB-D camera (colour, registered depth, camera info), pairs colour and
depth with an approximate-time policy (:mod:`silica_ros.sync`), streams each pair to the SILICA service
(latest frame wins) and publishes the glass mask, fused and aligned depth, the point cloud, the camera
info of the outputs' geometry and, when asked, the overlay image, under the colour image's header, plus
``/diagnostics`` (deliveries, drops, result age).

The subscription callbacks only store messages and hand a pair to a worker thread (:mod:`silica_ros.handoff`):
converting, undistorting and sending never hold up the executor. Everything but the ROS plumbing is
``silica_client.ros.live.LiveBridge`` and :mod:`silica_ros.settings`; docs/ros2.md says what was run where.
"""

from __future__ import annotations

import array
import os
from collections import Counter, deque

import rclpy
import rclpy.executors
import rclpy.logging
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField, RegionOfInterest
from std_msgs.msg import Header

from silica_client.ros.live import LiveBridge
from silica_protocol.ros.frames import OUTPUT_TYPES
from silica_protocol.ros.messages import build_message
from silica_ros import settings as st
from silica_ros.handoff import LatestHandoff
from silica_ros.sync import ApproximateTime

try:  # Iron and later
    from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
except ImportError:  # Humble
    from rclpy.qos_event import PublisherEventCallbacks, SubscriptionEventCallbacks

COLOR_TRANSPORTS = {"raw": Image, "compressed": CompressedImage}
DEPTH_TRANSPORTS = {"raw": Image, "compressedDepth": CompressedImage}
TYPES = {"builtin_interfaces/msg/Time": Time, "std_msgs/msg/Header": Header, "sensor_msgs/msg/Image": Image,
         "sensor_msgs/msg/PointCloud2": PointCloud2, "sensor_msgs/msg/PointField": PointField,
         "sensor_msgs/msg/CameraInfo": CameraInfo, "sensor_msgs/msg/RegionOfInterest": RegionOfInterest}
LEVELS = {"OK": DiagnosticStatus.OK, "WARN": DiagnosticStatus.WARN, "ERROR": DiagnosticStatus.ERROR}
RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT}
DURABILITY = {"volatile": DurabilityPolicy.VOLATILE, "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}
#: camera infos kept to find the one of a colour frame's stamp
INFOS = 8


def rclpy_array(name: str, values):
    """numpy -> what rclpy's generated setters take: array.array for sequences, lists for fixed arrays."""
    if name == "data":
        return array.array("B", values.tobytes())
    if name == "d":
        return array.array("d", values.astype("float64").tobytes())
    return [float(x) for x in values]


def qos_profile(spec: dict) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(spec["depth"]),
                      reliability=RELIABILITY[spec["reliability"]], durability=DURABILITY[spec["durability"]])


def stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


class SilicaNode(Node):
    def __init__(self):
        super().__init__("silica")
        for name, default in st.PARAMETERS.items():
            self.declare_parameter(name, default)
        for name in st.PAPER:  # the paper's names: any type, unset unless given
            self.declare_parameter(name, descriptor=ParameterDescriptor(dynamic_typing=True))
        values = {name: self.get_parameter(name).value for name in st.PARAMETERS}
        paper = {n: v for n in st.PAPER if (v := self.get_parameter(n).value) is not None}
        s, notes = st.resolve(values, paper)
        for note in notes:
            self.get_logger().info(note)
        self.s, self.url = s, s["url"]
        self.counts: Counter = Counter()
        self.qos_problems: list = []
        out_qos = qos_profile(st.qos(s, "output_qos"))
        self._pubs = {n: self.create_publisher(
            TYPES[OUTPUT_TYPES[n]], st.topic(s, n), out_qos,
            event_callbacks=PublisherEventCallbacks(incompatible_qos=lambda e, n=n: self._incompatible(n, e)))
            for n in s["outputs"]}
        self._diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.bridge = LiveBridge(s["url"], self._publish, clock=self._now,
                                 **st.bridge_options(s, os.environ.get("SILICA_API_KEY")))
        self._handoff = LatestHandoff(self._process)
        self._failed_seen = 0
        self._sync = ApproximateTime(2, s["slop"], s["queue_size"], self._paired)
        self._infos: deque = deque(maxlen=INFOS)
        in_qos = qos_profile(st.qos(s, "input_qos"))
        inputs = [(COLOR_TRANSPORTS[s["color_transport"]], s["color_topic"], lambda m: self._input(0, m)),
                  (DEPTH_TRANSPORTS[s["depth_transport"]], s["depth_topic"], lambda m: self._input(1, m)),
                  (CameraInfo, s["info_topic"], self._info)]
        self._subs = [self.create_subscription(
            cls, topic, cb, in_qos,
            event_callbacks=SubscriptionEventCallbacks(incompatible_qos=lambda e, t=topic: self._incompatible(t, e)))
            for cls, topic, cb in inputs]
        self.create_timer(s["diagnostics_period"], self._report)
        if not self.bridge.try_start():
            self.get_logger().error(f"{self.bridge.last_error}; retrying every {s['diagnostics_period']} s")
        else:
            self._check_model()
        self.get_logger().info(
            f"{s['color_topic']} + {s['depth_topic']} + {s['info_topic']} ({st.qos(s, 'input_qos')}) -> {self.url} -> "
            f"{', '.join(self._pubs[n].topic_name for n in s['outputs'])} ({st.qos(s, 'output_qos')})")

    # --- the executor's callbacks: store and return

    def _input(self, i: int, msg) -> None:
        self.counts[("color_in", "depth_in")[i]] += 1
        self._sync.add(i, stamp_ns(msg), msg)

    def _info(self, msg) -> None:
        self.counts["info_in"] += 1
        self._infos.append((stamp_ns(msg), msg))

    def _paired(self, color, depth) -> None:
        self.counts["synced"] += 1
        if not self._infos:
            self.counts["no_camera_info"] += 1
            return
        t = stamp_ns(color)
        # the colour's own camera info; when it was late or lost, the nearest (a calibration does not change)
        info = min(self._infos, key=lambda x: (abs(x[0] - t), -x[0]))[1]
        self._handoff.put((color, depth, info))

    def _incompatible(self, where: str, event) -> None:
        text = f"incompatible QoS with {where} ({event.last_policy_kind}): see input_qos / output_qos"
        if text not in self.qos_problems:
            self.qos_problems.append(text)
            self.get_logger().warning(text)

    # --- the worker thread and the stream's thread

    def _process(self, triple) -> None:
        self.bridge.submit(*triple)

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _publish(self, name: str, fields: dict) -> None:
        self._pubs[name].publish(build_message(TYPES, OUTPUT_TYPES[name], fields, rclpy_array))

    # --- the timer

    def _check_model(self) -> None:
        for text in st.model_mismatches(self.s, self.bridge.service_model):
            self.get_logger().warning(text)

    def _report(self) -> None:
        if self.bridge._stream is None:
            if self.bridge.try_start():
                self._check_model()
            else:
                self.get_logger().warning(self.bridge.last_error, throttle_duration_sec=10.0)
        level, message, values = self.bridge.diagnostics()
        values.update({k: self.counts.get(k, 0) for k in ("color_in", "depth_in", "info_in", "synced",
                                                           "no_camera_info")})
        values["sync_dropped"] = self._sync.counts["dropped"]
        values["sync_late"] = self._sync.counts["late"]
        values["replaced"] = self._handoff.counts["replaced"]
        values["service_model"] = self.bridge.service_model.get("name")
        problems = self.qos_problems + st.model_mismatches(self.s, self.bridge.service_model)
        failed = self._handoff.counts["failed"]
        values["worker_failed"] = failed
        if failed > self._failed_seen:  # a pair the worker could not hand on since the last report
            problems.append(f"worker: {self._handoff.last_error}")
        self._failed_seen = failed
        if problems and level == "OK":
            level, message = "WARN", "; ".join(problems)
        elif problems:
            message = f"{message}; {'; '.join(problems)}"
        status = DiagnosticStatus(level=LEVELS[level], name="silica: stream", message=message, hardware_id=self.url,
                                  values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag.publish(msg)

    def close(self) -> None:
        self._handoff.close()
        self.bridge.close()


def main(args=None) -> None:
    rclpy.init(args=args)
    node = None
    try:
        node = SilicaNode()
        rclpy.spin(node)
    except ValueError as exc:  # a bad parameter: say which, and stop
        rclpy.logging.get_logger("silica").fatal(str(exc))
        raise SystemExit(2) from None
    except (KeyboardInterrupt, getattr(rclpy.executors, "ExternalShutdownException", KeyboardInterrupt)):
        pass
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    main()
