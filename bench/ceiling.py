"""The serving ceiling with an instant model: what the service's own CPU work costs per frame.

The real app (``bench/instant.py``: the real pipeline's ``prepare`` and ``finish``, a ``forward`` that
returns cached maps), driven on loopback with one 640x480 RGB-D frame (the TUM frame of ../shared/data:
JPEG q90 image, 16-bit PNG depth in millimetres, intrinsics), outputs ``mask,fused_depth``,
``Accept: application/x-silica``. Measured, in one run:

1. per stage CPU ms per frame, in-process, single-threaded (decode, prepare, finish, geometry, encode,
   and the service's whole decode and finish steps);
2. closed loop (``--concurrency`` keep-alive connections of a raw HTTP/1.1 client that costs the server
   nothing extra) for each ``--cpu-workers`` pool size: requests/s and the server process's CPU ms per
   frame; what is not in the stages is the HTTP stack (parsing, multipart, framing, the event loop);
3. the same over the WebSocket stream (``--ws``; one frame in flight per stream);
4. open loop (Poisson) at 50 % and 80 % of the closed-loop ceiling: p50 / p99 latency;
5. the same null model and request behind LitServe (``bench/litserve_app.py --instant``), closed loop;
6. ``--baseline REF``: a copy of commit REF (``git worktree``), served and measured the same way.

    python bench/ceiling.py [--seconds 10] [--baseline d70234e] [--cpu-workers 1 2 4] [--litserve]

Writes bench/results/ceiling.json and ceiling.png. Run it on an otherwise idle machine: the client and the
server share its cores.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import random
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("SILICA_SHARED_DATA", REPO.parent / "shared" / "data"))
OUTPUTS = "mask,fused_depth"
INTRINSICS = "525,525,319.5,239.5"
BOUNDARY = "silicaceilingboundary"


# ----------------------------------------------------------------------------------------------
# the request


def frame_bytes() -> tuple[bytes, bytes]:
    """(JPEG q90, 16-bit PNG millimetres) of the TUM frame, encoded as a client (Pillow) encodes them."""
    import io

    from PIL import Image

    rgb = Image.open(DATA / "rgbd" / "tum_color.png").convert("RGB")
    units = np.asarray(Image.open(DATA / "rgbd" / "tum_depth_x5000.png"), dtype=np.float64)  # metres * 5000
    mm = np.rint(units / 5.0).astype(np.uint16)
    jpeg, png = io.BytesIO(), io.BytesIO()
    rgb.save(jpeg, format="JPEG", quality=90)
    Image.fromarray(mm).save(png, format="PNG")
    return jpeg.getvalue(), png.getvalue()


def multipart(jpeg: bytes, png: bytes, outputs: str = OUTPUTS) -> bytes:
    parts = []
    for name, fname, ctype, data in (("image", "f.jpg", "image/jpeg", jpeg), ("depth", "d.png", "image/png", png)):
        parts.append(f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="{name}"; filename="{fname}"\r\n'
                     f"Content-Type: {ctype}\r\n\r\n".encode() + data + b"\r\n")
    for name, value in (("intrinsics", INTRINSICS), ("outputs", outputs)):
        parts.append(f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode())
    return b"".join(parts) + f"--{BOUNDARY}--\r\n".encode()


def http_request(port: int, body: bytes) -> bytes:
    head = (f"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAccept: application/x-silica\r\n"
            f"Content-Type: multipart/form-data; boundary={BOUNDARY}\r\nContent-Length: {len(body)}\r\n\r\n")
    return head.encode() + body


# ----------------------------------------------------------------------------------------------
# a raw keep-alive HTTP/1.1 client: the cheapest client there is, so that the shared cores go to the server


class Conn:
    def __init__(self, port: int):
        self.port = port
        self.reader = self.writer = None

    async def post(self, request: bytes) -> tuple[int, bytes]:
        fresh = self.writer is None
        if fresh:
            self.reader, self.writer = await asyncio.open_connection("127.0.0.1", self.port)
        self.writer.write(request)
        try:
            head = await self.reader.readuntil(b"\r\n\r\n")
        except (asyncio.IncompleteReadError, ConnectionResetError):
            if fresh:
                raise
            self.close()  # the server closed a kept-alive connection that sat idle: once more, on a new one
            self.writer = None
            return await self.post(request)
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split()[1])
        length = next(int(v) for k, _, v in (ln.partition(":") for ln in lines[1:]) if k.lower() == "content-length")
        return status, await self.reader.readexactly(length)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def check_result(status: int, body: bytes) -> None:
    if status != 200 or not body.startswith(b"SLC1"):
        raise RuntimeError(f"the server answered {status}: {body[:300]!r}")


async def closed_loop(port: int, request: bytes, concurrency: int, seconds: float, cpu) -> dict:
    """``concurrency`` connections posting back to back; server CPU from ``cpu()`` (seconds) over the window."""
    conns = [Conn(port) for _ in range(concurrency)]
    lat: list[float] = []
    stop = time.perf_counter() + seconds
    measuring = {"on": False}

    async def worker(c: Conn):
        while time.perf_counter() < stop:
            t = time.perf_counter()
            status, body = await c.post(request)
            check_result(status, body)
            if measuring["on"]:
                lat.append(time.perf_counter() - t)

    for c in conns:  # connect and answer once each before the window opens
        check_result(*await c.post(request))
    measuring["on"] = True
    c0, w0, p0 = cpu(), time.perf_counter(), time.process_time()
    await asyncio.gather(*(worker(c) for c in conns))
    c1, w1, p1 = cpu(), time.perf_counter(), time.process_time()
    for c in conns:
        c.close()
    n, wall = max(len(lat), 1), w1 - w0
    return {"requests": len(lat), "seconds": round(wall, 2), "requests_per_s": round(n / wall, 2),
            "server_cpu_ms_per_frame": round((c1 - c0) / n * 1e3, 2),
            "server_cores": round((c1 - c0) / wall, 2), "client_cpu_ms_per_frame": round((p1 - p0) / n * 1e3, 2),
            "latency_ms_p50": round(statistics.median(lat) * 1e3, 1)}


async def open_loop(port: int, request: bytes, rate: float, seconds: float, seed: int = 0) -> dict:
    """Poisson arrivals at ``rate``; a pool of keep-alive connections grows as needed."""
    rng = random.Random(seed)
    idle: list[Conn] = []
    lat: list[float] = []
    tasks = []

    async def one():
        c = idle.pop() if idle else Conn(port)
        t = time.perf_counter()
        check_result(*await c.post(request))
        lat.append(time.perf_counter() - t)
        idle.append(c)

    t0 = time.perf_counter()
    nxt = t0
    while nxt < t0 + seconds:
        await asyncio.sleep(max(0.0, nxt - time.perf_counter()))
        tasks.append(asyncio.create_task(one()))
        nxt += rng.expovariate(rate)
    await asyncio.gather(*tasks)
    wall = time.perf_counter() - t0
    for c in idle:
        c.close()
    q = np.percentile(np.asarray(lat) * 1e3, [50, 99])
    return {"offered_per_s": rate, "requests": len(lat), "achieved_per_s": round(len(lat) / wall, 2),
            "latency_ms_p50": round(float(q[0]), 1), "latency_ms_p99": round(float(q[1]), 1)}


async def ws_closed_loop(port: int, jpeg: bytes, png: bytes, streams: int, seconds: float, cpu) -> dict:
    """``streams`` WebSocket streams, one frame in flight each (so nothing is superseded)."""
    import websockets

    from silica_protocol import wire

    msg = wire.pack({"seq": 0, "frame_id": "cam", "stamp": 0.0}, {"image": jpeg, "depth": png}, magic=wire.FRAME_MAGIC)
    config = json.dumps({"outputs": OUTPUTS.split(","), "intrinsics": INTRINSICS})
    socks = []
    for _ in range(streams):
        ws = await websockets.connect(f"ws://127.0.0.1:{port}/v1/stream", max_size=None)
        await ws.send(config)
        ready = json.loads(await ws.recv())
        if ready.get("type") != "ready":
            raise RuntimeError(f"the stream was refused: {ready}")
        await ws.send(msg)
        await ws.recv()
        socks.append(ws)
    stop, count = time.perf_counter() + seconds, [0]

    async def worker(ws):
        while time.perf_counter() < stop:
            await ws.send(msg)
            reply = await ws.recv()
            if not isinstance(reply, bytes):
                raise RuntimeError(f"the stream answered {reply}")
            count[0] += 1

    c0, w0 = cpu(), time.perf_counter()
    await asyncio.gather(*(worker(ws) for ws in socks))
    c1, w1 = cpu(), time.perf_counter()
    for ws in socks:
        await ws.close()
    n, wall = count[0], w1 - w0
    return {"frames": n, "frames_per_s": round(n / wall, 2), "server_cpu_ms_per_frame": round((c1 - c0) / n * 1e3, 2)}


# ----------------------------------------------------------------------------------------------
# servers


def tree_path(tree: Path) -> str:
    """``PYTHONPATH`` for a tree's own code: its top (``silica_core``, ``app``), and its ``protocol/`` and
    ``clients/`` where it has them (the protocol and the SDK are distributions of their own since issue 28)."""
    return os.pathsep.join(str(p) for p in (tree, tree / "protocol", tree / "clients") if p.is_dir())


class Server:
    """A server process (and its children, for LitServe's workers); ``cpu()`` is their CPU seconds."""

    def __init__(self, cmd: list[str], port: int, pythonpath: str | None = None):
        import psutil

        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        if pythonpath:
            env["PYTHONPATH"] = tree_path(Path(pythonpath))
        self.port = port
        self.proc = subprocess.Popen(cmd, env=env, cwd=pythonpath or REPO, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE)
        self.ps = psutil.Process(self.proc.pid)

    def cpu(self) -> float:
        total = 0.0
        for p in [self.ps, *self.ps.children(recursive=True)]:
            try:
                t = p.cpu_times()
                total += t.user + t.system
            except Exception:  # a child that just exited
                pass
        return total

    def wait_ready(self, path: str = "/readyz", timeout: float = 300.0) -> None:
        import httpx

        deadline = time.time() + timeout
        while time.time() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the server exited: {self.proc.stderr.read().decode()[-2000:]}")
            try:
                if httpx.get(f"http://127.0.0.1:{self.port}{path}", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        raise RuntimeError("the server did not become ready")

    def stop(self) -> None:
        children = self.ps.children(recursive=True)  # before the parent goes: LitServe leaves its workers
        self.proc.terminate()
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        for p in children:
            try:
                p.kill()
            except Exception:  # gone already
                pass


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _started(s: Server, path: str = "/readyz") -> Server:
    try:
        s.wait_ready(path)
    except BaseException:
        try:
            s.stop()
        except Exception:  # psutil: it exited already
            pass
        raise
    return s


def serve_instant(tree: Path, cpu_workers: int) -> Server:
    port = free_port()
    return _started(Server([sys.executable, str(REPO / "bench" / "instant.py"), "--port", str(port), "--cpu-workers",
                            str(cpu_workers)], port, str(tree)))


def serve_litserve(tree: Path) -> Server:
    port = free_port()
    return _started(Server([sys.executable, str(REPO / "bench" / "litserve_app.py"), "--port", str(port), "--instant",
                            "--rgbd"], port, str(tree)))


# ----------------------------------------------------------------------------------------------
# per stage CPU, in-process (a child process per tree, so that each tree imports its own code)

STAGES_SNIPPET = r"""
import json, sys, time, types
import numpy as np
from app.metrics import Metrics
from app.service import Service
from app.settings import Settings
from silica_core.model.pipeline import SilicaPipeline
from instant import InstantPipeline

try:  # a request's options: the protocol's own object since issue 28
    from silica_protocol.wire.options import PredictFields
    opts = PredictFields.parse({"outputs": "mask,fused_depth", "intrinsics": "525,525,319.5,239.5",
                                "timeout_ms": 30000})
except ImportError:  # a tree before it (--baseline): the service's dataclass
    from app.service import FrameOptions
    from silica_core.maths.geometry import Intrinsics
    opts = FrameOptions(outputs=("mask", "fused_depth"), intrinsics=Intrinsics(525, 525, 319.5, 239.5))

jpeg, png = open(sys.argv[1], "rb").read(), open(sys.argv[2], "rb").read()
reps, fine = int(sys.argv[3]), sys.argv[4] == "fine"
pipe = InstantPipeline(SilicaPipeline.from_pretrained(device="cpu"))
svc = Service(Settings(), pipe, Metrics(4))
job = types.SimpleNamespace(queue_s=0.0, compute_s=0.0, batch_size=1)

def cpu_ms(fn):
    fn()
    ts = []
    for _ in range(reps):
        t = time.thread_time(); fn(); ts.append(time.thread_time() - t)
    return round(float(np.median(ts)) * 1e3, 3)

decoded = svc._decode(jpeg, png, opts)
raw = pipe.forward([decoded.prepared])[0]
out = {"service_decode": cpu_ms(lambda: svc._decode(jpeg, png, opts)),
       "service_finish": cpu_ms(lambda: svc._finish(decoded, raw, job, "binary", {}, 0.0, lambda: 0.0))}
if fine:
    from ceiling import fine_stages
    out.update(fine_stages(svc, pipe, jpeg, png, opts, decoded, raw, cpu_ms))
print(json.dumps(out))
"""


def fine_stages(svc, pipe, jpeg, png, opts, decoded, raw, cpu_ms) -> dict:
    """The service's decode and finish steps one function at a time (this tree's functions)."""
    from silica_protocol import wire
    from silica_protocol.maths.frame import check_sensor_depth, process_frame
    from silica_protocol.wire.codecs import decode_image_at_least

    def decode_image():  # as the service decodes it (SILICA_JPEG_DRAFT on)
        return decode_image_at_least(jpeg, pipe.draft_size, keep_pil=True)

    rgb, (H, W) = decode_image()
    sensor = check_sensor_depth(svc._decode_depth(png, opts.depth_scale, (H, W)), (H, W))
    pred = pipe.finish(decoded.prepared, raw)
    res = process_frame(pred.depth_map, pred.mask, sensor, opts.intrinsics_obj(), want_points=False)
    arrays = {"mask": pred.mask, "fused_depth": res.fused}
    metas, blobs = {}, {}
    for n in arrays:
        metas[n], blobs[n] = wire.encode_output(n, arrays[n])
    return {
        "decode_image": cpu_ms(decode_image),
        "decode_depth": cpu_ms(lambda: svc._decode_depth(png, opts.depth_scale, (H, W))),
        "check_depth": cpu_ms(lambda: check_sensor_depth(sensor, (H, W))),
        "prepare": cpu_ms(lambda: pipe.prepare(rgb, original_size=(H, W))),
        "finish": cpu_ms(lambda: pipe.finish(decoded.prepared, raw)),
        "geometry": cpu_ms(lambda: process_frame(pred.depth_map, pred.mask, sensor, opts.intrinsics_obj(),
                                                 want_points=False)),
        "encode_mask": cpu_ms(lambda: wire.encode_output("mask", pred.mask)),
        "encode_fused_depth": cpu_ms(lambda: wire.encode_output("fused_depth", res.fused)),
        "pack": cpu_ms(lambda: wire.encode_result(wire.ResultDocument(model="x", image={"height": H, "width": W},
                                                                      outputs=metas), blobs, "binary")),
    }


def stage_cpu(tree: Path, jpeg_path: Path, png_path: Path, reps: int, fine: bool) -> dict:
    # the tree's app and silica_core, and this tree's bench/ (instant.py, ceiling.py)
    env = {**os.environ, "PYTHONPATH": f"{tree_path(tree)}{os.pathsep}{REPO / 'bench'}", "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", STAGES_SNIPPET, str(jpeg_path), str(png_path), str(reps),
                          "fine" if fine else "totals"], env=env, cwd=tree, capture_output=True, text=True, check=False)
    if out.returncode:
        raise RuntimeError(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------------------------


def baseline_tree(ref: str, where: Path) -> Path:
    path = where / f"baseline-{ref}"
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-f", str(path), ref], check=True,
                   capture_output=True)
    return path


async def one_answer(port: int, request: bytes) -> bytes:
    c = Conn(port)
    try:
        status, body = await c.post(request)
    finally:
        c.close()
    check_result(status, body)
    return body


def measure_floor(tree: Path, args, request: bytes, answer: bytes, tmp: Path, stages: dict) -> dict:
    """The least this request can cost here without replacing the HTTP server or the codecs it names: the
    bare HTTP stack (``instant.py --floor``: the service's uvicorn config and connection layer around an ASGI
    app that reads the body and sends a same-size answer, no framework), plus the codecs' own stage CPU."""
    path = tmp / "answer.bin"
    path.write_bytes(answer)
    port = free_port()
    srv = Server([sys.executable, str(REPO / "bench" / "instant.py"), "--port", str(port), "--floor", str(path)],
                 port, str(tree))
    try:
        srv.wait_ready()
        asyncio.run(closed_loop(srv.port, http_request(srv.port, request), args.concurrency, 2.0, srv.cpu))
        run = asyncio.run(closed_loop(srv.port, http_request(srv.port, request), args.concurrency, args.seconds,
                                      srv.cpu))
    finally:
        srv.stop()
    codecs = {k: stages[k] for k in CODEC_STAGES}
    http = run["server_cpu_ms_per_frame"]
    print(f"  bare HTTP stack: {run}", flush=True)
    return {"http_stack": run, "codecs_cpu_ms": codecs,
            "floor_cpu_ms_per_frame": round(http + sum(codecs.values()), 2)}


#: the stages that are the request's own codecs: the JPEG and 16-bit PNG it sends, the mask PNG and u16.zst back
CODEC_STAGES = ("decode_image", "decode_depth", "encode_mask", "encode_fused_depth")


def measure_tree(name: str, tree: Path, args, request: bytes, jpeg: bytes, png: bytes, paths) -> tuple[dict, bytes]:
    """The tree's figures, and one of its answers to the request."""
    answer = b""
    res: dict = {"tree": name, "stages_cpu_ms": stage_cpu(tree, *paths, args.reps, fine=tree == REPO)}
    res["closed_loop"] = []
    for workers in args.cpu_workers:
        srv = serve_instant(tree, workers)
        try:
            asyncio.run(closed_loop(srv.port, http_request(srv.port, request), args.concurrency, 2.0, srv.cpu))  # warm
            if workers == args.cpu_workers[0]:
                answer = asyncio.run(one_answer(srv.port, http_request(srv.port, request)))
                res["answer_bytes"] = len(answer)
            run = asyncio.run(closed_loop(srv.port, http_request(srv.port, request), args.concurrency, args.seconds,
                                          srv.cpu))
            run["cpu_workers"] = workers
            res["closed_loop"].append(run)
            print(f"  {name} cpu_workers={workers}: {run['requests_per_s']} req/s, "
                  f"{run['server_cpu_ms_per_frame']} ms server CPU per frame", flush=True)
            if workers == args.cpu_workers[0]:
                res["http_stack_cpu_ms"] = round(run["server_cpu_ms_per_frame"] - res["stages_cpu_ms"]["service_decode"]
                                                 - res["stages_cpu_ms"]["service_finish"], 2)
                ceiling = run["requests_per_s"]
                res["open_loop"] = [asyncio.run(open_loop(srv.port, http_request(srv.port, request), f * ceiling,
                                                          args.seconds)) for f in (0.5, 0.8)]
                if args.ws:
                    res["ws_closed_loop"] = asyncio.run(ws_closed_loop(srv.port, jpeg, png, args.concurrency,
                                                                       args.seconds, srv.cpu))
                    print(f"  {name} ws: {res['ws_closed_loop']}", flush=True)
        finally:
            srv.stop()
    return res, answer


def alternate(servers: dict, request: bytes, args) -> dict:
    """Each server's closed loop in turn, ``args.rounds`` times (this machine's speed drifts by a fifth from one
    minute to the next, so figures measured minutes apart compare badly); per round and the medians."""
    runs: dict = {name: [] for name in servers}
    for _ in range(args.rounds):
        for name, srv in servers.items():
            run = asyncio.run(closed_loop(srv.port, http_request(srv.port, request), args.concurrency, args.seconds,
                                          srv.cpu))
            runs[name].append({k: run[k] for k in ("requests_per_s", "server_cpu_ms_per_frame")})
            print(f"  alternating, {name}: {runs[name][-1]}", flush=True)
    return {name: {"rounds": r, **{f"median_{k}": round(statistics.median(x[k] for x in r), 2)
                                   for k in ("requests_per_s", "server_cpu_ms_per_frame")}}
            for name, r in runs.items()}


def alternating_ratios(alt: dict) -> dict:
    main, base, lit = alt.get("main"), alt.get("baseline"), alt.get("litserve")
    out = {}
    if main and base:
        out["ceiling_vs_baseline"] = round(main["median_requests_per_s"] / base["median_requests_per_s"], 2)
        out["cpu_per_frame_baseline_over_main"] = round(base["median_server_cpu_ms_per_frame"]
                                                        / main["median_server_cpu_ms_per_frame"], 2)
    if main and lit:
        out["requests_per_s_vs_litserve"] = round(main["median_requests_per_s"] / lit["median_requests_per_s"], 2)
    return out


def table(report: dict) -> str:
    """The Markdown tables of a report (docs/benchmarks.md shows exactly this; tests/bench checks it)."""
    out = ["| server | cpu_workers | requests/s | server CPU ms / frame | server cores | p50 ms |",
           "|---|---|---|---|---|---|"]
    for t in report["trees"]:
        for r in t["closed_loop"]:
            out.append(f"| {t['tree']} | {r['cpu_workers']} | {r['requests_per_s']} | {r['server_cpu_ms_per_frame']} | "
                       f"{r['server_cores']} | {r['latency_ms_p50']} |")
    if report.get("litserve"):
        r = report["litserve"]
        out.append(f"| LitServe 0.2.19, same null model and request | 1 worker | {r['requests_per_s']} | "
                   f"{r['server_cpu_ms_per_frame']} | {r['server_cores']} | {r['latency_ms_p50']} |")
    stages = report["trees"][0]["stages_cpu_ms"]
    out += ["", "| stage (this tree, CPU ms per frame, one thread) | " + " | ".join(stages) + " |",
            "|---|" + "---|" * len(stages),
            "| | " + " | ".join(str(v) for v in stages.values()) + " |"]
    for t in report["trees"]:
        if t.get("open_loop"):
            ol = "; ".join(f"{o['offered_per_s']:.1f}/s offered: {o['achieved_per_s']}/s, p50 {o['latency_ms_p50']} ms, "
                           f"p99 {o['latency_ms_p99']} ms" for o in t["open_loop"])
            out.append(f"\nOpen loop, {t['tree']} (50 % and 80 % of its ceiling): {ol}.")
        if t.get("ws_closed_loop"):
            w = t["ws_closed_loop"]
            out.append(f"\nWebSocket, {t['tree']}: {w['frames_per_s']} frames/s, {w['server_cpu_ms_per_frame']} ms "
                       "server CPU per frame.")
    if report.get("floor"):
        f = report["floor"]
        codecs = ", ".join(f"{k} {v}" for k, v in f["codecs_cpu_ms"].items())
        out.append(f"\nFloor (no framework, no work but the request's codecs): the bare HTTP stack "
                   f"{f['http_stack']['server_cpu_ms_per_frame']} ms server CPU per request "
                   f"({f['http_stack']['requests_per_s']} requests/s) + the codecs {codecs} = "
                   f"{f['floor_cpu_ms_per_frame']} ms per frame.")
    if report.get("alternating"):
        a = report["alternating"]
        per = "; ".join(f"{name}: {v['median_server_cpu_ms_per_frame']} ms, {v['median_requests_per_s']} requests/s "
                        f"(rounds: {', '.join(str(r['server_cpu_ms_per_frame']) for r in v['rounds'])} ms)"
                        for name, v in a["servers"].items())
        out.append(f"\nAlternating rounds ({a['rounds']} x {a['seconds']} s each, cpu_workers {a['cpu_workers']}, "
                   f"medians): {per}. Ratios of the medians: {a['ratios']}.")
    c = report["cores_per_gpu_at_floor"]
    out.append(f"\nRatios: {report['ratios']}; cores needed per H100 at the FLOP floor ({c['frames_per_s_h100_floor']} "
               f"frames/s): {c['cores']}.")
    m = report["machine"]
    if "load_average_at_start" in m:
        out.append(f"\nLoad average (1, 5, 15 min) at the start: {m['load_average_at_start']}, at the end: "
                   f"{m.get('load_average_at_end')}.")
    return "\n".join(out)


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for t in report["trees"]:
        xs = [r["cpu_workers"] for r in t["closed_loop"]]
        a.plot(xs, [r["requests_per_s"] for r in t["closed_loop"]], "o-", label=t["tree"])
        b.bar(t["tree"], t["closed_loop"][0]["server_cpu_ms_per_frame"])
    if report.get("litserve"):
        a.axhline(report["litserve"]["requests_per_s"], color="grey", ls="--", label="LitServe 0.2.19")
        b.bar("LitServe", report["litserve"]["server_cpu_ms_per_frame"], color="grey")
    a.set_xlabel("cpu_workers (thread pool)")
    a.set_ylabel("requests/s, instant model")
    a.legend()
    b.set_ylabel("server CPU ms per frame")
    fig.suptitle("Serving ceiling, 640x480 RGB-D, mask + fused_depth, binary response")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--concurrency", type=int, default=8)
    ap.add_argument("--cpu-workers", type=int, nargs="+", default=[2, 1, 4])
    ap.add_argument("--reps", type=int, default=40, help="repetitions per stage for the stage CPU figures")
    ap.add_argument("--baseline", default=None, help="a commit to measure the same way (a git worktree of it)")
    ap.add_argument("--litserve", action="store_true", help="also LitServe 0.2.19 around the same null model")
    ap.add_argument("--ws", action="store_true", help="also a WebSocket closed loop")
    ap.add_argument("--rounds", type=int, default=0,
                    help="then this many alternating rounds of this tree, the baseline and LitServe (medians reported)")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "ceiling.json"))
    args = ap.parse_args()

    jpeg, png = frame_bytes()
    request = multipart(jpeg, png)
    report = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                          "load_average_at_start": [round(v, 2) for v in os.getloadavg()]},
              "request": {"image": "TUM 640x480 JPEG q90", "image_bytes": len(jpeg), "depth": "16-bit PNG mm",
                          "depth_bytes": len(png), "outputs": OUTPUTS, "accept": "application/x-silica",
                          "concurrency": args.concurrency},
              "seconds": args.seconds, "trees": []}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        paths = (tmp / "f.jpg", tmp / "d.png")
        paths[0].write_bytes(jpeg)
        paths[1].write_bytes(png)
        trees = [("main (this tree)", REPO)]
        if args.baseline:
            trees.append((f"baseline {args.baseline}", baseline_tree(args.baseline, tmp)))
        try:
            answers = []
            for name, tree in trees:
                print(f"{name}: {tree}", flush=True)
                res, answer = measure_tree(name, tree, args, request, jpeg, png, paths)
                report["trees"].append(res)
                answers.append(answer)
            # the bare HTTP stack answers with the main tree's answer: the same bytes back as the service sends
            report["floor"] = measure_floor(REPO, args, request, answers[0], tmp, report["trees"][0]["stages_cpu_ms"])
            if args.litserve:
                srv = serve_litserve(REPO)
                try:
                    asyncio.run(closed_loop(srv.port, http_request(srv.port, request), args.concurrency, 2.0, srv.cpu))
                    report["litserve"] = asyncio.run(closed_loop(srv.port, http_request(srv.port, request),
                                                                 args.concurrency, args.seconds, srv.cpu))
                    print(f"  LitServe: {report['litserve']}", flush=True)
                finally:
                    srv.stop()
            if args.rounds:
                servers = {}
                try:  # started inside: one that fails to start leaves none of the others running
                    servers["main"] = serve_instant(REPO, args.cpu_workers[0])
                    if args.baseline:
                        servers["baseline"] = serve_instant(trees[1][1], args.cpu_workers[0])
                    if args.litserve:
                        servers["litserve"] = serve_litserve(REPO)
                    for srv in servers.values():  # warm
                        asyncio.run(closed_loop(srv.port, http_request(srv.port, request), args.concurrency, 2.0,
                                                srv.cpu))
                    alt = alternate(servers, request, args)
                finally:
                    for srv in servers.values():
                        srv.stop()
                report["alternating"] = {"rounds": args.rounds, "seconds": args.seconds,
                                         "cpu_workers": args.cpu_workers[0], "servers": alt,
                                         "ratios": alternating_ratios(alt)}
        finally:
            if args.baseline:
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(trees[1][1])],
                               capture_output=True)
    main_run = report["trees"][0]["closed_loop"][0]
    ratios = {}
    if args.baseline:
        base = report["trees"][1]["closed_loop"][0]
        ratios["ceiling_vs_baseline"] = round(main_run["requests_per_s"] / base["requests_per_s"], 2)
        ratios["cpu_per_frame_baseline_over_main"] = round(base["server_cpu_ms_per_frame"]
                                                           / main_run["server_cpu_ms_per_frame"], 2)
    if report.get("litserve"):
        ratios["requests_per_s_vs_litserve"] = round(main_run["requests_per_s"] / report["litserve"]["requests_per_s"], 2)
    report["ratios"] = ratios
    report["cores_per_gpu_at_floor"] = {
        "frames_per_s_h100_floor": 87, "note": "full-size model, 480x640, at the FLOP floor (bench/flops.py)",
        "cores": round(87 * main_run["server_cpu_ms_per_frame"] / 1e3, 2)}
    report["machine"]["load_average_at_end"] = [round(v, 2) for v in os.getloadavg()]
    out = Path(args.out)
    out.write_text(json.dumps(report, indent=2) + "\n")
    plot(report, out.with_suffix(".png"))
    print(json.dumps({"ratios": ratios, "alternating": report.get("alternating", {}).get("ratios"),
                      "cores_per_gpu_at_floor": report["cores_per_gpu_at_floor"]}, indent=2))


if __name__ == "__main__":
    main()
