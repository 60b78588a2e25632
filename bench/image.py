"""The service image from a cold cache: base, build, rebuild and check times, and its size.

    python bench/image.py [--out bench/results/image.json]

Runs what `make image` and `make image-check` run (scripts/build-image.sh, scripts/check_image.py), in
a buildah storage of its own in a temporary folder, so nothing is cached: the Debian base is made by
mmdebstrap, every layer is built, then built again with the layer cache (what a second CI run on the
same machine pays), then the image is checked. The machine's own buildah storage is left alone.
Needs root, buildah and mmdebstrap (`make image-deps`) and the project's venv (for the check).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def timed(cmd: list[str], env: dict, log: Path) -> tuple[float, str]:
    t0 = time.monotonic()
    with open(log, "w") as f:
        r = subprocess.run(cmd, cwd=REPO, env=env, stdout=f, stderr=subprocess.STDOUT)
    out = log.read_text()
    if r.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({r.returncode}); last lines:\n{out[-3000:]}")
    return time.monotonic() - t0, out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "image.json"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="silica-image-bench.") as tmp:
        tmp = Path(tmp)
        conf = tmp / "storage.conf"
        conf.write_text(f'[storage]\ndriver = "overlay"\ngraphroot = "{tmp}/storage"\nrunroot = "{tmp}/run"\n')
        env = {**os.environ, "CONTAINERS_STORAGE_CONF": str(conf), "TMPDIR": str(tmp)}
        try:
            cold_s, cold = timed(["bash", "scripts/build-image.sh"], env, tmp / "cold.log")
            warm_s, warm = timed(["bash", "scripts/build-image.sh"], env, tmp / "warm.log")
            report = tmp / "check.json"
            check_s, _ = timed([sys.executable, "scripts/check_image.py", "--report", str(report)], env, tmp / "check.log")
            check = json.loads(report.read_text())
        finally:
            subprocess.run(["buildah", "rm", "--all"], env=env, capture_output=True)
            subprocess.run(["buildah", "rmi", "--all", "--force"], env=env, capture_output=True)
            subprocess.run(["buildah", "umount", "--all"], env=env, capture_output=True)

    def phases(log: str) -> dict:
        m = re.search(r"built: base (\d+) s, build (\d+) s", log)
        return {"base_s": int(m[1]), "build_s": int(m[2])} if m else {}

    revision = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    result = {
        "what": "make image + make image-check from a cold cache (own buildah storage), then a rebuild with the layer cache",
        "machine": {"cpus": os.cpu_count(), "load_avg_1m_at_end": round(os.getloadavg()[0], 2),
                    "note": "2 cores shared with other engineers' jobs: times are noisy"},
        "revision": revision,
        "date": time.strftime("%Y-%m-%d"),
        "cold": {"total_s": round(cold_s, 1), **phases(cold)},
        "rebuild_cached_s": round(warm_s, 1),
        "check_s": round(check_s, 1),
        "size_bytes": check["size_bytes"],
        "layer_bytes": check["layer_bytes"],
        "ready_s": check["ready_s"],
        "predict_ms": check["predict_ms"],
        "drain_s": check.get("drain_s"),
        "checks_passed": check["passed"],
        "checks_failed": check["failed"],
    }
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 1 if check["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
