"""Delivery of the rclpy node per QoS choice, on real ROS 2 (the Kilted wheels in .venv-ros).

For each choice, ``silica_node`` (its console entry point) runs against the app on loopback (the embedded
model at 80 px) while tests/ros/ros2_camera.py publishes ``--count`` real VGA RGB-D triples (the ClearGrasp
D435 crops, ``rgb8`` + ``16UC1`` + camera info) at 15 Hz from a second process, on a DDS domain of this run's
own, localhost only, and records what comes back. Reported per choice: the share of published colour,
depth and camera info messages the node's subscriptions took, of the triples its synchroniser paired
(each then goes to the service), and of the node's results that reached the recorder on each output.

    make install-ros2 && .venv/bin/python bench/ros2_qos.py [--count 45] [--out bench/results/ros2_qos.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "tests" / "ros")]

#: (label, node parameters, the camera's publisher QoS)
RELIABLE10 = {"reliability": "reliable", "depth": 10, "durability": "volatile"}
SENSOR_DATA = {"reliability": "best_effort", "depth": 5, "durability": "volatile"}
CHOICES = [
    ("inputs best_effort depth 5 (sensor data, the old default); camera reliable 10",
     {"input_qos.reliability": "best_effort", "input_qos.depth": 5}, RELIABLE10),
    ("inputs best_effort depth 5; camera best_effort 5 (sensor data)",
     {"input_qos.reliability": "best_effort", "input_qos.depth": 5}, SENSOR_DATA),
    ("inputs reliable depth 1; camera reliable 10", {"input_qos.depth": 1}, RELIABLE10),
    ("inputs reliable depth 5; camera reliable 10", {"input_qos.depth": 5}, RELIABLE10),
    ("inputs reliable depth 10, queue_size 10, outputs reliable depth 10 (the defaults); camera reliable 10", {},
     RELIABLE10),
    ("the defaults, but queue_size 5", {"queue_size": 5}, RELIABLE10),
    ("the defaults, but outputs reliable depth 5", {"output_qos.depth": 5}, RELIABLE10),
    ("the defaults, but queue_size 2 (the paper's node's); camera reliable 10", {"queue_size": 2}, RELIABLE10),
    ("the defaults, but outputs best_effort depth 5", {"output_qos.reliability": "best_effort"}, RELIABLE10),
    ("inputs reliable; camera best_effort 5: incompatible, nothing arrives", {}, SENSOR_DATA),
]
OUTPUTS = {"glass_mask": "Image", "fused_depth": "Image", "aligned_depth": "Image", "points": "PointCloud2",
           "camera_info": "CameraInfo"}


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f}"


def table(doc: dict) -> str:
    """The Markdown table of ``doc`` (docs/ros2.md shows exactly this): each run's shares in %."""
    lines = ["| choice | camera publishes | colour taken | depth taken | camera info taken | triples paired | "
             "results | each output delivered |", "|---|---|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        cam = f"{r['camera_qos']['reliability']} {r['camera_qos']['depth']}"
        if "error" in r:
            what = "incompatible QoS: nothing taken" if r.get("incompatible_qos") else "nothing paired: " + r["error"]
            lines.append(f"| {r['choice'].split(';')[0]} | {cam} | {what} | | | | | |")
            continue
        outs = r["output_share"].values()
        lines.append(f"| {r['choice'].split(';')[0]} | {cam} | {_pct(r['color_in_share'])} | {_pct(r['depth_in_share'])} "
                     f"| {_pct(r['info_in_share'])} | {_pct(r['synced_share'])} | {r['results']} | "
                     f"{_pct(min(outs))}-{_pct(max(outs))} |")
    return "\n".join(lines)


def main() -> None:
    import pytest
    import ros_helpers  # noqa: F401  (tests/ros on the path)
    import test_ros2_node as t
    import yaml
    from conftest import SHARED_DATA

    from app.main import create_app
    from app.settings import Settings
    from silica_core.model.pipeline import SilicaPipeline
    from silica_harness.loopback import LoopbackServer

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=45)
    ap.add_argument("--repeat", type=int, default=2, help="runs of each choice (the load here varies)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "ros2_qos.json"))
    args = ap.parse_args()

    pipe = SilicaPipeline.from_pretrained(device="cpu", processing_resolution=t.rh.PROCESSING)
    app = create_app(Settings(warmup=False, access_log=False, log_level="warning"), pipeline=pipe)
    rows = []
    with tempfile.TemporaryDirectory() as tmp, LoopbackServer(app) as served:
        tmp = Path(tmp)
        env_gen = t.ros_environment(tmp)
        ros_env = next(env_gen)
        frames = t.vga_streams(SHARED_DATA, tmp)["cleargrasp"][0]
        ns = "/silica_bench"
        topics = {"color": f"{ns}/camera/color/image_raw", "depth": f"{ns}/camera/aligned_depth_to_color/image_raw",
                  "info": f"{ns}/camera/color/camera_info"}
        outputs = {n: (f"{ns}/silica/{n}", kind) for n, kind in OUTPUTS.items()}
        for label, extra, camera_qos in [c for c in CHOICES for _ in range(args.repeat)]:
            run = tmp / f"run{len(rows)}"
            run.mkdir()
            params = {"url": served.url, "color_topic": topics["color"], "depth_topic": topics["depth"],
                      "info_topic": topics["info"], "output_prefix": f"{ns}/silica", "outputs": list(OUTPUTS),
                      "deadline_ms": 5000, "max_result_age": 5.0, **extra}
            (run / "params.yaml").write_text(yaml.safe_dump({"silica": {"ros__parameters": params}}))
            out_qos = {"reliability": params.get("output_qos.reliability", "reliable"), "depth": 10,
                       "durability": "volatile"}
            t0 = time.monotonic()
            row = {"choice": label, "node_parameters": extra, "camera_qos": camera_qos, "published": args.count}
            with t.node(ros_env, run / "node.log", "--params-file", str(run / "params.yaml")):
                try:
                    (run / "camera").mkdir()
                    s = t.camera(ros_env, run, frames, topics=topics, outputs=outputs, hardware_id=served.url,
                                 camera_qos=camera_qos, output_qos=out_qos, keep=0, count=args.count,
                                 ready_timeout_s=20.0)
                except (AssertionError, pytest.fail.Exception) as exc:  # nothing arrived: the camera never warmed up
                    why = run / "camera" / "failed.txt"
                    row.update(error=why.read_text().strip()[:300] if why.exists() else str(exc).splitlines()[-1][:300])
                    s = None
            if s is not None:
                v, b = s["diagnostics"][-1]["values"], s["baseline"]["values"]
                n = {k: int(v[k]) - int(b[k]) for k in ("color_in", "depth_in", "info_in", "synced", "published")}
                results = {st for arr in s["arrivals"].values() for st, _ in arr} or {None}
                row.update(rate_hz=round(s["rate_hz"], 2), **{f"{k}_share": round(n[k] / args.count, 3)
                                                              for k in ("color_in", "depth_in", "info_in", "synced")},
                           results=n["published"],
                           output_share={k: round(len(a) / len(results), 3) for k, a in s["arrivals"].items()})
            row["incompatible_qos"] = "incompatible QoS" in (run / "node.log").read_text()
            row["wall_s"] = round(time.monotonic() - t0, 1)
            rows.append(row)
            print(json.dumps(row))
        next(env_gen, None)
    import platform

    doc = {"what": __doc__.split("\n\n")[0], "ros": "ROS 2 Kilted wheels (ros-rclpy 9.1.2, rmw_fastrtps_cpp 9.3.3, "
           "Fast DDS 3.2.3), localhost only", "machine": f"{platform.machine()}, 2 shared cores",
           "rate_hz": 15, "image": "640x480 rgb8 + 16UC1", "rows": rows}
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
    print(table(doc))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
