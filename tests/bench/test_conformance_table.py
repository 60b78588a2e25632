"""docs/models.md shows the conformance figures that bench/conformance.py measured, as measured."""

from __future__ import annotations

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_the_docs_table_is_the_recorded_measurement():
    import importlib.util

    spec = importlib.util.spec_from_file_location("conformance_bench", ROOT / "bench" / "conformance.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    doc = json.loads((ROOT / "bench" / "results" / "conformance.json").read_text())
    assert doc and all(m["max_abs"] <= m["tolerance"] for m in doc.values())
    assert bench.table(doc) in (ROOT / "docs" / "models.md").read_text()
