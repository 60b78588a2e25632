"""Overload: offer several times the saturation rate and check the service sheds load correctly.

1. measure saturation: closed loop, ``--concurrency`` clients for ``--probe-s`` seconds -> X req/s;
2. offer ``--factor`` x X req/s open-loop (fixed arrival schedule) for ``--seconds``, every request
   with ``timeout_ms = --deadline-ms``, sampling the server's RSS (``/proc/<pid>/status``).

Pass criteria (what ``tests/reliability/test_overload.py`` asserts on a short run): excess requests
are refused at once with 503 + Retry-After (``queue_full``), every accepted request is answered 200
within its deadline, nothing else comes back, and RSS stays flat between the first and second half.

    python bench/overload.py                         # starts its own replica (silica_harness.cluster)
    python bench/overload.py --url http://127.0.0.1:8000 --pid 1234   # an existing server
Writes bench/results/overload.json (or --out).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

from silica_harness.overload import run

REPO = Path(__file__).resolve().parents[1]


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
                    help="start N replicas behind nginx (silica_harness.cluster) and offer the load to nginx")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "overload.json"))
    args = ap.parse_args(argv)
    from silica_harness.corpus import jpeg

    image = jpeg(240, 320)
    meta = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "image": "240x320 JPEG", "command": " ".join(["python", "bench/overload.py"] + (argv or sys.argv[1:]))}
    if args.url:
        res = run(args.url, args.pid, factor=args.factor, seconds=args.seconds, deadline_ms=args.deadline_ms,
                  concurrency=args.concurrency, probe_s=args.probe_s, image=image)
    else:
        from silica_harness.cluster import Cluster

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
