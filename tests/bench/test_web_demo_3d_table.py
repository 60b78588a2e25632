"""docs/service.md shows the 3D-view drawing figures bench/web_demo_3d.py measured, as measured."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _bench():
    spec = importlib.util.spec_from_file_location("web_demo_3d_bench", ROOT / "bench" / "web_demo_3d.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_3d_view_table_in_the_docs_is_the_recorded_measurement():
    report = json.loads((ROOT / "bench" / "results" / "web_demo_3d.json").read_text())
    rows = report["settings"]
    default = rows["310,000 (the default)"][0]
    assert default["stride"] == 2 and default["canvas"][0] > 1000  # the page's default at 1280x720, a wide view
    assert all(r["moving"]["median_ms"] < r["at_rest"]["median_ms"] for rs in rows.values() for r in rs)
    assert _bench().table(report) in (ROOT / "docs" / "service.md").read_text()
