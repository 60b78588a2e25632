"""Run the reliability suite once and record its figures: ``python tests/reliability/report.py``.

Runs ``pytest tests/reliability -s`` in a subprocess, keeps the figure lines the tests print (SIGTERM /
SIGKILL outcomes, overload and memory figures, schemathesis counts), the pass/fail counts and the
wall time, and writes them to bench/results/reliability.json.
"""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
FIGURE = re.compile(r"^(SIGTERM|SIGKILL|overload|RSS growth|schemathesis|broken|slow clients|large frames|raw corpus)")


def main() -> int:
    cmd = [sys.executable, "-m", "pytest", "tests/reliability", "-q", "-s", "-p", "no:cacheprovider"]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)
    wall = time.monotonic() - t0
    lines = proc.stdout.splitlines()
    figures = [ln.strip() for ln in lines if FIGURE.match(ln.strip())]
    summary = next((ln for ln in reversed(lines) if re.search(r"\d+ (passed|failed)", ln)), "")
    from silica_harness.corpus import http_cases, raw_cases, ws_cases

    cases = http_cases()
    res = {
        "command": "python tests/reliability/report.py  (= pytest tests/reliability -q -s)",
        "machine": platform.machine(), "cpus": os.cpu_count(), "wall_s": round(wall, 1),
        "exit_code": proc.returncode, "summary": summary.strip("= "),
        "corpus": {"http_cases": len(cases), "http_hostile": sum(not c.valid for c in cases),
                   "http_valid_unusual": sum(c.valid for c in cases), "ws_cases": len(ws_cases()),
                   "raw_socket_cases": len(raw_cases()),
                   "valid_unusual": [c.name for c in cases if c.valid]},
        "figures": figures,
    }
    out = REPO / "bench" / "results" / "reliability.json"
    out.write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
