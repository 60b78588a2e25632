"""A robot stream offering 30 frames/s to a service that computes about 5/s: how old are the results
it gets (capture stamp -> reply received), with latest-frame-wins versus a plain FIFO queue?

1. **app, latest wins**: the real service (``silica serve``, the embedded tiny model with its
   processing resolution calibrated so one frame takes ~200 ms here) and the SDK stream client over
   WebSocket on loopback; 640x480 JPEG + 16-bit depth PNG per frame.
2. **app, FIFO**: the service has no FIFO switch (a stream is always latest-wins), so the FIFO
   baseline is a plain queue in this process: the robot's loop appends every frame, one consumer posts
   them in order to the same service's ``/v1/predict`` and waits for each reply (same model, same
   compute).
3. **in-process FIFO** and 4. **in-process latest wins**: a plain ``queue.Queue`` consumer (unbounded,
   or one slot) doing the service's per-frame work (decode JPEG + depth, prepare, forward, finish,
   align/fuse, encode) on the same model in this process, no network: the policy without the service.

Ages are counted for results received during the ``--duration`` window.

    nice -n 10 python bench/stream_age.py --duration 15 --out bench/results/stream_age.json
"""

from __future__ import annotations

import argparse
import asyncio
import os
import queue
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import orjson

from silica_client import SilicaClient
from silica_client.stream import AsyncStream
from silica_protocol import wire
from silica_protocol.maths.frame import process_frame
from silica_protocol.wire import codecs

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"


def stats(ages: list[float]) -> dict:
    if not ages:
        return {"n": 0}
    a = np.asarray(ages) * 1000.0
    return {"n": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p90_ms": float(np.percentile(a, 90)),
            "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max()), "mean_ms": float(a.mean())}


class Work:
    """The service's per-frame work, in-process, at ``processing_resolution`` (None = the checkpoint's)."""

    def __init__(self, pipe, processing_resolution=None):
        self.pipe = pipe
        self.processing_resolution = processing_resolution

    def __call__(self, jpeg: bytes, depth_png: bytes) -> bytes:
        rgb = codecs.decode_image(jpeg)
        depth = codecs.decode_depth_png16(depth_png, 1000.0)
        prep = self.pipe.prepare(rgb, processing_resolution=self.processing_resolution)
        raw = self.pipe.forward([prep])[0]
        pred = self.pipe.finish(prep, raw)
        res = process_frame(pred.disparity, pred.mask, depth, None, want_points=False)
        blobs = {"mask": wire.encode_output("mask", pred.mask)[1],
                 "fused_depth": wire.encode_output("fused_depth", res.fused_depth)[1]}
        return wire.pack({"type": "result"}, blobs)


def calibrate(pipe, jpeg: bytes, depth: bytes, target_s: float) -> tuple[int, dict]:
    times = {}
    for res in (64, 128, 192, 256, 320):
        work = Work(pipe, res)
        work(jpeg, depth)
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            work(jpeg, depth)
            ts.append(time.perf_counter() - t0)
        times[res] = statistics.median(ts)
        if times[res] > 4 * target_s and len(times) >= 2:
            break
    best = min(times, key=lambda r: abs(times[r] - target_s))
    return best, {str(k): round(v * 1000, 1) for k, v in times.items()}


def in_process(pipe, jpeg, depth, *, fps: float, duration: float, latest_wins: bool,
               processing_resolution=None) -> dict:
    work = Work(pipe, processing_resolution)
    q: queue.Queue = queue.Queue(maxsize=1 if latest_wins else 0)
    ages, computes, superseded = [], [], 0
    t0 = time.time()
    end = t0 + duration
    stop = threading.Event()

    def producer():
        nonlocal superseded
        k = 0
        while True:
            t = t0 + k / fps
            if t >= end:
                break
            time.sleep(max(0.0, t - time.time()))
            stamp = time.time()
            if latest_wins:
                try:
                    q.get_nowait()
                    superseded += 1
                except queue.Empty:
                    pass
            q.put((stamp, jpeg, depth))
            k += 1
        stop.set()

    th = threading.Thread(target=producer, daemon=True)
    th.start()
    while time.time() < end:
        try:
            stamp, j, d = q.get(timeout=0.05)
        except queue.Empty:
            continue
        c0 = time.perf_counter()
        work(j, d)
        computes.append(time.perf_counter() - c0)
        now = time.time()
        if now <= end:
            ages.append(now - stamp)
    th.join()
    backlog = q.qsize()
    return {"policy": "latest_wins" if latest_wins else "fifo", "where": "in-process", "offered": int(fps * duration),
            "results": len(ages), "superseded": superseded, "backlog_at_end": backlog,
            "results_per_s": len(ages) / duration, "compute_ms_median": 1000 * statistics.median(computes),
            "age": stats(ages)}


async def app_stream(url: str, jpeg: bytes, depth: bytes, *, fps: float, duration: float) -> dict:
    events = []
    s = AsyncStream(url, outputs=["mask", "fused_depth"], deadline_ms=10_000, depth_scale=1000,
                    on_event=events.append)
    await s.start()
    t0 = time.time()
    end = t0 + duration
    k = 0
    while True:
        t = t0 + k / fps
        if t >= end:
            break
        await asyncio.sleep(max(0.0, t - time.time()))
        s.send(jpeg, depth)  # never blocks: JPEG + PNG bytes as a camera driver hands them over
        k += 1
    await asyncio.sleep(max(0.0, end - time.time()))
    in_window = [e for e in events if e.received_at <= end]
    await s.close()
    res = [e for e in in_window if e.kind == "result"]
    kinds = {}
    for e in in_window:
        kinds[e.kind] = kinds.get(e.kind, 0) + 1
    return {"policy": "latest_wins", "where": "app over WebSocket", "offered": k, "results": len(res),
            "events_in_window": kinds, "results_per_s": len(res) / duration,
            "compute_ms_median": statistics.median(e.result.timings.compute for e in res) if res else None,
            "queue_ms_median": statistics.median(e.result.timings.queue for e in res) if res else None,
            "age": stats([e.age for e in res])}


async def app_fifo(url: str, jpeg: bytes, depth: bytes, *, fps: float, duration: float) -> dict:
    """The same service and model, frames consumed from a plain FIFO queue: the robot's loop appends
    every frame; one consumer posts them in order to ``/v1/predict`` and waits for each reply."""
    from silica_client import AsyncSilicaClient

    q: asyncio.Queue = asyncio.Queue()
    ages, computes = [], []
    t0 = time.time()
    end = t0 + duration

    async def robot():
        k = 0
        while True:
            t = t0 + k / fps
            if t >= end:
                return k
            await asyncio.sleep(max(0.0, t - time.time()))
            q.put_nowait(time.time())
            k += 1

    async with AsyncSilicaClient(url, retry=0, timeout=None) as c:
        async def consumer():
            while True:
                stamp = await q.get()
                r = await c.predict(jpeg, depth=depth, depth_scale=1000, outputs=["mask", "fused_depth"],
                                    stamp=stamp)
                now = time.time()
                if now > end:
                    return
                ages.append(now - stamp)
                computes.append(r.timings.compute)

        prod = asyncio.create_task(robot())
        cons = asyncio.create_task(consumer())
        offered = await prod
        await asyncio.sleep(max(0.0, end - time.time()))
        try:
            await asyncio.wait_for(cons, timeout=30)
        except asyncio.TimeoutError:
            cons.cancel()
    return {"policy": "fifo", "where": "app over HTTP, one consumer", "offered": offered, "results": len(ages),
            "backlog_at_end": q.qsize(), "results_per_s": len(ages) / duration,
            "compute_ms_median": statistics.median(computes) if computes else None, "age": stats(ages)}


def free_port() -> int:
    import socket

    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        return sk.getsockname()[1]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument("--target-ms", type=float, default=200.0, help="per-frame compute to calibrate to")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "stream_age.json")
    a = ap.parse_args()

    from PIL import Image

    from silica_core.model.pipeline import SilicaPipeline

    rgb = np.asarray(Image.open(DATA / "rgbd" / "tum_color.png").convert("RGB"))
    jpeg = codecs.encode_jpeg(rgb, quality=90)
    depth_m = codecs.decode_depth_png16((DATA / "rgbd" / "tum_depth_x5000.png").read_bytes(), 5000)
    depth = codecs.encode_depth_png16(depth_m, 1000.0)  # what a robot sends: 16UC1 millimetres

    pipe = SilicaPipeline.from_pretrained(device="cpu")
    res, cal = calibrate(pipe, jpeg, depth, a.target_ms / 1000.0)
    print(f"calibration (ms per frame by processing resolution): {cal} -> {res}", flush=True)

    tmp = Path(tempfile.mkdtemp(prefix="silica_age_"))  # the server's log

    # the embedded default model (the one calibrated above), processing at the calibrated resolution
    server_env = {k: v for k, v in os.environ.items() if k != "SILICA_MODEL"}
    server_env.update(SILICA_ACCESS_LOG="false", SILICA_LOG_LEVEL="warning")
    runs = []
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    log = open(tmp / "serve.log", "wb")
    proc = subprocess.Popen([str(Path(sys.executable).parent / "silica"), "serve", "--host", "127.0.0.1", "--port",
                             str(port), "--processing-resolution", str(res)], cwd=REPO, stdout=log,
                            stderr=subprocess.STDOUT, env=server_env, start_new_session=True)
    try:
        with SilicaClient(url, timeout=2) as c:
            c.wait_ready(120, 0.3, process=proc)
        runs.append(asyncio.run(app_stream(url, jpeg, depth, fps=a.fps, duration=a.duration)))
        print(runs[-1], flush=True)
        runs.append(asyncio.run(app_fifo(url, jpeg, depth, fps=a.fps, duration=a.duration)))
        print(runs[-1], flush=True)
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)
    for lw in (False, True):
        runs.append(in_process(pipe, jpeg, depth, fps=a.fps, duration=a.duration, latest_wins=lw,
                               processing_resolution=res))
        print(runs[-1], flush=True)
    doc = {"fps_offered": a.fps, "duration_s": a.duration, "processing_resolution": res,
           "calibration_ms": cal, "frame": "rgbd/tum_color.png as JPEG q90 + depth as 16-bit mm PNG, 640x480",
           "load_average": os.getloadavg(), "runs": runs}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_bytes(orjson.dumps(doc, option=orjson.OPT_INDENT_2))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
