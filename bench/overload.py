"""Overload: offer several times the saturation rate and check the service sheds load correctly.

1. measure saturation: closed loop, ``--concurrency`` clients for ``--probe-s`` seconds -> X req/s;
2. offer ``--factor`` x X req/s open-loop (fixed arrival schedule) for ``--seconds``, every request
   with ``timeout_ms = --deadline-ms``, sampling the server's RSS (``/proc/<pid>/status``).

Pass criteria (what ``tests/reliability/test_overload.py`` asserts on a short run): excess requests
are refused at once with 503 + Retry-After (``queue_full``), every accepted request is answered 200
within its deadline, nothing else comes back, and RSS stays flat between the first and second half.

    python bench/overload.py                         # starts its own replica (scripts/cluster.py)
    python bench/overload.py --url http://127.0.0.1:8000 --pid 1234   # an existing server
Writes bench/results/overload.json (or --out).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Optional

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
sys.path.insert(0, str(REPO))


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def pct(values: list[float], q: float) -> Optional[float]:
    if not values:
        return None
    v = sorted(values)
    return round(v[min(len(v) - 1, int(q / 100.0 * len(v)))], 2)


async def _post(http: httpx.AsyncClient, image: bytes, deadline_ms: int):
    t0 = time.perf_counter()
    try:
        r = await http.post("/v1/predict", files={"image": ("a.jpg", image, "image/jpeg")},
                            data={"timeout_ms": str(deadline_ms), "outputs": "mask"})
        dt = (time.perf_counter() - t0) * 1e3
        code = None
        if r.status_code != 200:
            try:
                code = r.json()["error"]["code"]
            except Exception:
                code = "not_json"
        return r.status_code, dt, code, r.headers.get("retry-after")
    except httpx.HTTPError as exc:
        return -1, (time.perf_counter() - t0) * 1e3, type(exc).__name__, None


async def saturation(url: str, image: bytes, concurrency: int, seconds: float, deadline_ms: int) -> float:
    """Closed loop: completed 200s per second with ``concurrency`` clients."""
    done = 0
    end = time.perf_counter() + seconds
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=httpx.Limits(max_connections=concurrency)) as http:
        async def loop():
            nonlocal done
            while time.perf_counter() < end:
                status, *_ = await _post(http, image, deadline_ms)
                done += status == 200
        t0 = time.perf_counter()
        await asyncio.gather(*(loop() for _ in range(concurrency)))
        return done / (time.perf_counter() - t0)


async def offer(url: str, image: bytes, rate: float, seconds: float, deadline_ms: int, pid: Optional[int]) -> dict:
    """Open loop at ``rate`` req/s for ``seconds``; returns every outcome and RSS samples."""
    out: list[tuple] = []
    rss: list[tuple[float, float]] = []
    n = int(rate * seconds)
    async with httpx.AsyncClient(base_url=url, timeout=deadline_ms / 1000 + 30,
                                 limits=httpx.Limits(max_connections=1000, max_keepalive_connections=200)) as http:
        t0 = time.perf_counter()

        async def at(i: int):
            await asyncio.sleep(max(0.0, t0 + i / rate - time.perf_counter()))
            out.append((time.perf_counter() - t0, *await _post(http, image, deadline_ms)))

        async def sample():
            while time.perf_counter() - t0 < seconds + 1:
                if pid:
                    rss.append((round(time.perf_counter() - t0, 2), round(rss_mb(pid), 1)))
                await asyncio.sleep(0.25)

        sampler = asyncio.create_task(sample())
        await asyncio.gather(*(at(i) for i in range(n)))
        await sampler
        wall = time.perf_counter() - t0
    ok = [o for o in out if o[1] == 200]
    rejected = [o for o in out if o[1] == 503]
    other = [o for o in out if o[1] not in (200, 503)]
    half = seconds / 2
    rss_first = [m for t, m in rss if t < half]
    rss_second = [m for t, m in rss if t >= half]
    return {
        "offered_rate": round(rate, 2), "seconds": seconds, "wall_s": round(wall, 2), "requests": len(out),
        "ok": len(ok), "rejected_503": len(rejected), "other": len(other),
        "other_detail": sorted({(o[1], o[3]) for o in other}),
        "rejected_codes": sorted({o[3] for o in rejected}),
        "rejected_without_retry_after": sum(1 for o in rejected if not o[4]),
        "ok_latency_ms": {"p50": pct([o[2] for o in ok], 50), "p99": pct([o[2] for o in ok], 99),
                          "max": round(max((o[2] for o in ok), default=0), 2)},
        "reject_latency_ms": {"p50": pct([o[2] for o in rejected], 50), "p99": pct([o[2] for o in rejected], 99),
                              "max": round(max((o[2] for o in rejected), default=0), 2)},
        "ok_over_deadline": sum(1 for o in ok if o[2] > deadline_ms),
        "goodput_rps": round(len(ok) / wall, 2),
        "rss_mb": {"first_half_max": max(rss_first, default=None), "second_half_max": max(rss_second, default=None),
                   "start": rss[0][1] if rss else None, "end": rss[-1][1] if rss else None},
        "rss_samples": rss,
    }


def run(url: str, pid: Optional[int], *, factor: float, seconds: float, deadline_ms: int, concurrency: int,
        probe_s: float, image: bytes) -> dict:
    sat = asyncio.run(saturation(url, image, concurrency, probe_s, deadline_ms))
    res = asyncio.run(offer(url, image, max(1.0, sat * factor), seconds, deadline_ms, pid))
    res["saturation_rps"] = round(sat, 2)
    res["factor"] = factor
    res["deadline_ms"] = deadline_ms
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", default=None, help="an existing server (default: start one replica)")
    ap.add_argument("--pid", type=int, default=None, help="its pid, for RSS")
    ap.add_argument("--factor", type=float, default=4.0)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--deadline-ms", type=int, default=5000)
    ap.add_argument("--concurrency", type=int, default=4)
    ap.add_argument("--probe-s", type=float, default=4.0)
    ap.add_argument("--max-queue", type=int, default=8)
    ap.add_argument("--processing-resolution", type=int, default=128)
    ap.add_argument("--nginx", type=int, default=0, metavar="N",
                    help="start N replicas behind nginx (scripts/cluster.py) and offer the load to nginx")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "overload.json"))
    args = ap.parse_args(argv)
    from tests.reliability.corpus import jpeg

    image = jpeg(240, 320)
    meta = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "image": "240x320 JPEG", "command": " ".join(["python", "bench/overload.py"] + (argv or sys.argv[1:]))}
    if args.url:
        res = run(args.url, args.pid, factor=args.factor, seconds=args.seconds, deadline_ms=args.deadline_ms,
                  concurrency=args.concurrency, probe_s=args.probe_s, image=image)
    else:
        from cluster import Cluster

        env = {"SILICA_MAX_QUEUE": str(args.max_queue), "SILICA_MAX_BATCH_SIZE": "4"}
        replicas = max(1, args.nginx)
        with Cluster(replicas=replicas, with_nginx=bool(args.nginx), processing_resolution=args.processing_resolution,
                     env=env) as c:
            node = c.nodes[0]
            url = c.url if args.nginx else node.url
            res = run(url, node.proc.pid, factor=args.factor, seconds=args.seconds,
                      deadline_ms=args.deadline_ms, concurrency=args.concurrency * replicas, probe_s=args.probe_s,
                      image=image)
            meta["server"] = {"max_queue": args.max_queue, "max_batch_size": 4,
                              "processing_resolution": args.processing_resolution, "replicas": replicas,
                              "via": "nginx" if args.nginx else "direct", "rss_of": node.name}
    res = {**meta, **res}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2))
    print(json.dumps({k: v for k, v in res.items() if k != "rss_samples"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
