"""Conformance figures: the worst max-abs difference between this project's output and each reference
pipeline (diffusers' MarigoldDepthPipeline; Lotus-D's published steps) on tiny random checkpoints of
their layouts, over 4 image sizes (odd ones included) and 3 processing resolutions per case.

    python bench/conformance.py        # runs tests/core/model/test_conformance.py, writes bench/results/conformance.json

The figures are measured by the conformance tests themselves (one source of truth); this prints them
as the table in docs/models.md.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "results" / "conformance.json"


def table(doc: dict) -> str:
    rows = ["| case | maps compared | worst max abs (on [0, 1]) | tolerance |", "|---|---|---|---|"]
    for case, m in sorted(doc.items()):
        rows.append(f"| {case} | {m['maps']} | {m['max_abs']:.2e} | {m['tolerance']:.0e} |")
    return "\n".join(rows)


def main() -> int:
    env = {**os.environ, "SILICA_CONFORMANCE_OUT": str(OUT)}
    rc = subprocess.call([sys.executable, "-m", "pytest", "-q", "tests/core/model/test_conformance.py"], cwd=ROOT, env=env)
    if rc:
        return rc
    print(table(json.loads(OUT.read_text())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
