"""A camera and a recorder on real rclpy, for tests/ros/test_ros2_node.py (run with .venv-ros's python).

Publishes recorded RGB-D triples (colour ``rgb8``, registered depth ``16UC1``, camera info) at a fixed rate
over DDS, subscribes to the node's outputs and ``/diagnostics``, and writes what it received to a folder:
``summary.json`` (every output's stamp and arrival time, every diagnostics status) and, for the first
``keep`` stamps, each output message's fields (``<output>-<stamp>.npz``).

    python ros2_camera.py CONFIG.json      (CONFIG: see the test)
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

TYPES = {"Image": Image, "PointCloud2": PointCloud2, "CameraInfo": CameraInfo}


def profile(spec: dict) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=spec["depth"],
                      reliability={"reliable": ReliabilityPolicy.RELIABLE,
                                   "best_effort": ReliabilityPolicy.BEST_EFFORT}[spec["reliability"]],
                      durability={"volatile": DurabilityPolicy.VOLATILE,
                                  "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}[spec["durability"]])


def ns_of(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def fields(msg) -> dict:
    """A received message as arrays and plain values."""
    out = {"stamp": ns_of(msg), "frame_id": msg.header.frame_id}
    if isinstance(msg, Image):
        out.update(height=msg.height, width=msg.width, encoding=msg.encoding, step=msg.step,
                   is_bigendian=msg.is_bigendian, data=np.frombuffer(bytes(msg.data), np.uint8))
    elif isinstance(msg, PointCloud2):
        out.update(height=msg.height, width=msg.width, point_step=msg.point_step, row_step=msg.row_step,
                   is_dense=msg.is_dense, is_bigendian=msg.is_bigendian, data=np.frombuffer(bytes(msg.data), np.uint8),
                   fields=json.dumps([(f.name, f.offset, f.datatype, f.count) for f in msg.fields]))
    else:
        out.update(height=msg.height, width=msg.width, distortion_model=msg.distortion_model, d=np.array(msg.d),
                   k=np.array(msg.k), r=np.array(msg.r), p=np.array(msg.p))
    return out


class Camera:
    def __init__(self, cfg: dict):
        self.cfg = cfg
        self.node = rclpy.create_node("silica_test_camera")
        q = profile(cfg["camera_qos"])
        t = cfg["topics"]
        self.pub = {"color": self.node.create_publisher(Image, t["color"], q),
                    "depth": self.node.create_publisher(Image, t["depth"], q),
                    "info": self.node.create_publisher(CameraInfo, t["info"], q)}
        self.lock = threading.Lock()
        self.arrivals: dict = {name: [] for name in cfg["outputs"]}
        self.saved: dict = {}
        self.keep: list = []
        self.diagnostics: list = []
        self.min_stamp = 1 << 62  # outputs of the warm-up frames are not recorded
        oq = profile(cfg["output_qos"])
        self.subs = [self.node.create_subscription(TYPES[kind], topic, lambda m, n=name: self._output(n, m), oq)
                     for name, (topic, kind) in cfg["outputs"].items()]
        self.subs.append(self.node.create_subscription(DiagnosticArray, "/diagnostics", self._diag, 10))
        f = np.load(cfg["frames"])
        self.rgb, self.depth_mm, self.k = f["rgb"], f["depth_mm"], f["k"]
        self.d, self.model = [float(x) for x in cfg["d"]], cfg["model"]

    def now_ns(self) -> int:
        return self.node.get_clock().now().nanoseconds

    def _output(self, name: str, msg) -> None:
        arrived, stamp = self.now_ns(), ns_of(msg)
        if stamp < self.min_stamp:
            return
        with self.lock:
            self.arrivals[name].append((stamp, arrived))
            if stamp not in self.keep and len(self.keep) < self.cfg["keep"]:
                self.keep.append(stamp)
            if stamp in self.keep:
                self.saved[(name, stamp)] = fields(msg)

    def _diag(self, msg) -> None:
        for s in msg.status:
            if s.name == "silica: stream" and s.hardware_id == self.cfg["hardware_id"]:
                with self.lock:
                    self.diagnostics.append({"received_ns": self.now_ns(), "level": int.from_bytes(s.level, "little")
                                             if isinstance(s.level, bytes) else int(s.level), "message": s.message,
                                             "values": {kv.key: kv.value for kv in s.values}})

    def connected(self) -> bool:
        with self.lock:
            return bool(self.diagnostics) and self.diagnostics[-1]["values"].get("connected") == "True"

    def matched(self) -> bool:
        return all(p.get_subscription_count() > 0 for p in self.pub.values()) and \
            all(s.get_publisher_count() > 0 for s in self.subs)

    def triple(self, i: int, stamp: int):
        j = i % len(self.rgb)
        h, w = self.depth_mm.shape[1:]
        frame = self.cfg["frame_id"]

        def header(msg, ns):
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
            msg.header.frame_id = frame
            return msg

        color = header(Image(height=h, width=w, encoding="rgb8", is_bigendian=0, step=3 * w), stamp)
        color.data = self.rgb[j].tobytes()
        depth = header(Image(height=h, width=w, encoding="16UC1", is_bigendian=0, step=2 * w),
                       stamp + self.cfg["depth_lag_ns"])
        depth.data = self.depth_mm[j].astype("<u2").tobytes()
        fx, fy, cx, cy = (float(x) for x in self.k[j])
        info = header(CameraInfo(height=h, width=w, distortion_model=self.model), stamp)
        info.d = self.d
        info.k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
        info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        info.p = [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        return color, depth, info

    def run(self) -> dict:
        ex = SingleThreadedExecutor()
        ex.add_node(self.node)
        spinner = threading.Thread(target=ex.spin, daemon=True)
        spinner.start()
        end = time.monotonic() + self.cfg["ready_timeout_s"]
        while not (self.matched() and self.connected()):
            if time.monotonic() > end:
                raise SystemExit(f"not ready: matched={self.matched()} connected={self.connected()}")
            time.sleep(0.05)
        period = 1.0 / self.cfg["rate_hz"]
        # warm up until the node has matched all three inputs (discovery is not symmetric: this side matching
        # the node's readers does not mean they match it yet), then count from a fresh diagnostics message
        i, end = 0, time.monotonic() + self.cfg["ready_timeout_s"]
        while True:
            with self.lock:
                v = self.diagnostics[-1]["values"]
            if all(int(v.get(k, 0)) > 0 for k in ("color_in", "depth_in", "info_in")):
                break
            if time.monotonic() > end:
                raise SystemExit(f"the node never received all inputs: {v}")
            color, depth, info = self.triple(i, self.now_ns())
            for name, msg in (("color", color), ("info", info), ("depth", depth)):
                self.pub[name].publish(msg)
            i += 1
            time.sleep(period)
        time.sleep(1.0)  # the warm-up's last messages counted before the baseline
        with self.lock:
            start = len(self.diagnostics)
        while True:
            with self.lock:
                if len(self.diagnostics) > start:
                    baseline = self.diagnostics[-1]
                    self.arrivals = {name: [] for name in self.arrivals}
                    self.keep.clear()
                    self.saved.clear()
                    self.min_stamp = self.now_ns()
                    break
            time.sleep(0.02)
        published, t0 = [], time.monotonic()
        for i in range(self.cfg["count"]):
            stamp = self.now_ns()
            color, depth, info = self.triple(i, stamp)
            self.pub["color"].publish(color)
            self.pub["info"].publish(info)
            self.pub["depth"].publish(depth)
            published.append(stamp)
            time.sleep(max(0.0, t0 + (i + 1) * period - time.monotonic()))
        rate = len(published) / (time.monotonic() - t0)
        # wait for the results to stop coming, then for a diagnostics message that counts them all
        last, quiet = None, time.monotonic()
        end = time.monotonic() + self.cfg["drain_s"]
        while time.monotonic() < end:
            with self.lock:
                n = sum(len(v) for v in self.arrivals.values())
            if n != last:
                last, quiet = n, time.monotonic()
            elif time.monotonic() - quiet > self.cfg.get("quiet_s", 4.0):  # > a reliable writer's 3 s heartbeat
                break
            time.sleep(0.1)
        mark = self.now_ns()
        end = time.monotonic() + 5.0
        while time.monotonic() < end:
            with self.lock:
                if any(d["received_ns"] > mark for d in self.diagnostics):
                    break
            time.sleep(0.05)
        ex.shutdown(timeout_sec=2.0)
        spinner.join(5.0)  # a thread still in the executor at rclpy.shutdown aborts the process
        with self.lock:
            return {"published": published, "rate_hz": rate, "arrivals": self.arrivals, "baseline": baseline,
                    "warmup_triples": i,
                    "diagnostics": self.diagnostics, "saved": sorted(f"{n}-{s}" for n, s in self.saved)}, \
                dict(self.saved)


def main() -> None:
    cfg = json.loads(Path(sys.argv[1]).read_text())
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    rclpy.init()
    try:
        cam = Camera(cfg)
        summary, saved = cam.run()
    except SystemExit as exc:  # the reason, where the caller finds it (rclpy's shutdown may abort the process)
        (out / "failed.txt").write_text(str(exc))
        raise
    except Exception:
        import traceback

        (out / "failed.txt").write_text(traceback.format_exc())
        raise
    finally:
        if "cam" in locals():
            cam.node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    for (name, stamp), f in saved.items():
        np.savez(out / f"{name}-{stamp}.npz", **f)
    (out / "summary.json").write_text(json.dumps(summary))


if __name__ == "__main__":
    main()
