"""Batched GPU scheduling on a simulated device: does the service keep an H100-shaped step busy from two cores?

The real app (``bench/simdevice.py``: the real ``prepare`` / ``finish``, codecs and HTTP / WebSocket stack
around a ``forward`` whose cost follows a batch-latency curve ``t(b)`` and which sleeps, GIL free, while the
"device" runs), driven on loopback with real RGB-D frames and the default outputs (``mask``, ``disparity``,
``fused_depth``; no intrinsics, so no ``points``), ``Accept: application/x-silica``:

- 480x640: the TUM frame of ../shared/data (JPEG q90 of its PNG, 16-bit PNG depth in millimetres);
- 720x1280: the ClearGrasp frame 130 as it is (its 1280x720 JPEG and 16-bit PNG sensor depth, mm).

For each curve (the FLOP floor, the NOTES' prediction; ``--curve fitted=PATH`` adds a bench/gpu.py JSON) and
each scheduler policy, in one run, side by side:

- ``today``: the scheduler of ``--baseline`` (a ``git worktree`` of that commit, default a8725c6, the tree this
  work started from) with its defaults (max_batch_size 4, max_batch_delay_ms 5, max_queue 64);
- ``derived``: this tree, with the batch size and delay ``bench/gpu.py``'s rule (``recommend_scheduler``) derives
  from the curve, and this tree's scheduler defaults (docs/gpu.md);

it measures: a lone frame at a time (the wait before its step), HTTP closed loop (saturation), HTTP open loop
(Poisson) at fractions of the curve's capacity up to past it, and evenly spaced at 70 % (a camera's frames),
the stream (closed loop: one frame in flight per stream; open loop: Poisson frames on many streams), at both
frame sizes; and one against two devices (two replicas, one device each: the design's "one process per GPU")
at saturation on the floor curve.

Each run records ``curve``, ``offered_fps``, ``device_busy`` and ``capacity_fraction`` (achieved frames/s over
the curve's capacity at the policy's max_batch_size) as fractions, the batch histogram, p50 / p99 latency and
how the requests near each spent it (queued, in the device's call, CPU stages, the rest), the server's CPU
cores per device, and the load average at its start and end.

    python bench/simgpu.py                 # the whole measurement: about 15 minutes on 2 shared cores
    python bench/simgpu.py --tiny --out /tmp/sim.json   # seconds per step: what the tests run

Writes bench/results/simgpu.json, simgpu.png and simgpu_service.png (latency and busy fraction against offered
load: the scheduler alone, the service) and simgpu_batches.png (batch histograms). This machine's other work
shares its cores: read the ratios (each service measurement is taken for both policies in turn).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import random
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import ceiling  # bench/ceiling.py: the raw HTTP/1.1 client, the TUM frame, free ports
import numpy as np
import simdevice  # bench/simdevice.py: the curves

REPO = Path(__file__).resolve().parents[1]
DATA = ceiling.DATA
BOUNDARY = ceiling.BOUNDARY
#: today's scheduler settings (app/settings.py at the baseline)
TODAY = {"max_batch_size": 4, "max_batch_delay_ms": 5.0}
#: ... and what this tree needs to behave as the baseline did (a baseline tree ignores these)
TODAY_ENV = {"batches_in_flight": 1, "adaptive_batch_delay": "false"}
#: the derived policy's bound on the queue (SILICA_MAX_QUEUE_MS): bench/gpu.py's latency cap (a frame older than
#: that is useless to a robot), and at least this many batches of max_batch_size, so a batch always waits
LATENCY_CAP_MS, QUEUE_BATCHES = 300.0, 2
#: the settings a derived policy sets (bench/gpu.py's rule, and this tree's new ones)
DERIVED_KEYS = ("max_batch_size", "max_batch_delay_ms", "max_queue_ms", "batches_in_flight")


# ----------------------------------------------------------------------------------------------
# the frames


def frames() -> dict[str, tuple[bytes, bytes]]:
    """``{"480x640": (jpeg, png), "720x1280": (jpeg, png)}``: real RGB-D frames as a robot sends them."""
    clear = DATA / "glass_gt"
    return {"480x640": ceiling.frame_bytes(),
            "720x1280": ((clear / "cleargrasp_130_rgb.jpg").read_bytes(),
                         (clear / "cleargrasp_130_depth_sensor_mm.png").read_bytes())}


def multipart(jpeg: bytes, png: bytes) -> bytes:
    """image + depth, nothing else: the default outputs."""
    parts = [f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="{name}"; filename="{fn}"\r\n'
             f"Content-Type: {ct}\r\n\r\n".encode() + data + b"\r\n"
             for name, fn, ct, data in (("image", "f.jpg", "image/jpeg", jpeg), ("depth", "d.png", "image/png", png))]
    return b"".join(parts) + f"--{BOUNDARY}--\r\n".encode()


def step_size(frame: str, processing_resolution: int) -> tuple[int, int]:
    """The padded processing size a frame's step runs at (the embedded model's profile, pad to 64)."""
    from silica_core.model.profile import CheckpointProfile

    h, w = simdevice.parse_size(frame)
    return CheckpointProfile(processing_resolution=processing_resolution, pad_multiple=64).padded_size(h, w)


# ----------------------------------------------------------------------------------------------
# a server under test: bench/simdevice.py, its device's figures over stdin / stdout


class SimServer(ceiling.Server):
    def __init__(self, curve: str, settings: dict, *, tree: Path, warm: str, processing_resolution: int):
        import psutil

        self.port = ceiling.free_port()
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": ceiling.tree_path(tree)}
        env.update({f"SILICA_{k.upper()}": str(v) for k, v in settings.items()})
        cmd = [sys.executable, str(REPO / "bench" / "simdevice.py"), "--port", str(self.port), "--curve", curve,
               "--warm", warm, "--processing-resolution", str(processing_resolution)]
        self.proc = subprocess.Popen(cmd, env=env, cwd=tree, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, bufsize=1)
        self.ps = psutil.Process(self.proc.pid)
        self._lock = threading.Lock()

    def ask(self, cmd: str, t0: float, t1: float):
        with self._lock:
            self.proc.stdin.write(f"{cmd} {t0!r} {t1!r}\n")
            self.proc.stdin.flush()
            return json.loads(self.proc.stdout.readline())

    def stop(self) -> None:
        try:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, ValueError):
            pass
        super().stop()


def start_servers(n: int, curve: str, settings: dict, args, tree: Path) -> list[SimServer]:
    """``n`` servers of one curve and policy, started together."""
    servers: list[SimServer] = []
    try:
        for _ in range(n):
            servers.append(SimServer(curve, settings, tree=tree, warm=",".join(args.frames),
                                     processing_resolution=args.processing_resolution))
        for s in servers:
            s.wait_ready()
    except BaseException:
        for s in servers:
            s.stop()
        raise
    return servers


# ----------------------------------------------------------------------------------------------
# load: every request's record is (sent, latency_s, status, timings_ms or None, batch_size)


def _head(body: bytes) -> dict:
    from silica_protocol import wire

    return wire.unpack(body)[0] if body.startswith(b"SLC1") else {}


def _record(sent: float, status: int, body: bytes) -> tuple:
    head = _head(body) if status == 200 else {}
    return sent, time.monotonic() - sent, status, head.get("timings_ms"), head.get("batch_size")


def http_request(port: int, body: bytes) -> bytes:
    return ceiling.http_request(port, body)


async def http_closed(ports: list[int], body: bytes, concurrency: int, seconds: float) -> list[tuple]:
    """``concurrency`` keep-alive connections (spread over ``ports``) posting back to back."""
    recs: list[tuple] = []
    stop = time.monotonic() + seconds

    async def worker(i: int):
        port = ports[i % len(ports)]
        conn, req = ceiling.Conn(port), http_request(port, body)
        try:
            while time.monotonic() < stop:
                t = time.monotonic()
                status, data = await conn.post(req)
                recs.append(_record(t, status, data))
        finally:
            conn.close()

    await asyncio.gather(*(worker(i) for i in range(concurrency)))
    return recs


async def http_open(ports: list[int], body: bytes, rate: float, seconds: float, seed: int = 0,
                    periodic: bool = False) -> list[tuple]:
    """Poisson arrivals at ``rate`` per second (``periodic``: evenly spaced, a camera's), round-robin over ``ports``;
    connections grow as needed."""
    rng = random.Random(seed)
    idle: dict[int, list] = {p: [] for p in ports}
    reqs = {p: http_request(p, body) for p in ports}
    recs: list[tuple] = []

    async def one(port: int):
        conn = idle[port].pop() if idle[port] else ceiling.Conn(port)
        t = time.monotonic()
        status, data = await conn.post(reqs[port])
        recs.append(_record(t, status, data))
        idle[port].append(conn)

    tasks, t0 = [], time.monotonic()
    nxt, i = t0, 0
    while nxt < t0 + seconds:
        await asyncio.sleep(max(0.0, nxt - time.monotonic()))
        tasks.append(asyncio.create_task(one(ports[i % len(ports)])))
        i += 1
        nxt += 1.0 / rate if periodic else rng.expovariate(rate)
    await asyncio.gather(*tasks)
    for conns in idle.values():
        for c in conns:
            c.close()
    return recs


async def http_lone(port: int, body: bytes, count: int, gap_s: float) -> list[tuple]:
    """One frame at a time, ``gap_s`` apart: no batch mate ever comes."""
    conn, req, recs = ceiling.Conn(port), http_request(port, body), []
    try:
        for _ in range(count):
            t = time.monotonic()
            status, data = await conn.post(req)
            recs.append(_record(t, status, data))
            await asyncio.sleep(gap_s)
    finally:
        conn.close()
    return recs


async def _stream(port: int):
    import websockets

    ws = await websockets.connect(f"ws://127.0.0.1:{port}/v1/stream", max_size=None, compression=None)
    await ws.send(json.dumps({"type": "config"}))
    ready = json.loads(await ws.recv())
    if ready.get("type") != "ready":
        raise RuntimeError(f"the stream was refused: {ready}")
    return ws


def _frame_msg(jpeg: bytes, png: bytes, seq: int) -> bytes:
    from silica_protocol import wire

    return wire.pack({"seq": seq, "frame_id": "cam", "stamp": 0.0}, {"image": jpeg, "depth": png},
                     magic=wire.FRAME_MAGIC)


def _stream_reply(reply, sent: dict) -> tuple:
    """A stream reply -> a record; status 200 = result, else 0 with the status kind in place of the timings."""
    if isinstance(reply, bytes):
        head = _head(reply)
        t = sent.pop(head.get("frame", {}).get("seq"), None)
        return (t, time.monotonic() - t if t else None, 200, head.get("timings_ms"), head.get("batch_size"))
    doc = json.loads(reply)
    t = sent.pop((doc.get("frame") or {}).get("seq"), None)
    return (t, None, 0, doc.get("type"), None)


async def ws_closed(ports: list[int], jpeg: bytes, png: bytes, streams: int, seconds: float) -> list[tuple]:
    """``streams`` streams, one frame in flight each (so nothing is superseded)."""
    socks = [await _stream(ports[i % len(ports)]) for i in range(streams)]
    recs: list[tuple] = []
    stop = time.monotonic() + seconds

    async def worker(ws):
        seq, sent = 0, {}
        while time.monotonic() < stop:
            seq += 1
            sent[seq] = time.monotonic()
            await ws.send(_frame_msg(jpeg, png, seq))
            recs.append(_stream_reply(await ws.recv(), sent))

    try:
        await asyncio.gather(*(worker(ws) for ws in socks))
    finally:
        for ws in socks:
            await ws.close()
    return recs


async def ws_open(ports: list[int], jpeg: bytes, png: bytes, streams: int, rate: float, seconds: float,
                  seed: int = 0) -> list[tuple]:
    """``streams`` robots each sending Poisson frames at ``rate / streams`` without waiting for replies: latest
    wins (a frame still waiting when a newer one arrives is answered ``superseded``)."""
    socks = [await _stream(ports[i % len(ports)]) for i in range(streams)]
    recs: list[tuple] = []
    t0 = time.monotonic()
    end = t0 + seconds

    async def robot(i: int, ws):
        rng, sent, seq = random.Random(seed * 1000 + i), {}, 0
        nxt, pending = t0 + rng.expovariate(rate / streams), 0

        async def reader():
            nonlocal pending
            while True:
                recs.append(_stream_reply(await ws.recv(), sent))
                pending -= 1

        rd = asyncio.create_task(reader())
        try:
            while nxt < end:
                await asyncio.sleep(max(0.0, nxt - time.monotonic()))
                seq += 1
                sent[seq] = time.monotonic()
                pending += 1
                await ws.send(_frame_msg(jpeg, png, seq))
                nxt += rng.expovariate(rate / streams)
            async with asyncio.timeout(30):
                while pending > 0:
                    await asyncio.sleep(0.01)
        finally:
            rd.cancel()

    try:
        await asyncio.gather(*(robot(i, ws) for i, ws in enumerate(socks)))
    finally:
        for ws in socks:
            await ws.close()
    return recs


# ----------------------------------------------------------------------------------------------
# one run: load, then the device's figures for the same window


def percentile(xs, q):
    return round(float(np.percentile(xs, q)), 2) if len(xs) else None


def split(recs: list[tuple], lo: float, hi: float) -> dict | None:
    """Mean ms per part over the answered requests whose latency lies between the ``lo`` and ``hi``
    percentiles: queued (waiting for a batch), device (the model call: staging, waiting behind the step
    before, the step, the copy back), cpu (decode + finish + encode) and other (HTTP, the event loop, hops
    to the pools, admission)."""
    ok = [r for r in recs if r[2] == 200 and r[3] and r[1] is not None]
    if not ok:
        return None
    lat = np.array([r[1] for r in ok]) * 1e3
    a, b = np.percentile(lat, lo), np.percentile(lat, hi)
    sel = [r for r, x in zip(ok, lat) if a <= x <= b] or ok
    parts = {"queued": [], "device": [], "cpu": [], "other": []}
    for r in sel:
        t = r[3]
        cpu = t["decode"] + t["postprocess"] + t["encode"]
        parts["queued"].append(t["queue"])
        parts["device"].append(t["compute"])
        parts["cpu"].append(cpu)
        parts["other"].append(r[1] * 1e3 - t["queue"] - t["compute"] - cpu)
    return {k: round(float(np.mean(v)), 2) for k, v in parts.items()}


def summarise(recs: list[tuple], t0: float, t1: float) -> dict:
    """The requests sent inside ``[t0, t1)``."""
    mine = [r for r in recs if r[0] is not None and t0 <= r[0] < t1]
    ok = [r for r in mine if r[2] == 200]
    lat = [r[1] * 1e3 for r in ok if r[1] is not None]
    statuses: dict[str, int] = {}
    for r in mine:
        k = str(r[2]) if r[2] else str(r[3])
        statuses[k] = statuses.get(k, 0) + 1
    for r in recs:  # stream statuses that lost their send time (superseded before it was recorded)
        if r[0] is None:
            statuses[str(r[3])] = statuses.get(str(r[3]), 0) + 1
    return {"sent": len(mine), "answered_ok": len(ok), "statuses": statuses,
            "latency_ms": {"p50": percentile(lat, 50), "p90": percentile(lat, 90), "p99": percentile(lat, 99),
                           "max": round(max(lat), 2) if lat else None},
            "split_ms": {"p50": split(ok, 45, 55), "p99": split(ok, 98.5, 100)}}


def stage_cpu(th0: list[dict], th1: list[dict], recs: list[tuple], stage_ms: dict | None) -> dict | None:
    """CPU ms per answered frame of each stage: the kernel's per-thread CPU (bench/simdevice.py ``cpu``) of the event
    loop, the model threads (staging, copy back) and the CPU pool, the pool's split into decode (+ prepare), finish
    and encode in the proportions of the service's own timings of those stages (``timings_ms``)."""
    n = len([r for r in recs if r[2] == 200])
    if not n or any("error" in t for t in th0 + th1):
        return None
    used = {k: sum(b[k] - a[k] for a, b in zip(th0, th1)) * 1e3 / n for k in th0[0]}
    out = {"event_loop": used["event_loop"], "model_threads": used["model_threads"], "other_threads": used["other"]}
    wall = {k: stage_ms[k] for k in ("decode", "postprocess", "encode")} if stage_ms else None
    if wall and sum(wall.values()) > 0:
        tot = sum(wall.values())
        out.update({"decode": used["cpu_pool"] * wall["decode"] / tot,
                    "finish": used["cpu_pool"] * wall["postprocess"] / tot,
                    "encode": used["cpu_pool"] * wall["encode"] / tot})
    else:
        out["cpu_pool"] = used["cpu_pool"]
    out["total"] = sum(used.values())
    return {k: round(v, 2) for k, v in out.items()}


def run(label: dict, servers: list[SimServer], load, seconds: float, *, settle: float, capacity: float,
        curve_seconds) -> dict:
    """``load()`` (a coroutine factory) against ``servers``; the figures over ``[start + settle, end)``."""
    la0 = [round(v, 2) for v in os.getloadavg()]
    c0, p0 = [s.cpu() for s in servers], time.process_time()
    th0 = [s.ask("cpu", 0, 0) for s in servers]
    start = time.monotonic()
    recs = asyncio.run(load())
    done = time.monotonic()
    c1, p1 = [s.cpu() for s in servers], time.process_time()
    th1 = [s.ask("cpu", 0, 0) for s in servers]
    t0, t1 = start + settle, (start + seconds) if seconds else done  # a lone run: all of it
    devs = [s.ask("stats", t0, t1) for s in servers]
    frames = sum(d["frames"] for d in devs)  # of the steps the window overlaps
    hist: dict[str, int] = {}
    for d in devs:
        for b, n in d["batch_histogram"].items():
            hist[b] = hist.get(b, 0) + n
    busy = float(np.mean([d["device_busy"] for d in devs]))
    achieved = sum(d["frames_per_s"] for d in devs)
    steps = sum(d["steps"] for d in devs)
    mean_batch = frames / steps if steps else None
    used = [d["capacity_at_batches_used"] for d in devs if d["capacity_at_batches_used"]]
    server_cores = (sum(c1) - sum(c0)) / (done - start)
    out = {**label, "capacity_fps": round(capacity * len(servers), 2), "achieved_fps": round(achieved, 2),
           "device_busy": round(busy, 4), "capacity_fraction": round(achieved / (capacity * len(servers)), 4),
           "capacity_fraction_at_batches_used": round(achieved / sum(used), 4) if used else None,
           "batch_histogram": dict(sorted(hist.items(), key=lambda kv: int(kv[0]))),
           "mean_batch": round(mean_batch, 2) if mean_batch else None,
           "batch_time_ms_at_mean_batch": round(curve_seconds(max(1, round(mean_batch))) * 1e3, 2) if mean_batch else None,
           **summarise(recs, t0, t1),
           "server_cpu_cores": round(server_cores, 3), "cpu_cores_per_device": round(server_cores / len(servers), 3),
           "server_cpu_ms_per_frame": round(server_cores * (done - start) / max(1, len(
               [r for r in recs if r[2] == 200])) * 1e3, 2),
           "client_cpu_cores": round((p1 - p0) / (done - start), 3),
           "devices": devs, "load_average_at_start": la0, "load_average_at_end": [round(v, 2) for v in os.getloadavg()]}
    p99, bt = out["latency_ms"]["p99"], out["batch_time_ms_at_mean_batch"]
    out["p99_over_batch_time"] = round(p99 / bt, 2) if p99 and bt else None
    timed = [r[3] for r in recs if r[2] == 200 and r[3]]
    out["stage_ms"] = {k: round(float(np.mean([t[k] for t in timed])), 2) for k in
                       ("decode", "queue", "compute", "postprocess", "encode")} if timed else None
    out["cpu_ms_per_frame"] = stage_cpu(th0, th1, recs, out["stage_ms"])
    # the CPU a device of this curve needs at its capacity, at this run's server CPU per frame
    out["cores_needed_at_capacity"] = round(capacity * out["server_cpu_ms_per_frame"] / 1e3, 2)
    print(f"  {label['policy']:8} {label['curve']:10} {label['transport']:6} {label['frame']:8} {label['mode']:6} "
          f"offered {label.get('offered_fraction') or '-'}: {out['achieved_fps']} f/s, busy {out['device_busy']:.3f}, "
          f"cap {out['capacity_fraction']:.3f}, batch {out['mean_batch']}, p50 {out['latency_ms']['p50']} "
          f"p99 {p99} ms, cores {out['server_cpu_cores']}, {out['statuses']}", flush=True)
    return out


# ----------------------------------------------------------------------------------------------
# the scheduler alone: the same device and host staging, no HTTP, no decode, no finish


class Frame:
    """A prepared frame as the scheduler sees it: its tensor and the time it was ready."""

    __slots__ = ("tensor", "ready_at")

    def __init__(self, tensor):
        self.tensor, self.ready_at = tensor, time.monotonic()


def host_forward(device, size, planes: int = 3):
    """``run_batch`` of a simulated step without a model: the batch staged in bf16, the device's step, the maps
    copied back (as :meth:`simdevice.SimPipeline.forward`, whose maps need the real pipeline)."""
    import torch

    one = np.zeros((planes,) + tuple(size), np.float32)

    def run(items):
        entered = time.monotonic()
        staged = torch.stack([f.tensor for f in items]).to(torch.bfloat16)
        step = device.run(len(items), size, entered=entered)
        del staged
        out = np.empty((len(items),) + one.shape, np.float32)
        out[...] = one
        step.oldest_ready = min(f.ready_at for f in items)
        step.returned = time.monotonic()
        return list(out)

    return run


def load_scheduler(tree: Path):
    """``app/scheduler.py`` of a tree, as a module of its own (it imports only the protocol's errors)."""
    import importlib.util

    name = f"scheduler_{abs(hash(str(tree)))}"
    spec = importlib.util.spec_from_file_location(name, tree / "app" / "scheduler.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


async def _scheduler_load(make, mode: str, *, rate: float = 0.0, concurrency: int = 0, seconds: float,
                          tensor, size, lanes: int = 8, count: int = 0, gap: float = 0.0, seed: int = 0):
    sched = make()
    await sched.start()
    lat: list[tuple[float, float]] = []
    rng = random.Random(seed)

    rejected = []

    async def one(i: int):
        t = time.monotonic()
        try:
            job = sched.submit(Frame(tensor), key=size, lane=f"c{i % lanes}", timeout=60.0)
        except Exception as exc:  # QueueFull: the queue's bound
            rejected.append((t, type(exc).__name__))
            await asyncio.sleep(0.005)  # a closed-loop client backs off a little
            return
        await job.future
        lat.append((t, time.monotonic() - t))

    try:
        if mode == "closed":
            stop = time.monotonic() + seconds

            async def worker(i):
                while time.monotonic() < stop:
                    await one(i)

            await asyncio.gather(*(worker(i) for i in range(concurrency)))
        elif mode == "lone":
            for i in range(count):
                await one(i)
                await asyncio.sleep(gap)
        else:
            tasks, t0, i = [], time.monotonic(), 0
            nxt = t0
            while nxt < t0 + seconds:
                await asyncio.sleep(max(0.0, nxt - time.monotonic()))
                tasks.append(asyncio.create_task(one(i)))
                i += 1
                nxt += 1.0 / rate if mode == "periodic" else rng.expovariate(rate)
            await asyncio.gather(*tasks)
    finally:
        await sched.stop()
    return lat, rejected


def scheduler_run(label: dict, curve, size, make_sched, mode: str, seconds: float, *, rate=0.0, concurrency=0,
                  count=0, gap=0.0, settle=0.0) -> dict:
    import torch

    device = simdevice.SimDevice(curve)
    run_batch = host_forward(device, size)
    tensor = torch.zeros((3,) + tuple(size))
    la0 = [round(v, 2) for v in os.getloadavg()]
    start = time.monotonic()
    lat, rejected = asyncio.run(_scheduler_load(lambda: make_sched(run_batch), mode, rate=rate,
                                                concurrency=concurrency, seconds=seconds, tensor=tensor, size=size,
                                                count=count, gap=gap))
    end = start + (seconds if mode != "lone" else time.monotonic() - start)
    t0 = start + settle
    dev = device.stats(t0, end)
    B = label["max_batch_size"]
    cap = curve.capacity(B, size)
    xs = [x * 1e3 for t, x in lat if t0 <= t < end]
    mean_b = dev["mean_batch"]
    bt = curve.seconds(max(1, round(mean_b)), size) * 1e3 if mean_b else None
    p99 = percentile(xs, 99)
    out = {**label, "mode": mode, "offered_fps": round(rate, 2) if rate else None,
           "capacity_fps": round(cap, 2), "achieved_fps": dev["frames_per_s"], "device_busy": dev["device_busy"],
           "capacity_fraction": round(dev["frames_per_s"] / cap, 4),
           "capacity_fraction_at_batches_used": round(dev["frames_per_s"] / dev["capacity_at_batches_used"], 4)
           if dev["capacity_at_batches_used"] else None,
           "batch_histogram": dev["batch_histogram"], "mean_batch": mean_b,
           "batch_time_ms_at_mean_batch": round(bt, 2) if bt else None,
           "latency_ms": {"p50": percentile(xs, 50), "p99": p99},
           "answered": len(xs), "rejected_queue_full": sum(1 for t, _ in rejected if t0 <= t < end),
           "p99_over_batch_time": round(p99 / bt, 2) if p99 and bt else None, "device": dev,
           "load_average_at_start": la0, "load_average_at_end": [round(v, 2) for v in os.getloadavg()]}
    print(f"  alone {label['policy']:8} {label['curve']:10} {label['frame']:8} {mode:6} "
          f"{label.get('offered_fraction') or '-'}: {out['achieved_fps']} f/s, busy {out['device_busy']:.3f}, "
          f"cap {out['capacity_fraction']:.3f}, batch {mean_b}, p50 {out['latency_ms']['p50']} p99 {p99} ms, "
          f"wait {dev['wait_before_step_ms']}", flush=True)
    return out


def measure_scheduler_alone(policy: str, curve, settings: dict, module, args) -> list[dict]:
    B = settings["max_batch_size"]
    kw = dict(max_batch_size=B, max_batch_delay_s=settings["max_batch_delay_ms"] / 1e3, max_queue=64)
    if policy == "derived":
        kw.update(max_in_flight=settings["batches_in_flight"], adaptive_delay=True,
                  max_queue_s=settings["max_queue_ms"] / 1e3)

    def make(run_batch):
        return module.BatchScheduler(run_batch, **kw)

    out, S = [], args.seconds_alone
    for frame in args.frames:
        size = step_size(frame, args.processing_resolution)
        base = {"policy": policy, "curve": curve.name, "frame": frame, "step_size": simdevice.size_key(size),
                "max_batch_size": B, "max_batch_delay_ms": settings["max_batch_delay_ms"], "settings": settings}
        cap = curve.capacity(B, size)
        first = frame == args.frames[0]
        if first:
            out.append(scheduler_run({**base, "offered_fraction": None}, curve, size, make, "lone", 0,
                                     count=args.lone, gap=args.lone_gap))
        out.append(scheduler_run({**base, "offered_fraction": None, "concurrency": 3 * B}, curve, size, make,
                                 "closed", S, concurrency=3 * B, settle=min(0.5, S / 4)))
        for f in (args.fractions if first else args.fractions_other):
            out.append(scheduler_run({**base, "offered_fraction": f}, curve, size, make, "open", S, rate=f * cap,
                                     settle=min(0.5, S / 4)))
        if first:  # a camera's arrivals: evenly spaced, at 70 % of capacity
            out.append(scheduler_run({**base, "offered_fraction": 0.7}, curve, size, make, "periodic", S,
                                     rate=0.7 * cap, settle=min(0.5, S / 4)))
    return out


def alone_scaling(curve, settings: dict, module, args) -> dict:
    """One device against two, each with its own scheduler (one event loop, one process: the scheduler and the
    host staging are all the CPU work there is), closed loop, the first frame size, alternating 1, 2, 1, 2."""
    import torch

    B, size = settings["max_batch_size"], step_size(args.frames[0], args.processing_resolution)
    kw = dict(max_batch_size=B, max_batch_delay_s=settings["max_batch_delay_ms"] / 1e3, max_queue=64,
              max_in_flight=settings["batches_in_flight"], adaptive_delay=True)
    tensor = torch.zeros((3,) + tuple(size))

    async def load(devices):
        scheds = [module.BatchScheduler(host_forward(d, size), **kw) for d in devices]
        for s in scheds:
            await s.start()
        stop = time.monotonic() + args.seconds_alone

        async def worker(s, i):
            while time.monotonic() < stop:
                await s.submit(Frame(tensor), key=size, lane=f"c{i}", timeout=60.0).future

        try:
            await asyncio.gather(*(worker(s, i) for s in scheds for i in range(3 * B)))
        finally:
            for s in scheds:
                await s.stop()

    runs = []
    for n in (1, 2, 1, 2):
        devices = [simdevice.SimDevice(curve) for _ in range(n)]
        start = time.monotonic()
        asyncio.run(load(devices))
        t0, t1 = start + min(0.5, args.seconds_alone / 4), start + args.seconds_alone
        st = [d.stats(t0, t1) for d in devices]
        runs.append({"devices_n": n, "frames_per_s": round(sum(x["frames_per_s"] for x in st), 2),
                     "device_busy": [x["device_busy"] for x in st]})
        print(f"  alone, {n} device(s): {runs[-1]}", flush=True)
    one = [r["frames_per_s"] for r in runs if r["devices_n"] == 1]
    two = [r["frames_per_s"] for r in runs if r["devices_n"] == 2]
    return {"curve": curve.name, "frame": args.frames[0], "max_batch_size": B, "runs": runs,
            "scaling": round(float(np.mean(two)) / float(np.mean(one)), 3)}


# ----------------------------------------------------------------------------------------------
# the plan


def derive(curve, size) -> dict:
    """bench/gpu.py's rule on the curve's batch-latency table (batches 1, 2, 4, 8, 16)."""
    import gpu

    cells = [{"batch": b, "fps": b / curve.seconds(b, size), "p50_ms": curve.seconds(b, size) * 1e3}
             for b in (1, 2, 4, 8, 16)]
    rec = gpu.recommend_scheduler(cells)
    B = rec["max_batch_size"]
    return {"max_batch_size": B, "max_batch_delay_ms": rec["max_batch_delay_ms"],
            "max_queue_ms": round(max(LATENCY_CAP_MS, QUEUE_BATCHES * curve.seconds(B, size) * 1e3), 1),
            "batches_in_flight": 2,
            "rule": rec["rule"] + f"; max_queue_ms = the {LATENCY_CAP_MS:.0f} ms cap, at least {QUEUE_BATCHES} batches "
                                  "of max_batch_size; 2 batches in flight"}


def measure_curve(curve_spec: str, pol: dict, args, data) -> list[dict]:
    """Every policy of ``pol`` (name -> (tree, settings)) on one curve: a server each, started together, and each
    measurement taken for every policy in turn (so a drift of this machine's speed hits them alike)."""
    curve = simdevice.make_curve(curve_spec)
    servers: dict[str, SimServer] = {}
    out = []
    try:
        for name, (tree, settings) in pol.items():
            print(f"{name} on the {curve.name} curve: {settings} ({tree})", flush=True)
            env = {**TODAY_ENV, **settings} if name == "today" else settings
            servers[name] = SimServer(curve_spec, env, tree=tree, warm=",".join(args.frames),
                                      processing_resolution=args.processing_resolution)
        for srv in servers.values():
            srv.wait_ready()
        S, settle = args.seconds, min(1.0, args.seconds / 4)
        for frame in args.frames:
            size = step_size(frame, args.processing_resolution)
            body = multipart(*data[frame])
            first = frame == args.frames[0]
            plan = [("http", "lone", None), ("http", "closed", None)]
            plan += [("http", "open", f) for f in (args.service_fractions if first else args.fractions_other)]
            plan += [("http", "periodic", 0.7)] if first else []
            if frame in args.stream_frames:
                plan += [("stream", "closed", None)]
                plan += [("stream", "open", f) for f in (args.stream_fractions if first else [])]
            for name, srv in servers.items():  # warm this frame's path (first calls of each batch size)
                B = pol[name][1]["max_batch_size"]
                asyncio.run(http_closed([srv.port], body, max(8, 3 * B), min(2.0, S)))
            for transport, mode, f in plan:
                for name, srv in servers.items():
                    settings = pol[name][1]
                    B = settings["max_batch_size"]
                    cap = curve.capacity(B, size)
                    ports, conc = [srv.port], max(8, 3 * B)
                    cs = lambda b, size=size: curve.seconds(b, size)  # noqa: E731
                    label = {"policy": name, "curve": curve.name, "frame": frame, "step_size": simdevice.size_key(size),
                             "max_batch_size": B, "max_batch_delay_ms": settings["max_batch_delay_ms"],
                             "settings": settings, "devices_n": 1, "transport": transport, "mode": mode,
                             "offered_fps": round(f * cap, 2) if f else None, "offered_fraction": f}
                    if mode == "lone":  # a lone frame at a time: its wait before its step, each CPU stage alone
                        load, secs, st = (lambda p=ports[0], b=body: http_lone(p, b, args.lone, args.lone_gap)), None, 0.0
                    elif transport == "http" and mode == "closed":
                        label["concurrency"] = conc
                        load, secs, st = (lambda p=ports, b=body, c=conc: http_closed(p, b, c, S)), S, settle
                    elif transport == "http":
                        load, secs, st = (lambda p=ports, b=body, r=f * cap, m=mode: http_open(
                            p, b, r, S, periodic=m == "periodic")), S, settle
                    elif mode == "closed":
                        label["streams"] = conc
                        load, secs, st = (lambda p=ports, c=conc: ws_closed(p, *data[frame], c, S)), S, settle
                    else:
                        label["streams"] = conc
                        load, secs, st = (lambda p=ports, c=conc, r=f * cap: ws_open(p, *data[frame], c, r, S)), S, settle
                    out.append(run(label, [srv], load, secs, settle=st, capacity=cap, curve_seconds=cs))
    finally:
        for srv in servers.values():
            srv.stop()
    return out


def measure_scaling(curve_spec: str, settings: dict, args, data) -> dict:
    """One device, then two (two replicas, the client spreading its connections), at saturation, HTTP,
    the first frame size."""
    curve = simdevice.make_curve(curve_spec)
    B, frame = settings["max_batch_size"], args.frames[0]
    size = step_size(frame, args.processing_resolution)
    cap, body = curve.capacity(B, size), multipart(*data[frame])
    conc, S, settle = max(8, 3 * B), args.seconds, min(1.0, args.seconds / 4)
    cs = lambda b: curve.seconds(b, size)  # noqa: E731
    servers = start_servers(2, curve_spec, settings, args, REPO)
    runs = []
    try:
        for s in servers:
            asyncio.run(http_closed([s.port], body, conc, min(2.0, S)))
        base = {"policy": "derived", "curve": curve.name, "frame": frame, "step_size": simdevice.size_key(size),
                "max_batch_size": B, "max_batch_delay_ms": settings["max_batch_delay_ms"], "settings": settings,
                "transport": "http", "mode": "closed", "offered_fps": None, "offered_fraction": None}
        for n in (1, 2, 1, 2):  # alternating, so a drift of the machine's speed hits both
            ports = [s.port for s in servers[:n]]
            runs.append(run({**base, "devices_n": n, "concurrency": conc * n}, servers[:n],
                            lambda ports=ports, n=n: http_closed(ports, body, conc * n, S), S, settle=settle,
                            capacity=cap, curve_seconds=cs))
    finally:
        for s in servers:
            s.stop()
    one = [r["achieved_fps"] for r in runs if r["devices_n"] == 1]
    two = [r["achieved_fps"] for r in runs if r["devices_n"] == 2]
    return {"runs": runs, "fps_one": one, "fps_two": two,
            "scaling": round(float(np.mean(two)) / float(np.mean(one)), 3),
            "server_cpu_ms_per_frame": [r["server_cpu_ms_per_frame"] for r in runs]}


def ideal_latency(seconds, max_batch: int, rate: float, n: int = 100_000, seed: int = 0) -> dict:
    """Latency of the best case a scheduler can reach on a curve: Poisson arrivals at ``rate``, no host cost at
    all, the device never idle while a frame waits (a batch of up to ``max_batch`` of the waiting frames starts the
    moment the device is free). Computed (``n`` frames), not measured: what queueing alone costs at that load."""
    rng = np.random.default_rng(seed)
    arrivals = np.cumsum(rng.exponential(1.0 / rate, n))
    lat, i, free = np.empty(n), 0, 0.0
    while i < n:
        start = max(free, arrivals[i])
        j = min(n, i + max_batch, int(np.searchsorted(arrivals, start, side="right")))
        j = max(j, i + 1)
        free = start + seconds(j - i)
        lat[i:j] = free - arrivals[i:j]
        i = j
    return {"p50_ms": round(float(np.percentile(lat, 50)) * 1e3, 2), "p99_ms": round(float(np.percentile(lat, 99)) * 1e3, 2)}


def add_ideal(aims_: dict, runs: list[dict]) -> None:
    """Each ``p99_at_70_percent`` aim gets the :func:`ideal_latency` of its run's curve, batch size and rate."""
    for r in runs:
        if r["mode"] != "open" or r["offered_fraction"] != 0.7 or r.get("transport", "http") != "http":
            continue
        a = aims_.get(f"{r['policy']} / {r['curve']}", {}).get("p99_at_70_percent")
        if a is None or r["frame"] != runs[0]["frame"]:
            continue
        curve, size = simdevice.make_curve(r["curve"]), simdevice.parse_size(r["step_size"])
        ideal = ideal_latency(lambda b: curve.seconds(b, size), r["max_batch_size"], r["offered_fps"])
        a["ideal_p99_ms"] = ideal["p99_ms"]
        a["ideal_ratio"] = round(ideal["p99_ms"] / a["batch_time_ms"], 2) if a["batch_time_ms"] else None


def aims(runs: list[dict], frame: str) -> dict:
    """The issue's aims per policy and curve (``frame``; over HTTP for the service's runs)."""
    out = {}
    for r in runs:
        if r.get("transport", "http") != "http" or r["frame"] != frame:
            continue
        key = f"{r['policy']} / {r['curve']}"
        a = out.setdefault(key, {})
        if r["mode"] == "closed":
            a["saturation"] = {"device_busy": r["device_busy"], "capacity_fraction": r["capacity_fraction"],
                               "met": r["device_busy"] >= 0.95 and r["capacity_fraction"] >= 0.95}
        if r["mode"] == "periodic" and r["offered_fraction"] == 0.7:
            a["p99_at_70_percent_periodic"] = {"p99_ms": r["latency_ms"]["p99"],
                                               "batch_time_ms": r["batch_time_ms_at_mean_batch"],
                                               "ratio": r["p99_over_batch_time"],
                                               "met": bool(r["p99_over_batch_time"] and r["p99_over_batch_time"] <= 2.0)}
        if r["mode"] == "open" and r["offered_fraction"] == 0.7:
            a["p99_at_70_percent"] = {"p99_ms": r["latency_ms"]["p99"],
                                      "batch_time_ms": r["batch_time_ms_at_mean_batch"],
                                      "ratio": r["p99_over_batch_time"],
                                      "met": bool(r["p99_over_batch_time"] and r["p99_over_batch_time"] <= 2.0)}
        if r["mode"] == "lone":
            w = (r["devices"][0] if "devices" in r else r["device"])["wait_before_step_ms"]
            bound = r["max_batch_delay_ms"] + 1.0
            a["lone_frame_wait"] = {"p50_ms": w["p50"], "p99_ms": w["p99"], "max_ms": w["max"], "bound_ms": bound,
                                    "met": w["max"] is not None and w["max"] <= bound}
    return out


STAGES = ("decode", "finish", "encode", "event_loop", "model_threads")


def cpu_budget(runs: list[dict]) -> list[dict]:
    """Which stage binds: per curve and frame size, this tree's policy over HTTP, a lone frame at a time and at
    saturation (closed loop): each stage's CPU ms per frame (:func:`stage_cpu`), the cores the device's capacity
    needs at that CPU per frame (``cores_for_capacity``), and the frames/s the one event loop allows
    (``event_loop_bound_fps``: its thread is one core at most, whatever the cores)."""
    out = []
    for r in runs:
        c = r.get("cpu_ms_per_frame")
        if r["policy"] != "derived" or r["transport"] != "http" or r["mode"] not in ("lone", "closed") or not c:
            continue
        stages = {k: c[k] for k in STAGES if k in c}
        out.append({"curve": r["curve"], "frame": r["frame"], "mode": r["mode"], "cpu_ms_per_frame": c,
                    "server_cpu_cores": r["server_cpu_cores"], "capacity_fps": r["capacity_fps"],
                    "achieved_fps": r["achieved_fps"], "device_busy": r["device_busy"],
                    "cores_for_capacity": round(r["capacity_fps"] * c["total"] / 1e3, 2),
                    "event_loop_bound_fps": round(1e3 / c["event_loop"], 1) if c["event_loop"] else None,
                    "largest_stage": max(stages, key=stages.get)})
    return out


def cpu_budget_table(rows: list[dict]) -> list[str]:
    out = ["| curve | frame | load | decode | finish | encode | event loop | model threads | total CPU ms / frame | "
           "server cores used | device busy | capacity f/s | cores for capacity | event-loop bound f/s | largest stage |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for b in rows:
        c = b["cpu_ms_per_frame"]
        out.append(f"| {b['curve']} | {b['frame']} | {b['mode']} | " + " | ".join(str(c.get(k, '-')) for k in STAGES)
                   + f" | {c['total']} | {b['server_cpu_cores']} | {b['device_busy']:.1%} | {b['capacity_fps']} | "
                   f"{b['cores_for_capacity']} | {b['event_loop_bound_fps']} | {b['largest_stage'].replace('_', ' ')} |")
    return out


def aims_table(aims_: dict) -> list[str]:
    out = ["| aim | " + " | ".join(aims_) + " |", "|---|" + "---|" * len(aims_)]
    rows = {"saturation: busy / of capacity (>= 95 %)": lambda a: (
                f"{a['saturation']['device_busy']:.1%} / {a['saturation']['capacity_fraction']:.1%} "
                f"{'met' if a['saturation']['met'] else 'missed'}") if "saturation" in a else "-",
            "70 %: p99 / batch time (<= 2)": lambda a: (
                f"{a['p99_at_70_percent']['p99_ms']} / {a['p99_at_70_percent']['batch_time_ms']} ms = "
                f"{a['p99_at_70_percent']['ratio']} {'met' if a['p99_at_70_percent']['met'] else 'missed'}")
            if "p99_at_70_percent" in a else "-",
            "70 %, evenly spaced arrivals: p99 / batch time (<= 2)": lambda a: (
                f"{a['p99_at_70_percent_periodic']['p99_ms']} / {a['p99_at_70_percent_periodic']['batch_time_ms']} ms = "
                f"{a['p99_at_70_percent_periodic']['ratio']} "
                f"{'met' if a['p99_at_70_percent_periodic']['met'] else 'missed'}")
            if "p99_at_70_percent_periodic" in a else "-",
            "70 %: p99 / batch time of a zero-cost greedy batcher (computed)": lambda a: (
                f"{a['p99_at_70_percent']['ideal_p99_ms']} ms = {a['p99_at_70_percent']['ideal_ratio']}")
            if "ideal_p99_ms" in a.get("p99_at_70_percent", {}) else "-",
            "lone frame: wait before its step, p50 / max (<= delay + 1 ms)": lambda a: (
                f"{a['lone_frame_wait']['p50_ms']} / {a['lone_frame_wait']['max_ms']} ms (bound "
                f"{a['lone_frame_wait']['bound_ms']:g}) {'met' if a['lone_frame_wait']['met'] else 'missed'}")
            if "lone_frame_wait" in a else "-"}
    for name, fn in rows.items():
        out.append(f"| {name} | " + " | ".join(fn(a) for a in aims_.values()) + " |")
    return out


def alone_table(report: dict) -> list[str]:
    out = ["| policy | curve | frame (step) | load | offered f/s | achieved f/s | device busy | of capacity | "
           "mean batch | p50 ms | p99 ms | p99 / batch time | refused |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in report["alone"]:
        load = r["mode"] if r["offered_fraction"] is None else f"{r['mode']} {r['offered_fraction']:.0%}"
        out.append(f"| {r['policy']} (b{r['max_batch_size']}, {r['max_batch_delay_ms']:g} ms) | {r['curve']} | "
                   f"{r['frame']} ({r['step_size']}) | {load} | {r['offered_fps'] or '-'} | {r['achieved_fps']} | "
                   f"{r['device_busy']:.1%} | {r['capacity_fraction']:.1%} | {r['mean_batch']} | "
                   f"{r['latency_ms']['p50']} | {r['latency_ms']['p99']} | {r['p99_over_batch_time']} | "
                   f"{r['rejected_queue_full']} |")
    return out


def table(report: dict) -> str:
    """The Markdown tables of a report (docs/benchmarks.md and docs/gpu.md show exactly this)."""
    out = []
    if report.get("alone"):
        out += ["The scheduler alone (the simulated device and the host's staging, no HTTP, no decode or finish):", ""]
        out += alone_table(report) + [""] + aims_table(report["aims"]["scheduler alone"])
        if report.get("alone_scaling"):
            sc = report["alone_scaling"]
            out.append(f"\nOne device against two in one process (a scheduler each, {sc['curve']} curve, closed loop, "
                       f"alternating): {[r['frames_per_s'] for r in sc['runs']]} frames/s, **{sc['scaling']}x**.")
        out.append("")
    if not report["runs"]:
        return "\n".join(out)
    out += ["The service (HTTP and the stream, real frames, 2 shared cores):", "",
            "| policy | curve | transport | frame (step) | load | offered f/s | achieved f/s | device busy | "
           "of capacity | mean batch | p50 ms | p99 ms | p99 / batch time | p99 split: queued / device / CPU / other ms "
           "| server cores | cores for capacity |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in report["runs"]:
        load = r["mode"] if r["offered_fraction"] is None else f"{r['mode']} {r['offered_fraction']:.0%}"
        s = r["split_ms"]["p99"]
        sp = " / ".join(f"{s[k]:.0f}" for k in ("queued", "device", "cpu", "other")) if s else "-"
        out.append(f"| {r['policy']} (b{r['max_batch_size']}, {r['max_batch_delay_ms']:g} ms) | {r['curve']} | "
                   f"{r['transport']} | {r['frame']} ({r['step_size']}) | {load} | {r['offered_fps'] or '-'} | "
                   f"{r['achieved_fps']} | {r['device_busy']:.1%} | {r['capacity_fraction']:.1%} | {r['mean_batch']} | "
                   f"{r['latency_ms']['p50']} | {r['latency_ms']['p99']} | {r['p99_over_batch_time']} | {sp} | "
                   f"{r['server_cpu_cores']} | {r['cores_needed_at_capacity']} |")
    out += [""] + aims_table(report["aims"]["service"])
    if report.get("cpu_budget"):
        out += ["", "CPU ms per frame by stage (the kernel's per-thread CPU; the CPU pool split by the service's own "
                "stage timings), this tree's policy over HTTP:", ""] + cpu_budget_table(report["cpu_budget"])
    if report.get("scaling"):
        sc = report["scaling"]
        out.append(f"\nOne device against two (two replicas, {sc['runs'][0]['curve']} curve, HTTP closed loop, "
                   f"alternating): {sc['fps_one']} against {sc['fps_two']} frames/s, **{sc['scaling']}x**; server CPU "
                   f"ms per frame {sc['server_cpu_ms_per_frame']}.")
    m = report["machine"]
    out.append(f"\nLoad average (1, 5, 15 min) at the start: {m['load_average_at_start']}, at the end: "
               f"{m['load_average_at_end']}; {report['wall_s']} s in all.")
    return "\n".join(out)


def plot_load(runs: list[dict], frame: str, path: Path, what: str) -> None:
    """Latency (p50, p99) and busy fraction against offered load, per curve, both policies."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = list(dict.fromkeys(r["curve"] for r in runs))
    fig, axes = plt.subplots(2, len(curves), figsize=(5.5 * len(curves), 7.5), squeeze=False)
    for j, curve in enumerate(curves):
        for policy, style in (("today", "o--"), ("derived", "s-")):
            rs = sorted((r for r in runs if r["curve"] == curve and r["policy"] == policy
                         and r.get("transport", "http") == "http" and r["frame"] == frame and r["mode"] == "open"),
                        key=lambda r: r["offered_fraction"])
            if not rs:
                continue
            x = [r["offered_fraction"] for r in rs]
            axes[0][j].plot(x, [r["latency_ms"]["p50"] for r in rs], style, label=f"{policy} p50")
            axes[0][j].plot(x, [r["latency_ms"]["p99"] for r in rs], style, alpha=0.5, label=f"{policy} p99")
            axes[1][j].plot(x, [r["device_busy"] for r in rs], style, label=f"{policy} device busy")
            axes[1][j].plot(x, [r["capacity_fraction"] for r in rs], style, alpha=0.5, label=f"{policy} of capacity")
        axes[0][j].set_yscale("log")
        axes[0][j].set_title(f"SIMULATED device, {curve} curve, {frame}")
        axes[0][j].set_ylabel("latency ms")
        axes[1][j].set_ylabel("fraction")
        axes[1][j].set_ylim(0, 1.1)
        axes[1][j].axhline(0.95, color="grey", lw=0.5)
        for a in axes[:, j]:
            a.set_xlabel("offered load / curve capacity at max_batch_size")
            a.legend(fontsize=7)
    fig.suptitle(f"Simulation (bench/simgpu.py), {what}: a sleeping device, not a GPU; 2 shared CPU cores")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot(report: dict, path: Path) -> None:
    """``path``: the scheduler alone; ``*_service.png``: the service; ``*_batches.png``: batch histograms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frame = report["frames"][0]
    if report.get("alone"):
        plot_load(report["alone"], frame, path, "the scheduler alone")
    if not report["runs"]:
        return
    plot_load(report["runs"], frame, path.with_name(path.stem + "_service.png"), "the service over HTTP")
    curves = list(dict.fromkeys(r["curve"] for r in report["runs"]))
    closed = [r for r in report["runs"] if r["mode"] in ("closed", "open") and r["batch_histogram"]]
    fig, axes = plt.subplots(1, len(curves), figsize=(5.5 * len(curves), 3.5), squeeze=False)
    for j, curve in enumerate(curves):
        for policy, off in (("today", -0.2), ("derived", 0.2)):
            rs = [r for r in closed if r["curve"] == curve and r["policy"] == policy and r["frame"] == frame
                  and r["transport"] == "http"]
            hist: dict[int, int] = {}
            for r in rs:
                for b, n in r["batch_histogram"].items():
                    hist[int(b)] = hist.get(int(b), 0) + n * int(b)
            if hist:
                tot = sum(hist.values())
                axes[0][j].bar([b + off for b in hist], [n / tot for n in hist.values()], width=0.4, label=policy)
        axes[0][j].set_title(f"SIMULATED, {curve}: frames by batch size (HTTP {frame}, all loads)")
        axes[0][j].set_xlabel("batch size")
        axes[0][j].set_ylabel("share of frames")
        axes[0][j].legend()
    fig.tight_layout()
    fig.savefig(path.with_name(path.stem + "_batches.png"), dpi=100)
    plt.close(fig)


def scaling_lines(report: dict) -> list[str]:
    out = []
    if report.get("alone_scaling"):
        sc = report["alone_scaling"]
        out.append(f"- the scheduler alone, one process ({sc['curve']} curve, batch {sc['max_batch_size']}, closed loop, "
                   f"1, 2, 1, 2 devices): {[r['frames_per_s'] for r in sc['runs']]} frames/s, **{sc['scaling']}x**;")
    if report.get("scaling"):
        sc = report["scaling"]
        out.append(f"- the service, two replicas (HTTP closed loop, 1, 2, 1, 2): {sc['fps_one']} against {sc['fps_two']} "
                   f"frames/s, **{sc['scaling']}x**, server cores {[r['server_cpu_cores'] for r in sc['runs']]}.")
    return out


#: the blocks of the docs this report's tables fill (between ``<!-- name -->`` and ``<!-- /name -->``)
DOC_BLOCKS = {"docs/benchmarks.md": {"simgpu-table": lambda r: table(r)},
              "docs/gpu.md": {"simgpu-aims-alone": lambda r: "\n".join(aims_table(r["aims"]["scheduler alone"])),
                              "simgpu-aims-service": lambda r: "\n".join(aims_table(r["aims"]["service"])),
                              "simgpu-cpu-budget": lambda r: "\n".join(cpu_budget_table(r.get("cpu_budget", []))),
                              "simgpu-scaling": lambda r: "\n".join(scaling_lines(r))}}


def write_docs(report: dict) -> None:
    """Fill the docs' marked blocks with this report's tables (``--docs``; tests/bench/test_simgpu.py checks them)."""
    import re

    for page, blocks in DOC_BLOCKS.items():
        path = REPO / page
        text = path.read_text()
        for name, make in blocks.items():
            pat = re.compile(rf"(<!-- {name} -->\n).*?(<!-- /{name} -->)", re.S)
            assert pat.search(text), f"{page} has no block {name}"
            text = pat.sub(lambda m: m.group(1) + make(report) + "\n" + m.group(2), text)
        path.write_text(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="each run's length")
    ap.add_argument("--curve", action="append", default=None,
                    help="floor, predicted, fitted=PATH[:DTYPE]; repeatable (default: floor and predicted)")
    ap.add_argument("--frames", default="480x640,720x1280")
    ap.add_argument("--stream-frames", default="480x640,720x1280")
    ap.add_argument("--fractions", default="0.3,0.5,0.7,0.9,1.2",
                    help="open-loop load, first frame size, the scheduler alone")
    ap.add_argument("--service-fractions", default="0.5,0.7,1.2", help="open-loop load, first frame size, the service")
    ap.add_argument("--fractions-other", default="0.7", help="open-loop load, other frame sizes")
    ap.add_argument("--stream-fractions", default="0.7", help="the stream's open-loop load, first frame size")
    ap.add_argument("--lone", type=int, default=20, help="lone frames, one at a time")
    ap.add_argument("--lone-gap", type=float, default=0.1)
    ap.add_argument("--processing-resolution", type=int, default=0)
    ap.add_argument("--baseline", default="a8725c6", help="the commit whose scheduler is 'today'; '' = this tree")
    ap.add_argument("--no-scaling", action="store_true")
    ap.add_argument("--seconds-alone", type=float, default=3.0, help="each run of the scheduler alone")
    ap.add_argument("--alone-only", action="store_true", help="only the scheduler alone (no servers)")
    ap.add_argument("--policies", default="today,derived")
    ap.add_argument("--tiny", action="store_true", help="a few seconds per step, one curve: what the tests run")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "simgpu.json"))
    ap.add_argument("--docs", action="store_true", help="only write --out's tables into docs/ (no measurement)")
    args = ap.parse_args(argv)
    if args.docs:
        write_docs(json.loads(Path(args.out).read_text()))
        return 0
    args.service_scaling = True
    if args.tiny:
        args.seconds, args.seconds_alone, args.lone, args.lone_gap = 1.2, 0.8, 4, 0.05
        args.curve = args.curve or ["floor"]
        args.frames, args.stream_frames = "480x640", "480x640"
        args.fractions, args.fractions_other, args.stream_fractions = "0.7", "", "0.7"
        args.service_fractions = "0.7"
        args.baseline = args.baseline if "--baseline" in (argv or sys.argv) else ""
        args.service_scaling = False
    args.curve = args.curve or ["floor", "predicted"]
    args.frames = [f for f in args.frames.split(",") if f]
    args.stream_frames = [f for f in args.stream_frames.split(",") if f]
    for name in ("fractions", "service_fractions", "fractions_other", "stream_fractions"):
        setattr(args, name, [float(x) for x in getattr(args, name).split(",") if x])
    policies = [p for p in args.policies.split(",") if p]
    service_policies = ["derived"] if args.tiny else policies  # a tiny run starts one server per curve

    t_start = time.monotonic()
    data = frames()
    report = {"simulation": "a SIMULATED device (bench/simdevice.py): the real service, a sleeping forward",
              "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                          "load_average_at_start": [round(v, 2) for v in os.getloadavg()]},
              "frames": args.frames, "processing_resolution": args.processing_resolution,
              "outputs": "default (mask, disparity, fused_depth)", "seconds": args.seconds,
              "baseline": args.baseline or None, "curves": {}, "policies": {}, "runs": []}
    with tempfile.TemporaryDirectory() as tmp:
        base_tree = ceiling.baseline_tree(args.baseline, Path(tmp)) if args.baseline and "today" in policies else REPO
        try:
            for spec in args.curve:
                curve = simdevice.make_curve(spec)
                sizes = [step_size(f, args.processing_resolution) for f in args.frames]
                report["curves"][curve.name] = curve.to_json(sizes=sizes)
                derived = derive(curve, sizes[0])
                pol = {"today": (base_tree, dict(TODAY)), "derived": (REPO, {k: derived[k] for k in DERIVED_KEYS})}
                report["policies"][curve.name] = {"today": TODAY, "derived": derived}
                for p in policies:
                    tree, settings = pol[p]
                    print(f"the scheduler alone, {p} on the {curve.name} curve: {settings}", flush=True)
                    report.setdefault("alone", []).extend(
                        measure_scheduler_alone(p, curve, settings, load_scheduler(tree), args))
                if not args.alone_only:
                    report["runs"] += measure_curve(spec, {p: pol[p] for p in service_policies}, args, data)
            if not args.no_scaling and "floor" in args.curve:
                d = report["policies"]["floor"]["derived"]
                print("one device against two, the scheduler alone, floor curve", flush=True)
                report["alone_scaling"] = alone_scaling(simdevice.make_curve("floor"), d, load_scheduler(REPO), args)
            if not args.no_scaling and args.service_scaling and not args.alone_only and "floor" in args.curve:
                d = report["policies"]["floor"]["derived"]
                print("one device against two, floor curve", flush=True)
                report["scaling"] = measure_scaling("floor", {k: d[k] for k in DERIVED_KEYS}, args, data)
        finally:
            if base_tree != REPO:
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base_tree)],
                               capture_output=True)
    report["aims"] = {"scheduler alone": aims(report.get("alone", []), args.frames[0]),
                      "service": aims(report["runs"], args.frames[0])}
    add_ideal(report["aims"]["scheduler alone"], report.get("alone", []))
    add_ideal(report["aims"]["service"], report["runs"])
    report["cpu_budget"] = cpu_budget(report["runs"])
    report["machine"]["load_average_at_end"] = [round(v, 2) for v in os.getloadavg()]
    report["wall_s"] = round(time.monotonic() - t_start, 1)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n")
    plot(report, out.with_suffix(".png"))
    print("\n" + table(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
