"""Soak (minutes, not in CI): mixed HTTP + WebSocket load through nginx on 2 replicas, with hostile
requests from the reliability corpus mixed in; reports RSS growth per process and error counts.

    python bench/soak.py --minutes 3            # starts 2 replicas + nginx (silica_harness.cluster)

Load: ``--http`` closed-loop SDK clients (binary responses; every ``--hostile-every``-th request of
each client is a corpus case instead, which must get exactly its contract answer), and ``--streams``
WebSocket sessions sending frames at ``--hz`` (latest wins, so ``superseded``/``expired`` are normal
outcomes, ``error`` is not). RSS of each replica and nginx is sampled every 5 s; growth is the rise of its
floor (min over 30 s) from just after the first minute (warm-up: allocator pools, thread stacks) to
the last 30 s, with the end value and the peak beside it.
Writes bench/results/soak.json (or --out).

Hostile phases, straight at replica r0 before the mixed load (``--minutes 0``: the phases only):
``--slow-clients N`` holds N slow clients at once (silent, trickling a head, trickling a body;
silica_harness.rawhttp) and records how long each was held, the replica's file descriptors before, at
their peak and after, and /readyz latency meanwhile; ``--large-frames N`` sends ``--large-rounds`` bursts of
N concurrent ``--large-side`` square PNG uploads (silica_harness.overload.large_frame_mix) and records RSS
after start, at the peak and after each burst, and every answer. ``--replica-env KEY=VALUE`` sets a
setting on every replica (e.g. ``SILICA_MAX_PIXELS_IN_FLIGHT=0`` for the unbounded baseline).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import sys
import threading
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except FileNotFoundError:
        pass
    return float("nan")


def _children(pid: int) -> list[int]:
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except FileNotFoundError:
        return []


def http_worker(url: str, k: int, stop: threading.Event, hostile_every: int, out: dict, lat: list, lock):
    import httpx

    from silica_client import SilicaClient
    from silica_harness.corpus import check_response, http_cases, jpeg, send_case

    cases = [c for c in http_cases() if not c.valid and c.kind != "get" and not c.settings]  # (default settings)
    image = jpeg(240, 320)
    i = 0
    with SilicaClient(url, timeout=30) as c, httpx.Client(base_url=url, timeout=60) as raw:
        while not stop.is_set():
            i += 1
            if hostile_every and i % hostile_every == 0:
                case = cases[(k * 7 + i) % len(cases)]
                problems = check_response(case, send_case(raw, case))
                key = "hostile_ok" if not problems else "hostile_wrong"
                with lock:
                    out[key] += 1
                    if problems:
                        out.setdefault("hostile_wrong_detail", []).append((case.name, problems[:1]))
                continue
            t0 = time.perf_counter()
            try:
                r = c.predict(image, outputs=["mask", "disparity"], frame_id=f"h{k}-{i}")
                ok = r.mask.shape == (240, 320) and r.frame.frame_id == f"h{k}-{i}"
                with lock:
                    out["http_ok" if ok else "http_wrong"] += 1
                    out["http_retried"] += r.attempts > 1
                    lat.append((time.perf_counter() - t0) * 1e3)
            except Exception as exc:
                with lock:
                    out["http_error"] += 1
                    out.setdefault("http_error_detail", Counter())[type(exc).__name__ + ": " + str(exc)[:80]] += 1


async def stream_worker(ws_url: str, k: int, stop: threading.Event, hz: float, out: dict, lock):  # noqa: ARG001
    import orjson
    from websockets.asyncio.client import connect

    from silica_harness.corpus import frame, jpeg
    from silica_protocol import wire

    image = jpeg(240, 320)
    while not stop.is_set():
        try:
            async with connect(ws_url, max_size=2 ** 24, open_timeout=10) as ws:
                await ws.send(orjson.dumps({"outputs": ["mask"], "deadline_ms": 2000}).decode())
                ready = orjson.loads(await ws.recv())
                assert ready["type"] == "ready", ready
                seq = 0

                async def send():
                    nonlocal seq
                    while not stop.is_set():
                        seq += 1
                        await ws.send(frame(image, seq=seq))
                        with lock:
                            out["ws_sent"] += 1
                        await asyncio.sleep(1.0 / hz)
                    await asyncio.sleep(3)  # let the last replies arrive
                    await ws.close()

                sender = asyncio.create_task(send())
                async for msg in ws:
                    if isinstance(msg, bytes):
                        head, _ = wire.unpack(msg)
                        kind = head.get("type")
                    else:
                        kind = orjson.loads(msg).get("type")
                    with lock:
                        out[f"ws_{kind}"] += 1
                await sender
        except Exception as exc:
            with lock:
                out["ws_connection_error"] += 1
                out.setdefault("ws_error_detail", Counter())[type(exc).__name__ + ": " + str(exc)[:80]] += 1
            await asyncio.sleep(1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=3.0)
    ap.add_argument("--http", type=int, default=3, help="closed-loop HTTP clients")
    ap.add_argument("--streams", type=int, default=2, help="WebSocket sessions")
    ap.add_argument("--hz", type=float, default=5.0, help="frames per second per stream")
    ap.add_argument("--hostile-every", type=int, default=10, help="every n-th HTTP request is a corpus case")
    ap.add_argument("--processing-resolution", type=int, default=64)
    ap.add_argument("--slow-clients", type=int, default=0, help="slow clients held at once against r0 (phase)")
    ap.add_argument("--large-frames", type=int, default=0, help="concurrent large PNG uploads to r0 (phase)")
    ap.add_argument("--large-side", type=int, default=6000)
    ap.add_argument("--large-rounds", type=int, default=2)
    ap.add_argument("--large-outputs", default="mask,glass_prob,disparity")
    ap.add_argument("--replica-env", action="append", default=[], metavar="KEY=VALUE",
                    help="a SILICA_* setting for every replica (repeatable)")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "soak.json"))
    args = ap.parse_args(argv)
    from silica_harness.cluster import Cluster
    from silica_harness.corpus import CORPUS_MAX_UPLOAD

    out: dict = Counter()
    lat: list[float] = []
    lock = threading.Lock()
    stop = threading.Event()
    samples: list[dict] = []
    seconds = args.minutes * 60
    extra_env = dict(kv.split("=", 1) for kv in args.replica_env)
    phases: dict = {}
    with Cluster(replicas=2, processing_resolution=args.processing_resolution, max_body=f"{CORPUS_MAX_UPLOAD // 1024}k",
                 env={"SILICA_MAX_UPLOAD_BYTES": str(CORPUS_MAX_UPLOAD), **extra_env}) as c:
        r0 = c.nodes[0]
        phases["replica_rss_after_start_mb"] = round(rss_mb(r0.proc.pid), 1)
        if args.slow_clients:
            from silica_harness.rawhttp import slow_client_run

            run = slow_client_run(r0.url, r0.port, r0.proc.pid, args.slow_clients, limit_s=120)
            run["results"] = [vars(r) for r in run.pop("results")][:20]  # a sample; the figures are above
            phases["slow_clients"] = run
            print("slow clients:", json.dumps({k: v for k, v in run.items() if k != "results"}), flush=True)
        if args.large_frames:
            from silica_harness.overload import large_frame_mix

            bursts = []
            for _ in range(args.large_rounds):
                res = large_frame_mix(r0.url, r0.proc.pid, n=args.large_frames, side=args.large_side,
                                      outputs=args.large_outputs)
                res["samples"] = res["samples"][::10]  # every 0.5 s
                bursts.append(res)
                print("large frames:", json.dumps({k: v for k, v in res.items() if k not in ("samples", "results")}),
                      flush=True)
            phases["large_frames"] = {"bursts": bursts, "peak_mb": max(b["peak_mb"] for b in bursts),
                                      "after_mb": bursts[-1]["after_mb"]}
        procs = {n.name: n.proc.pid for n in c.nodes}
        procs["nginx-master"] = c.nginx.pid
        for i, child in enumerate(_children(c.nginx.pid)):
            procs[f"nginx-worker{i}"] = child
        threads = [threading.Thread(target=http_worker, args=(c.url, k, stop, args.hostile_every, out, lat, lock),
                                    daemon=True) for k in range(args.http)]

        def run_streams():
            async def all_streams():
                await asyncio.gather(*(stream_worker(c.ws_url, k, stop, args.hz, out, lock)
                                       for k in range(args.streams)))
            asyncio.run(all_streams())

        threads.append(threading.Thread(target=run_streams, daemon=True))
        t0 = time.monotonic()
        for t in threads:
            t.start()
        while time.monotonic() - t0 < seconds:
            samples.append({"t": round(time.monotonic() - t0, 1), **{k: round(rss_mb(p), 1) for k, p in procs.items()}})
            time.sleep(5)
        stop.set()
        for t in threads:
            t.join(60)
        samples.append({"t": round(time.monotonic() - t0, 1), **{k: round(rss_mb(p), 1) for k, p in procs.items()}})
        wall = time.monotonic() - t0
        entries = c.access_entries()
        five_xx = [e for e in entries if e["status"] >= 500]
        per_replica = Counter(e["upstream"] for e in entries if e["status"] == 200)
    # growth of the floor (min over a 30 s window) from just after warm-up to the end: a leak raises
    # the floor; a refused bomb's transient buffer (one sample) does not
    t_warm = min(60.0, seconds / 3)
    early = [s for s in samples if t_warm <= s["t"] < t_warm + 30] or samples[:1]
    late = [s for s in samples if s["t"] >= samples[-1]["t"] - 30] or samples[-1:]
    growth = {k: {"after_warmup_floor_mb": min(s[k] for s in early), "end_floor_mb": min(s[k] for s in late),
                  "growth_mb": round(min(s[k] for s in late) - min(s[k] for s in early), 1),
                  "end_mb": samples[-1][k], "peak_mb": max(s[k] for s in samples)}
              for k in procs}
    lat.sort()
    res = {
        "command": " ".join(["python", "bench/soak.py"] + (argv or sys.argv[1:])),
        "machine": platform.machine(), "cpus": os.cpu_count(), "wall_s": round(wall, 1),
        "load": {"http_clients": args.http, "streams": args.streams, "hz": args.hz, "hostile_every": args.hostile_every,
                 "processing_resolution": args.processing_resolution, "replicas": 2, "via": "nginx"},
        "counts": {k: v for k, v in out.items() if not k.endswith("_detail")},
        "details": {k: (dict(v) if isinstance(v, Counter) else v) for k, v in out.items() if k.endswith("_detail")},
        "http_latency_ms": {"p50": round(lat[len(lat) // 2], 1) if lat else None,
                            "p99": round(lat[int(len(lat) * 0.99)], 1) if lat else None},
        "nginx_5xx": len(five_xx), "nginx_5xx_sample": five_xx[:5], "served_200_per_replica": dict(per_replica),
        "rss": growth, "rss_samples": samples, "replica_env": extra_env, "phases": phases,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2, default=str))
    print(json.dumps({k: v for k, v in res.items() if k != "rss_samples"}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
