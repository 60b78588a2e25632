"""What the service costs on top of the model, measured in one run on this machine.

1. model only: ``SilicaPipeline.forward`` on batches of ``--batch`` prepared 640x480 frames (and the
   whole prepare + forward + finish path), frames per second, in a process of its own;
2. end to end: a real ``silica serve`` process on loopback, driven at saturation by ``--concurrency``
   httpx clients posting the same 640x480 frame + 16-bit depth (outputs mask + fused_depth, binary
   response) for ``--seconds``; frames per second and latency percentiles;
   (``--rounds N``: 1 and 2 alternate N times, and the round with the median ratio is reported: on a
   machine whose speed drifts, one model-only run a minute before the HTTP run says little);
3. response encoding for that frame with mask + fused_depth: JSON (base64) versus the binary
   ``application/x-silica`` container, bytes and encode time (codecs + base64 / packing).

Frame: the TUM RGB-D frame from ../shared/data/rgbd (640x480, real Kinect depth). Writes
bench/results/serve_overhead.json and prints a table.

    python bench/serve_overhead.py [--batch 4] [--concurrency 8] [--seconds 25] [--warm-seconds 30] [--rounds 1]
                                   [--model PATH] [--device D]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("SILICA_SHARED_DATA", REPO.parent / "shared" / "data"))


def load_frame():
    from silica_protocol.wire import codecs

    rgb = codecs.decode_image((DATA / "rgbd" / "tum_color.png").read_bytes())
    depth_m = codecs.decode_depth_png16((DATA / "rgbd" / "tum_depth_x5000.png").read_bytes(), 5000.0)
    jpeg = codecs.encode_jpeg(rgb, quality=90)
    depth_png = codecs.encode_depth_png16(depth_m, 1000.0)  # millimetres
    return rgb, depth_m, jpeg, depth_png


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))]


# ----------------------------------------------------------------------------------------------
# 1. model only


def bench_model(pipe, rgb, batch: int, seconds: float, warm_seconds: float, warm_calls: int = 3) -> dict:
    """frames/s of ``forward`` (and of prepare + forward + finish) from the median call time.

    On CPU the calls of the first ~30 s after loading were several times slower than later ones here,
    so the model is first warmed for ``warm_seconds`` (and at least ``warm_calls`` calls); the median
    keeps a call slowed by another job on shared CPUs from deciding the figure."""
    prepared = [pipe.prepare(rgb) for _ in range(batch)]
    n, t0 = 0, time.perf_counter()
    while n < warm_calls or time.perf_counter() - t0 < warm_seconds:
        pipe.forward(prepared)
        n += 1
    fwd, t0 = [], time.perf_counter()
    while time.perf_counter() - t0 < seconds or len(fwd) < 3:
        t = time.perf_counter()
        pipe.forward(prepared)
        fwd.append(time.perf_counter() - t)
    full, t0 = [], time.perf_counter()
    while time.perf_counter() - t0 < seconds or len(full) < 3:
        t = time.perf_counter()
        preps = [pipe.prepare(rgb) for _ in range(batch)]
        for p, r in zip(preps, pipe.forward(preps)):
            pipe.finish(p, r)
        full.append(time.perf_counter() - t)
    return {"batch": batch, "forward_fps": round(batch / statistics.median(fwd), 3),
            "forward_ms_per_batch_median": round(statistics.median(fwd) * 1e3, 1), "forward_calls": len(fwd),
            "prepare_forward_finish_fps": round(batch / statistics.median(full), 3),
            "padded_size": list(prepared[0].batch_key)}


def model_only(args) -> dict:
    """:func:`bench_model` on the TUM frame with the model of ``args`` (``--model-only`` runs it alone)."""
    from silica_core.model.pipeline import SilicaPipeline

    rgb = load_frame()[0]
    pipe = SilicaPipeline.from_pretrained(args.model, device=args.device)
    return bench_model(pipe, rgb, args.batch, args.model_seconds, args.warm_seconds)


def model_in_subprocess(args) -> dict:
    """:func:`bench_model` in a fresh process of its own, as the server is one (same footing): this
    script again, ``--model-only``, which prints the figures as its last line of JSON."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--model-only", "--batch", str(args.batch),
           "--model-seconds", str(args.model_seconds), "--warm-seconds", str(args.warm_seconds)]
    if args.model is not None:
        cmd += ["--model", str(args.model)]
    if args.device is not None:
        cmd += ["--device", str(args.device)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


# ----------------------------------------------------------------------------------------------
# 2. end to end


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def drive(url: str, jpeg: bytes, depth_png: bytes, concurrency: int, seconds: float,
                warm_seconds: float) -> dict:
    import httpx

    files = {"image": ("f.jpg", jpeg, "image/jpeg"), "depth": ("d.png", depth_png, "image/png")}
    data = {"outputs": "mask,fused_depth"}
    headers = {"Accept": "application/x-silica"}
    lat: list[float] = []
    statuses: dict[int, int] = {}
    server: dict[str, list[float]] = {"queue": [], "compute": [], "encode": [], "batch_size": []}
    from silica_protocol import wire

    async with httpx.AsyncClient(base_url=url, timeout=120, limits=httpx.Limits(max_connections=concurrency)) as c:
        async def warm_worker(until):
            while time.perf_counter() < until:
                await c.post("/v1/predict", files=files, data=data, headers=headers)

        warm_until = time.perf_counter() + warm_seconds  # the same warm-up the model-only loop gets
        await asyncio.gather(*(warm_worker(warm_until) for _ in range(concurrency)))
        stop = time.perf_counter() + seconds

        async def worker():
            while time.perf_counter() < stop:
                t = time.perf_counter()
                r = await c.post("/v1/predict", files=files, data=data, headers=headers)
                statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
                if r.status_code == 200:
                    lat.append(time.perf_counter() - t)
                    head, _ = wire.unpack(r.content)
                    for k in ("queue", "compute", "encode"):
                        server[k].append(head["timings_ms"][k])
                    server["batch_size"].append(head["batch_size"])

        t0 = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(concurrency)))
        wall = time.perf_counter() - t0
    ok = statuses.get(200, 0)
    # model-busy time: each request reports its whole batch's compute, shared by batch_size requests
    busy_ms = sum(c / b for c, b in zip(server["compute"], server["batch_size"]))
    return {
        "model_busy_fraction": round(busy_ms / 1e3 / wall, 3),
        # the same model calls, timed inside the server in the same window: frames per model-busy second
        "model_fps_inside_server": round(ok / (busy_ms / 1e3), 3) if busy_ms else None,
        "concurrency": concurrency, "seconds": round(wall, 2), "requests_ok": ok, "statuses": statuses,
        "fps": round(ok / wall, 3),
        "latency_ms": {"p50": round(pct(lat, 50) * 1e3, 1), "p95": round(pct(lat, 95) * 1e3, 1),
                       "p99": round(pct(lat, 99) * 1e3, 1)},
        "server_ms_median": {k: round(statistics.median(v), 2) for k, v in server.items() if k != "batch_size"},
        "mean_batch_size": round(statistics.mean(server["batch_size"]), 2),
    }


def bench_http(args, jpeg, depth_png) -> dict:
    from silica_client import SilicaClient

    port = free_port()
    env = {**os.environ, "SILICA_MAX_BATCH_SIZE": str(args.batch), "SILICA_ACCESS_LOG": "false",
           "SILICA_LOG_LEVEL": "warning", "SILICA_MAX_QUEUE": str(max(64, 4 * args.concurrency))}
    cmd = [os.path.join(os.path.dirname(sys.executable), "silica"), "serve", "--port", str(port)]
    if args.model:
        cmd += ["--model", args.model]
    if args.device:
        cmd += ["--device", args.device]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        with SilicaClient(url, timeout=1) as c:
            c.wait_ready(300, process=proc)
        return asyncio.run(drive(url, jpeg, depth_png, args.concurrency, args.seconds, args.warm_seconds))
    finally:
        proc.terminate()
        proc.wait(60)


# ----------------------------------------------------------------------------------------------
# 3. JSON versus binary


def bench_encoding(pipe, rgb, depth_m, reps: int) -> dict:
    import orjson

    from silica_protocol import wire
    from silica_protocol.maths.frame import check_sensor_depth, process_frame

    pred = pipe(rgb)[0]
    res = process_frame(pred.disparity, pred.mask, check_sensor_depth(depth_m, rgb.shape[:2]), None)
    arrays = {"mask": pred.mask, "fused_depth": res.fused_depth}
    head = {"request_id": "x" * 32, "model": pipe.config.name, "image": {"height": 480, "width": 640},
            "alignment": res.alignment.to_dict(), "glass_fraction": float(pred.mask.mean()),
            "timings_ms": {"decode": 1.0, "queue": 1.0, "compute": 1.0, "postprocess": 1.0, "encode": 1.0, "total": 1.0}}
    out = {}
    for kind in ("json", "binary"):
        times, container, body = [], [], b""
        for _ in range(reps):
            t0 = time.perf_counter()
            metas, blobs = {}, {}
            for n, a in arrays.items():
                metas[n], blobs[n] = wire.encode_output(n, a)
            t1 = time.perf_counter()
            if kind == "json":
                body = orjson.dumps({**head, "outputs": {n: wire.output_to_json(metas[n], blobs[n]) for n in metas}})
            else:
                body = wire.pack({**head, "outputs": metas}, blobs)
            t2 = time.perf_counter()
            times.append(t2 - t0)
            container.append(t2 - t1)
        out[kind] = {"bytes": len(body), "encode_ms_median": round(statistics.median(times) * 1e3, 3),
                     "encode_ms_p95": round(pct(times, 95) * 1e3, 3),
                     "container_ms_median": round(statistics.median(container) * 1e3, 4)}
    out["codec_blob_bytes"] = {n: len(wire.encode_output(n, a)[1]) for n, a in arrays.items()}
    out["json_over_binary_bytes"] = round(out["json"]["bytes"] / out["binary"]["bytes"], 3)
    out["raw_array_bytes"] = {"mask_bool": int(pred.mask.size), "fused_depth_f32": int(res.fused_depth.nbytes)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--concurrency", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=25.0)
    ap.add_argument("--model-seconds", type=float, default=10.0)
    ap.add_argument("--warm-seconds", type=float, default=30.0, help="unmeasured warm-up of each part")
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=1,
                    help="model-only and HTTP runs, alternating; the round with the median ratio is reported")
    ap.add_argument("--model", default=None)
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "serve_overhead.json"))
    ap.add_argument("--model-only", action="store_true",
                    help="only part 1 (model only, --batch / --model-seconds / --warm-seconds), in this process; "
                         "prints its JSON (what a full run starts in a subprocess of its own)")
    args = ap.parse_args(argv)
    if args.model_only:
        print(json.dumps(model_only(args)))
        return 0

    import torch

    from silica_core.model.pipeline import SilicaPipeline

    load_before = os.getloadavg()
    rgb, depth_m, jpeg, depth_png = load_frame()
    pipe = SilicaPipeline.from_pretrained(args.model, device=args.device)
    info = pipe.info()
    print(f"model {info['name']} on {info['device']} ({info['dtype']}), processing {info['processing_resolution']} px")
    enc = bench_encoding(pipe, rgb, depth_m, args.reps)
    print(f"encoding     : JSON {enc['json']['bytes']} B in {enc['json']['encode_ms_median']} ms "
          f"(base64 + orjson {enc['json']['container_ms_median']} ms), binary {enc['binary']['bytes']} B in "
          f"{enc['binary']['encode_ms_median']} ms (pack {enc['binary']['container_ms_median']} ms); "
          f"JSON is x{enc['json_over_binary_bytes']} the bytes")
    del pipe  # the server process loads its own copy
    rounds = []
    for i in range(args.rounds):  # model-only and HTTP alternate, so a drift of the machine's speed shows
        model = model_in_subprocess(args)
        print(f"model only   : forward {model['forward_fps']:.2f} frames/s, prepare+forward+finish "
              f"{model['prepare_forward_finish_fps']:.2f} frames/s (batch {args.batch})")
        http = bench_http(args, jpeg, depth_png)
        print(f"end to end   : {http['fps']:.2f} frames/s at concurrency {args.concurrency} "
              f"(p50 {http['latency_ms']['p50']} ms, p95 {http['latency_ms']['p95']} ms, mean batch "
              f"{http['mean_batch_size']}), statuses {http['statuses']}")
        r = http["fps"] / model["forward_fps"] if model["forward_fps"] else float("nan")
        print(f"HTTP / model : {r:.1%} of the model-only loop; "
              f"model busy {http['model_busy_fraction']:.1%} of the HTTP run, whose own model calls ran at "
              f"{http['model_fps_inside_server']} frames/s  (round {i + 1} of {args.rounds})", flush=True)
        rounds.append({"model_only": model, "end_to_end_http": http, "http_over_model_forward": round(r, 4)})
    median = sorted(rounds, key=lambda x: x["http_over_model_forward"])[(len(rounds) - 1) // 2]
    model, http, ratio = median["model_only"], median["end_to_end_http"], median["http_over_model_forward"]
    result = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch": torch.__version__,
                    "loadavg_1m_before_after": [round(load_before[0], 2), round(os.getloadavg()[0], 2)],
                    "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None},
        "model": info, "frame": {"source": "rgbd/tum_color.png + tum_depth_x5000.png", "width": 640, "height": 480,
                                 "jpeg_bytes": len(jpeg), "depth_png_bytes": len(depth_png)},
        "model_only": model, "end_to_end_http": http,  # the round with the median ratio
        "http_over_model_forward": round(ratio, 4),
        "rounds": [{"model_forward_fps": x["model_only"]["forward_fps"], "http_fps": x["end_to_end_http"]["fps"],
                    "http_over_model_forward": x["http_over_model_forward"],
                    "model_busy_fraction": x["end_to_end_http"]["model_busy_fraction"],
                    "model_fps_inside_server": x["end_to_end_http"]["model_fps_inside_server"]} for x in rounds],
        "http_over_model_inside_server": http["model_busy_fraction"],
        "note": "on shared CPU cores (see loadavg): timing loops run at different moments drift, so "
                "model_busy_fraction (model time / wall time inside the server during the HTTP run) is the "
                "overhead figure to trust; model_fps_inside_server is the same model calls timed in that run",
        "response_encoding_mask_fused_depth": enc,
        "command": "python bench/serve_overhead.py " + " ".join(argv if argv is not None else sys.argv[1:]),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
