"""docs/ros2.md shows the delivery per QoS choice that bench/ros2_qos.py measured, as measured, and the node's
defaults are a choice that delivered at least 95 % of the triples in every run."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_the_qos_table_in_the_docs_is_the_recorded_measurement():
    spec = importlib.util.spec_from_file_location("ros2_qos_bench", ROOT / "bench" / "ros2_qos.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    doc = json.loads((ROOT / "bench" / "results" / "ros2_qos.json").read_text())
    assert bench.table(doc) in (ROOT / "docs" / "ros2.md").read_text()
    sys.path.insert(0, str(ROOT / "clients" / "ros2"))
    from silica_ros import settings

    defaults = [r for r in doc["rows"] if r["node_parameters"] == {} and r["camera_qos"]["reliability"] == "reliable"]
    assert defaults and {k: settings.PARAMETERS[k] for k in ("input_qos.reliability", "input_qos.depth",
                                                             "queue_size")} == {
        "input_qos.reliability": "reliable", "input_qos.depth": 10, "queue_size": 10}
    for r in defaults:
        assert min(r["color_in_share"], r["depth_in_share"], r["synced_share"]) >= 0.95, r
    old = [r for r in doc["rows"] if r["node_parameters"].get("input_qos.reliability") == "best_effort"]
    assert all("error" in r or r["synced_share"] < 0.5 for r in old)  # why the default changed
