"""bench/simgpu.py runs (``--tiny``: seconds per step) and writes what it promises; the recorded measurement
(bench/results/simgpu.json) has the fields other tools read, and the docs show its tables as measured."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
RESULTS = REPO / "bench" / "results" / "simgpu.json"


def _bench():
    sys.path.insert(0, str(REPO / "bench"))  # simgpu imports its siblings (ceiling, simdevice, gpu)
    try:
        spec = importlib.util.spec_from_file_location("simgpu_bench", REPO / "bench" / "simgpu.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
        return mod
    finally:
        sys.path.remove(str(REPO / "bench"))


def _check_run(r: dict) -> None:
    assert isinstance(r["curve"], str) and r["mode"] in ("lone", "closed", "open", "periodic")
    assert r["offered_fps"] is None or r["offered_fps"] > 0
    assert 0.0 <= r["device_busy"] <= 1.0 + 1e-6
    assert 0.0 <= r["capacity_fraction"] <= 1.2
    assert r["achieved_fps"] == pytest.approx(r["capacity_fraction"] * r["capacity_fps"], rel=0.02, abs=0.05)
    assert all(int(b) <= r["max_batch_size"] for b in r["batch_histogram"])
    assert len(r["load_average_at_start"]) == 3 and len(r["load_average_at_end"]) == 3


@pytest.mark.slow
def test_the_tiny_bench_runs_over_http_and_the_stream_and_writes_its_json_and_plots(tmp_path):
    out = tmp_path / "simgpu.json"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run([sys.executable, str(REPO / "bench" / "simgpu.py"), "--tiny", "--out", str(out)],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["simulation"].startswith("a SIMULATED device") and len(r["machine"]["load_average_at_end"]) == 3
    assert set(r["curves"]) == {"floor"} and r["curves"]["floor"]["kind"] == "FloorCurve"
    assert r["policies"]["floor"]["derived"]["max_batch_size"] == 1  # bench/gpu.py's rule on a linear curve
    for run in r["alone"] + r["runs"]:
        _check_run(run)
    assert {(a["policy"], a["mode"]) for a in r["alone"]} == {(p, m) for p in ("today", "derived")
                                                              for m in ("lone", "closed", "open", "periodic")}
    assert {(x["transport"], x["mode"]) for x in r["runs"]} == {("http", "lone"), ("http", "closed"),
                                                                ("http", "open"), ("http", "periodic"), ("stream", "closed"),
                                                                ("stream", "open")}
    for run in r["runs"]:
        assert run["answered_ok"] > 0 and run["latency_ms"]["p50"] > 0
        assert set(run["split_ms"]["p50"]) == {"queued", "device", "cpu", "other"}
        assert run["server_cpu_cores"] > 0 and run["cpu_cores_per_device"] == run["server_cpu_cores"]
        (dev,) = run["devices"]
        assert dev["frames"] == sum(int(b) * n for b, n in dev["batch_histogram"].items())
    assert r["alone_scaling"]["scaling"] > 0 and [x["devices_n"] for x in r["alone_scaling"]["runs"]] == [1, 2, 1, 2]
    lone = next(x for x in r["runs"] if x["mode"] == "lone")["devices"][0]["wait_before_step_ms"]
    assert lone["p50"] is not None and lone["p50"] >= 0
    assert set(r["aims"]) == {"scheduler alone", "service"}
    for png in ("simgpu.png", "simgpu_service.png", "simgpu_batches.png"):
        assert (tmp_path / png).stat().st_size > 0
    assert "| aim |" in proc.stdout


def test_the_recorded_measurement_has_the_fields_other_tools_read():
    r = json.loads(RESULTS.read_text())
    assert len(r["machine"]["load_average_at_start"]) == 3 and len(r["machine"]["load_average_at_end"]) == 3
    assert {"floor", "predicted"} <= set(r["curves"])
    for run in r["alone"] + r["runs"]:
        _check_run(run)
    frames = {run["frame"] for run in r["runs"]}
    assert frames == {"480x640", "720x1280"} and {run["transport"] for run in r["runs"]} == {"http", "stream"}
    assert {run["policy"] for run in r["runs"]} == {"today", "derived"}
    offered = sorted({run["offered_fraction"] for run in r["runs"] if run["offered_fraction"]})
    assert offered[-1] > 1.0  # past the device's capacity
    assert r["scaling"]["runs"] and r["alone_scaling"]["runs"]


def test_the_docs_show_the_recorded_tables():
    bench = _bench()
    r = json.loads(RESULTS.read_text())
    assert bench.table(r) in (REPO / "docs" / "benchmarks.md").read_text()
    gpu = (REPO / "docs" / "gpu.md").read_text()
    for part in ("scheduler alone", "service"):
        assert "\n".join(bench.aims_table(r["aims"][part])) in gpu
