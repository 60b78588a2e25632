"""docs/benchmarks.md shows the codec figures that bench/codecs.py measured, as measured, and the lossless
encodings measured lossless."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_the_codec_table_in_the_docs_is_the_recorded_measurement():
    spec = importlib.util.spec_from_file_location("codecs_bench", ROOT / "bench" / "codecs.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    doc = json.loads((ROOT / "bench" / "results" / "codecs.json").read_text())
    rows = doc["rows"]
    assert {r["encoding"] for r in rows} == set(bench.DEPTH_FORMATS) | set(bench.MAP_FORMATS)
    for r in rows:  # millimetre encodings of millimetre depth, and 16-bit maps, lose nothing beyond their step
        if r["kind"] == "depth" and r["encoding"] in ("png16", "u16.zst", "jxl16") and r["what"].startswith("Clear"):
            assert r["max_abs_error"] == 0, r
        if r["kind"] == "map" and r["encoding"] in ("u16.zst", "jxl16"):
            assert r["max_abs_error"] <= 1 / 65535, r  # half a step, as rounded in the JSON
    assert bench.table(doc) in (ROOT / "docs" / "benchmarks.md").read_text()
