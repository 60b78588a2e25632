"""The CPU model before and after a scheduler change: the same ``silica serve`` (the embedded model on the CPU,
this machine's defaults) from two trees, alternating, in one run.

Each round starts the baseline tree's server, then this tree's (``PYTHONPATH`` = the tree's own code, the same
venv), and measures with ``bench/serve_overhead.py``'s client: HTTP closed loop at saturation (``--concurrency``
clients posting the TUM 640x480 frame + 16-bit depth, mask + fused_depth, binary answers) and lone frames (one
request at a time, ``--lone`` of them). Reported per tree: the round medians of frames/s, the model's busy
fraction, the mean batch, p50 / p99 at saturation and the lone frames' p50; and the ratios this tree / the
baseline (frames/s: >= 1 is "unchanged or better" within this machine's noise, which the rounds show).

    python bench/cpu_model_ab.py [--baseline main] [--rounds 3] [--seconds 12] [--out bench/results/cpu_model_ab.json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import ceiling  # bench/ceiling.py: baseline_tree, tree_path
import serve_overhead  # bench/serve_overhead.py: the client, the frame

REPO = Path(__file__).resolve().parents[1]


def lone(url: str, jpeg: bytes, depth_png: bytes, count: int) -> list[float]:
    """``count`` requests one at a time (a short pause between): each one's latency in ms."""
    import httpx

    files = {"image": ("f.jpg", jpeg, "image/jpeg"), "depth": ("d.png", depth_png, "image/png")}
    out = []
    with httpx.Client(base_url=url, timeout=120) as c:
        for _ in range(count):
            t = time.perf_counter()
            r = c.post("/v1/predict", files=files, data={"outputs": "mask,fused_depth"},
                       headers={"Accept": "application/x-silica"})
            if r.status_code == 200:
                out.append((time.perf_counter() - t) * 1e3)
            time.sleep(0.2)
    return out


def measure(tree: Path, args, jpeg: bytes, depth_png: bytes) -> dict:
    from silica_client import SilicaClient

    port = serve_overhead.free_port()
    env = {**os.environ, "PYTHONPATH": ceiling.tree_path(tree), "SILICA_MAX_BATCH_SIZE": str(args.batch),
           "SILICA_ACCESS_LOG": "false", "SILICA_LOG_LEVEL": "warning", "SILICA_MAX_QUEUE": "64"}
    cmd = [os.path.join(os.path.dirname(sys.executable), "silica"), "serve", "--port", str(port)]
    proc = subprocess.Popen(cmd, env=env, cwd=tree, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        with SilicaClient(url, timeout=1) as c:
            c.wait_ready(300, process=proc)
        sat = asyncio.run(serve_overhead.drive(url, jpeg, depth_png, args.concurrency, args.seconds,
                                               args.warm_seconds))
        alone = lone(url, jpeg, depth_png, args.lone)
    finally:
        proc.terminate()
        proc.wait(60)
    return {"fps": sat["fps"], "model_busy_fraction": sat["model_busy_fraction"],
            "mean_batch": sat["mean_batch_size"], "p50_ms": sat["latency_ms"]["p50"],
            "p99_ms": sat["latency_ms"]["p99"], "statuses": sat["statuses"],
            "lone_p50_ms": round(statistics.median(alone), 1) if alone else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", default="main")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--concurrency", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--warm-seconds", type=float, default=6.0)
    ap.add_argument("--lone", type=int, default=8)
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "cpu_model_ab.json"))
    args = ap.parse_args(argv)
    base_rev = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", args.baseline], check=True,
                              capture_output=True, text=True).stdout.strip()
    head_rev = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], check=True,
                              capture_output=True, text=True).stdout.strip()
    _, _, jpeg, depth_png = serve_overhead.load_frame()
    la0 = [round(v, 2) for v in os.getloadavg()]
    rounds: dict[str, list[dict]] = {"baseline": [], "this": []}
    with tempfile.TemporaryDirectory() as tmp:
        base = ceiling.baseline_tree(args.baseline, Path(tmp))
        try:
            for i in range(args.rounds):
                for name, tree in (("baseline", base), ("this", REPO)):
                    r = measure(tree, args, jpeg, depth_png)
                    rounds[name].append(r)
                    print(f"round {i + 1} {name:8}: {r}", flush=True)
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)], capture_output=True)
    med = {name: {k: statistics.median(x[k] for x in rs) for k in ("fps", "model_busy_fraction", "mean_batch",
                                                                    "p50_ms", "p99_ms", "lone_p50_ms")}
           for name, rs in rounds.items()}
    ratios = {"fps_this_over_baseline": round(med["this"]["fps"] / med["baseline"]["fps"], 3),
              "per_round_fps_ratio": [round(t["fps"] / b["fps"], 3) for b, t in zip(rounds["baseline"], rounds["this"])],
              "p50_this_over_baseline": round(med["this"]["p50_ms"] / med["baseline"]["p50_ms"], 3),
              "lone_p50_this_over_baseline": round(med["this"]["lone_p50_ms"] / med["baseline"]["lone_p50_ms"], 3)}
    report = {"what": "the embedded model on the CPU, silica serve with this machine's defaults, baseline and this "
                      "tree alternating", "baseline": f"{args.baseline} ({base_rev})", "this": head_rev,
              "machine": {"cpus": os.cpu_count(), "load_average_at_start": la0,
                          "load_average_at_end": [round(v, 2) for v in os.getloadavg()]},
              "settings": {"max_batch_size": args.batch, "concurrency": args.concurrency, "seconds": args.seconds,
                           "warm_seconds": args.warm_seconds, "lone": args.lone, "outputs": "mask,fused_depth"},
              "rounds": rounds, "median": med, "ratios": ratios}
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps({"median": med, "ratios": ratios}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
