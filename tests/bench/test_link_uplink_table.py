"""docs/benchmarks.md shows the adaptive uplink's figures as bench/link.py --set uplink measured them (its
table, aims included, from bench/results/link_uplink.json), the step run's picture, and the run's load."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def load_bench():
    sys.path.insert(0, str(ROOT / "bench"))  # link.py imports link_uplink beside it
    try:
        spec = importlib.util.spec_from_file_location("link_bench", ROOT / "bench" / "link.py")
        bench = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(bench)
    finally:
        sys.path.remove(str(ROOT / "bench"))
    return bench


def test_the_uplink_table_in_the_docs_is_the_recorded_measurement():
    bench = load_bench()
    doc = json.loads((ROOT / "bench" / "results" / "link_uplink.json").read_text())
    docs = (ROOT / "docs" / "benchmarks.md").read_text()
    assert bench.table(doc) in docs
    assert (ROOT / "bench" / "results" / "link_uplink.md").read_text() == bench.table(doc)
    assert "](../bench/results/link_uplink_step.png)" in docs and (ROOT / "bench/results/link_uplink_step.png").stat().st_size
    # the run is what --set uplink makes, every run's load recorded, at a commit whose SDK files were clean
    names = {r["name"] for r in doc["runs"]}
    assert names == {r["name"] for r in bench.link_uplink.RUNS}
    assert all(len(r["load_average_before"]) == 3 and len(r["load_average"]) == 3 for r in doc["runs"])
    assert doc["host"]["load_average_start"] and doc["host"]["load_average_end"]
    assert not doc["sdk"]["sdk_files_modified"] and doc["sdk"]["async_stream_defaults"]["uplink"] is None
    assert doc["aims"] == bench.link_uplink.aims(doc["runs"])
