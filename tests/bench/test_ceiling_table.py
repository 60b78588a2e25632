"""docs/benchmarks.md shows the serving-ceiling figures bench/ceiling.py measured, as measured, and the
report's ratios are the ones its rows give."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _bench():
    spec = importlib.util.spec_from_file_location("ceiling_bench", ROOT / "bench" / "ceiling.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_ceiling_tables_in_the_docs_are_the_recorded_measurement():
    report = json.loads((ROOT / "bench" / "results" / "ceiling.json").read_text())
    main, *others = report["trees"]
    first = main["closed_loop"][0]
    if others:
        base = others[0]["closed_loop"][0]
        assert report["ratios"]["ceiling_vs_baseline"] == pytest.approx(first["requests_per_s"] / base["requests_per_s"],
                                                                        abs=0.01)
        assert report["ratios"]["cpu_per_frame_baseline_over_main"] == pytest.approx(
            base["server_cpu_ms_per_frame"] / first["server_cpu_ms_per_frame"], abs=0.01)
    if report.get("litserve"):
        assert report["ratios"]["requests_per_s_vs_litserve"] == pytest.approx(
            first["requests_per_s"] / report["litserve"]["requests_per_s"], abs=0.01)
    assert _bench().table(report) in (ROOT / "docs" / "benchmarks.md").read_text()


def test_the_raw_client_frames_a_valid_multipart_request():
    """The bench's hand-built request is what the service parses (a 200 against the real app in-process)."""
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import Settings
    from silica_core.model.pipeline import SilicaPipeline

    bench = _bench()
    jpeg, png = bench.frame_bytes()
    body = bench.multipart(jpeg, png)
    pipe = SilicaPipeline.from_pretrained(device="cpu", processing_resolution=64)
    with TestClient(create_app(Settings(warmup=False), pipeline=bench_instant(pipe))) as c:
        r = c.post("/v1/predict", content=body, headers={"Accept": "application/x-silica",
                                                           "Content-Type": f"multipart/form-data; boundary={bench.BOUNDARY}"})
    assert r.status_code == 200 and r.content.startswith(b"SLC1"), r.text[:300]
    from silica_protocol import wire

    head, blobs = wire.unpack(r.content)
    assert set(head["outputs"]) == {"mask", "fused_depth"} and head["outputs"]["fused_depth"]["shape"] == [480, 640]


def _instant():
    spec = importlib.util.spec_from_file_location("instant_bench", ROOT / "bench" / "instant.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_floor_app_reads_the_whole_body_and_answers_with_its_file():
    """The bare HTTP stack's floor: the request's body is read to its end (in several chunks) and every POST
    gets the given answer, so the floor moves the same bytes as the service does."""
    import asyncio

    bench = _bench()
    jpeg, png = bench.frame_bytes()
    body = bench.multipart(jpeg, png)
    answer = b"SLC1" + bytes(range(256)) * 300
    app = _instant().floor_app(answer)
    chunks = [body[:50000], body[50000:100000], body[100000:]]
    events: list = []

    async def receive():
        i = sum(e == "read" for e in events)
        events.append("read")
        return {"type": "http.request", "body": chunks[i], "more_body": i < len(chunks) - 1}

    async def send(msg):
        events.append(msg)

    asyncio.run(app({"type": "http", "method": "POST", "path": "/v1/predict", "headers": []}, receive, send))
    assert events[:3] == ["read"] * 3 and len(events) == 5  # the whole body, then the answer
    start, sent = events[3], events[4]
    assert start["status"] == 200 and (b"content-type", b"application/x-silica") in start["headers"]
    assert (b"content-length", str(len(answer)).encode()) in start["headers"] and sent["body"] == answer
    report = json.loads((ROOT / "bench" / "results" / "ceiling.json").read_text())
    f = report["floor"]
    assert f["floor_cpu_ms_per_frame"] == pytest.approx(
        f["http_stack"]["server_cpu_ms_per_frame"] + sum(f["codecs_cpu_ms"].values()), abs=0.01)
    assert set(f["codecs_cpu_ms"]) == set(bench.CODEC_STAGES)


def bench_instant(pipe):
    inst = _instant().InstantPipeline(pipe)
    first = inst.forward([pipe.prepare(__import__("numpy").zeros((480, 640, 3), "uint8"))])
    again = inst.forward([pipe.prepare(__import__("numpy").zeros((480, 640, 3), "uint8"))] * 2)
    assert inst.calls == 2 and again[0] is first[0] and len(again) == 2  # cached: one real forward per size
    return inst
