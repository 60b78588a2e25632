"""``silica-load``: drive a SILICA service on HTTP or WebSocket and report what it sustains.

Open loop (``--rate``): Poisson arrivals at a fixed rate, each request sent at its planned time whether
or not earlier ones have answered, so slow responses cannot slow the offered load (coordinated
omission is avoided). Closed loop (``--concurrency N``): N clients, each sending its next request when
the previous one answered. Reports offered and achieved rate, p50 / p90 / p95 / p99 / max latency,
status counts (200 / 503 / 504 / other; on WebSocket result / superseded / expired / error / lost), the
server's queue and compute split read from the responses, and writes JSON plus a latency-vs-load PNG.
``--sweep`` doubles the rate until p99 breaks ``--p99-max`` and bisects to the highest rate under it.

Examples::

    silica-load http://127.0.0.1:8000 --images ../shared/data/rgbd/tum_color.png --rate 4 --duration 20
    silica-load http://127.0.0.1:8000 --images frames/ --concurrency 8 --duration 30 --out run.json
    silica-load http://127.0.0.1:8000 --images a.jpg --sweep --p99-max 2000 --rate 1 --step-duration 10
    silica-load http://127.0.0.1:8000 --images a.jpg --transport ws --streams 4 --rate 20
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import httpx
import numpy as np
import orjson

from silica_protocol import wire

from .plot import plot_report
from .sdk import AsyncSilicaClient, PreparedRequest, build_predict_request
from .stream import AsyncStream

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".webp"}


@dataclass
class Sample:
    t_send: float  # seconds since the run started
    latency_ms: float
    status: str  # "200", "503", "504", "422", "error:<exc>"; ws: result / superseded / expired / error / lost
    queue_ms: Optional[float] = None
    compute_ms: Optional[float] = None
    server_total_ms: Optional[float] = None


@dataclass
class LoadConfig:
    url: str
    images: list[Path]
    mode: str = "open"  # open | closed
    transport: str = "http"  # http | ws
    rate: float = 2.0
    concurrency: int = 4
    streams: int = 1
    duration: float = 10.0
    outputs: Optional[str] = None
    formats: Optional[str] = None
    timeout: float = 30.0
    response_format: str = "binary"
    depth: Optional[Path] = None
    depth_scale: Optional[float] = None
    depth_encoding: Optional[str] = None  # re-encode --depth (a 16-bit PNG) as u16.zst / jxl16 / npy first
    intrinsics: Optional[str] = None
    api_key: Optional[str] = None
    max_in_flight: int = 512
    seed: int = 0
    progress: bool = True
    grace: float = 30.0  # seconds to wait for in-flight requests after the duration

    def public(self) -> dict:
        d = {k: (str(v) if isinstance(v, Path) else v) for k, v in self.__dict__.items() if k != "api_key"}
        d["images"] = [str(p) for p in self.images]
        return d


def find_images(paths: list[str]) -> list[Path]:
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out += sorted(q for q in p.rglob("*") if q.suffix.lower() in IMAGE_SUFFIXES and "depth" not in q.name
                          and "mask" not in q.name)
        elif p.is_file():
            out.append(p)
        else:
            raise SystemExit(f"silica-load: no such file or folder: {p}")
    if not out:
        raise SystemExit("silica-load: no input images found")
    return out


def percentiles(values: list[float]) -> dict:
    if not values:
        return {k: None for k in ("p50", "p90", "p95", "p99", "max", "mean")}
    a = np.asarray(values, dtype=np.float64)
    p = np.percentile(a, [50, 90, 95, 99])
    return {"p50": float(p[0]), "p90": float(p[1]), "p95": float(p[2]), "p99": float(p[3]), "max": float(a.max()),
            "mean": float(a.mean())}


def summarise(cfg: LoadConfig, samples: list[Sample], issued: int, client_dropped: int, elapsed: float,
              keep_samples: bool = True, duration: Optional[float] = None) -> dict:
    """The report of one run; ``duration`` is the load window (default ``cfg.duration``)."""
    duration = cfg.duration if duration is None else duration
    ok_kind = "result" if cfg.transport == "ws" else "200"
    counts: dict[str, int] = {}
    for s in samples:
        key = s.status
        if cfg.transport == "http" and key not in ("200", "503", "504"):
            key = "other"
        counts[key] = counts.get(key, 0) + 1
    if cfg.transport == "http":
        for k in ("200", "503", "504", "other"):
            counts.setdefault(k, 0)
    detail: dict[str, int] = {}
    for s in samples:
        if s.status not in ("200", "503", "504", "result"):
            detail[s.status] = detail.get(s.status, 0) + 1
    ok = [s for s in samples if s.status == ok_kind]
    offered = issued / duration if cfg.mode == "open" else len(samples) / duration
    server = {}
    for name in ("queue_ms", "compute_ms", "server_total_ms"):
        vals = [getattr(s, name) for s in ok if getattr(s, name) is not None]
        server[name] = percentiles(vals)
    return {
        "config": cfg.public(),
        "window_s": duration,
        "offered_rate": offered,
        # successes completed inside the load window, per second of window (a backlog drained after
        # the window does not count, so an overloaded server cannot look faster than it is)
        "achieved_rate": sum(1 for s in ok if s.t_send + s.latency_ms / 1000.0 <= duration) / duration,
        "ok_per_s_incl_drain": len(ok) / elapsed if elapsed > 0 else 0.0,
        "issued": issued,
        "completed": len(samples),
        "client_dropped": client_dropped,
        "elapsed_s": elapsed,
        "status_counts": counts,
        "other_statuses": detail,
        "latency_ms": percentiles([s.latency_ms for s in ok]),
        "latency_all_ms": percentiles([s.latency_ms for s in samples]),
        "server": server,
        "samples": [[round(s.t_send, 4), round(s.latency_ms, 2), s.status] for s in samples] if keep_samples else [],
    }


class _Progress:
    def __init__(self, enabled: bool, duration: float, label: str):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=round(duration, 1), unit="s", desc=label, leave=False, file=sys.stderr,
                            bar_format="{desc} {bar} {n:.0f}/{total:.0f}s {postfix}")

    def update(self, t: float, samples: list[Sample], ok_kind: str) -> None:
        if self.bar is None:
            return
        self.bar.n = min(self.bar.total, round(t, 1))
        recent = [s.latency_ms for s in samples[-200:] if s.status == ok_kind]
        ok = sum(1 for s in samples if s.status == ok_kind)
        p50 = f"{np.median(recent):.0f}ms" if recent else "-"
        self.bar.set_postfix_str(f"ok={ok} other={len(samples) - ok} p50={p50}", refresh=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _http_sample(resp: httpx.Response, t_send: float, latency_ms: float) -> Sample:
    s = Sample(t_send, latency_ms, str(resp.status_code))
    if resp.status_code == 200:
        try:
            if resp.content[:4] == wire.RESULT_MAGIC:
                header, _ = wire.unpack(resp.content, magic=wire.RESULT_MAGIC)
            elif "msgpack" in resp.headers.get("content-type", ""):
                import msgpack

                header = msgpack.unpackb(resp.content, raw=False)
            else:
                header = orjson.loads(resp.content)
            t = header.get("timings_ms") or {}
            s.queue_ms, s.compute_ms, s.server_total_ms = t.get("queue"), t.get("compute"), t.get("total")
        except Exception as exc:  # a 200 we cannot read is not a success
            s.status = f"error:unreadable:{type(exc).__name__}"
    return s


def _depth_to_send(cfg: LoadConfig):
    """``--depth`` as sent: the file untouched, or (``--depth-encoding``) its 16-bit units as an array, which
    the SDK then encodes as asked."""
    if cfg.depth is None or not cfg.depth_encoding or cfg.depth_encoding == "png16":
        return cfg.depth
    from PIL import Image

    return np.asarray(Image.open(cfg.depth), dtype=np.uint16)


async def _run_http(cfg: LoadConfig, rate: float, duration: float) -> dict:
    reqs: list[PreparedRequest] = []
    depth = _depth_to_send(cfg)
    scale = (cfg.depth_scale or (1000.0 if isinstance(depth, np.ndarray) else None)) if cfg.depth else None
    for img in cfg.images:
        reqs.append(build_predict_request(img, depth, cfg.intrinsics, outputs=cfg.outputs, formats=cfg.formats,
                                          timeout=cfg.timeout, depth_scale=scale,
                                          depth_encoding=cfg.depth_encoding or "png16",
                                          response_format=cfg.response_format))
    n_conn = cfg.max_in_flight if cfg.mode == "open" else cfg.concurrency
    samples: list[Sample] = []
    in_flight = 0
    issued = dropped = 0
    async with AsyncSilicaClient(cfg.url, api_key=cfg.api_key, retry=0, max_connections=n_conn) as client:
        for r in reqs:
            r.headers = {**client._headers, **r.headers}
        t0 = time.perf_counter()

        async def one(i: int) -> None:
            nonlocal in_flight
            req = reqs[i % len(reqs)]
            ts = time.perf_counter()
            in_flight += 1
            try:
                resp = await client.post_once(req)
                samples.append(_http_sample(resp, ts - t0, (time.perf_counter() - ts) * 1000.0))
            except Exception as exc:
                samples.append(Sample(ts - t0, (time.perf_counter() - ts) * 1000.0, f"error:{type(exc).__name__}"))
            finally:
                in_flight -= 1

        tasks: set[asyncio.Task] = set()
        prog = _Progress(cfg.progress, duration, f"{cfg.mode} {rate:.2f}/s" if cfg.mode == "open" else
                         f"closed x{cfg.concurrency}")
        rng = np.random.default_rng(cfg.seed)
        end = t0 + duration
        if cfg.mode == "open":
            next_t = t0 + rng.exponential(1.0 / rate)
            last_prog = 0.0
            while next_t < end:
                now = time.perf_counter()
                if next_t > now:
                    await asyncio.sleep(min(next_t - now, 0.25))
                    if time.perf_counter() < next_t:
                        if now - last_prog > 0.25:
                            prog.update(now - t0, samples, "200")
                            last_prog = now
                        continue
                if in_flight >= cfg.max_in_flight:
                    dropped += 1  # the client cannot offer more: counted, never hidden
                else:
                    t = asyncio.create_task(one(issued))
                    tasks.add(t)
                    t.add_done_callback(tasks.discard)
                issued += 1
                next_t += rng.exponential(1.0 / rate)
        else:
            counter = iter(range(10 ** 9))

            async def worker() -> None:
                while time.perf_counter() < end:
                    await one(next(counter))

            workers = [asyncio.create_task(worker()) for _ in range(cfg.concurrency)]
            while time.perf_counter() < end:
                await asyncio.sleep(0.25)
                prog.update(time.perf_counter() - t0, samples, "200")
            tasks.update(workers)
        if tasks:
            await asyncio.wait(tasks, timeout=cfg.grace)
        elapsed = time.perf_counter() - t0
        prog.update(duration, samples, "200")
        prog.close()
        if cfg.mode == "closed":
            issued = len(samples)
    return summarise(cfg, samples, issued, dropped, elapsed, duration=duration)


async def _run_ws(cfg: LoadConfig, rate: float, duration: float) -> dict:
    images = [p.read_bytes() for p in cfg.images]
    depth = _depth_to_send(cfg)
    depth = depth.read_bytes() if isinstance(depth, Path) else depth
    samples: list[Sample] = []
    t0 = time.perf_counter()
    wall0 = time.time()
    n_streams = cfg.streams if cfg.mode == "open" else cfg.concurrency
    waiters: list[asyncio.Event] = [asyncio.Event() for _ in range(n_streams)]

    def recorder(k: int):
        def on_event(ev):
            lat = (ev.received_at - ev.stamp) * 1000.0 if ev.stamp is not None else math.nan
            s = Sample((ev.stamp or wall0) - wall0, lat, ev.kind)
            if ev.result is not None:
                t = ev.result.timings
                s.queue_ms, s.compute_ms, s.server_total_ms = t.queue, t.compute, t.total
            samples.append(s)
            waiters[k].set()
        return on_event

    outputs = cfg.outputs.split(",") if cfg.outputs else None
    streams = [AsyncStream(cfg.url, outputs=outputs, formats=cfg.formats, intrinsics=cfg.intrinsics,
                           deadline_ms=int(cfg.timeout * 1000),
                           depth_scale=(cfg.depth_scale or (1000.0 if isinstance(depth, np.ndarray) else None))
                           if depth is not None else None,
                           depth_encoding=cfg.depth_encoding or "png16",
                           on_event=recorder(k), api_key=cfg.api_key) for k in range(n_streams)]
    await asyncio.gather(*(s.start() for s in streams))
    t0 = time.perf_counter()
    wall0 = time.time()
    issued = 0
    prog = _Progress(cfg.progress, duration, f"ws {cfg.mode} {rate:.2f}/s" if cfg.mode == "open" else
                     f"ws closed x{n_streams}")
    end = t0 + duration
    try:
        if cfg.mode == "open":
            rng = np.random.default_rng(cfg.seed)
            next_t = t0 + rng.exponential(1.0 / rate)
            while next_t < end:
                now = time.perf_counter()
                if next_t > now:
                    await asyncio.sleep(min(next_t - now, 0.25))
                    prog.update(time.perf_counter() - t0, samples, "result")
                    continue
                streams[issued % n_streams].send(images[issued % len(images)], depth)
                issued += 1
                next_t += rng.exponential(1.0 / rate)
        else:
            async def worker(k: int) -> None:
                nonlocal issued
                while time.perf_counter() < end:
                    waiters[k].clear()
                    streams[k].send(images[issued % len(images)], depth)
                    issued += 1
                    await waiters[k].wait()

            ws = [asyncio.create_task(worker(k)) for k in range(n_streams)]
            while time.perf_counter() < end:
                await asyncio.sleep(0.25)
                prog.update(time.perf_counter() - t0, samples, "result")
            await asyncio.wait(ws, timeout=cfg.grace)
    finally:
        await asyncio.gather(*(s.close(drain=min(cfg.grace, cfg.timeout + 5)) for s in streams),
                             return_exceptions=True)
    elapsed = time.perf_counter() - t0
    prog.close()
    rep = summarise(cfg, samples, issued, sum(s.stats["dropped"] for s in streams), elapsed, duration=duration)
    rep["reconnects"] = sum(max(0, s.connects - 1) for s in streams)
    return rep


async def run_once(cfg: LoadConfig, rate: Optional[float] = None, duration: Optional[float] = None) -> dict:
    rate = cfg.rate if rate is None else rate
    duration = cfg.duration if duration is None else duration
    if cfg.mode == "open" and not rate > 0:
        raise ValueError("open loop needs a positive --rate")
    run = _run_ws if cfg.transport == "ws" else _run_http
    rep = await run(cfg, rate, duration)
    rep["config"]["rate"] = rate if cfg.mode == "open" else None
    rep["config"]["duration"] = duration
    return rep


#: A step is sustained only when it completed, inside its window, at least this share of what it offered:
#: a step that achieves a quarter less than it is offered has a growing queue, whatever its p99. Judged on
#: steps of at least SUSTAINED_MIN_REQUESTS requests (fewer say more about where the window closed).
SUSTAINED_SHARE = 0.95
SUSTAINED_MIN_REQUESTS = 20


def _meets(step: dict, bound_ms: float, max_error: float) -> bool:
    p99 = step["latency_ms"]["p99"]
    total = max(1, step["completed"] + step["client_dropped"])
    ok = step["status_counts"].get("200", step["status_counts"].get("result", 0))
    errors = (total - ok) / total
    # one request may still be in flight when the window closes: a step should not fail on that alone
    slack = 1.0 / step["window_s"] if step.get("window_s") else 0.0
    judged = step.get("issued", step["completed"]) >= SUSTAINED_MIN_REQUESTS
    kept_up = not judged or step["achieved_rate"] >= SUSTAINED_SHARE * step["offered_rate"] - slack
    return p99 is not None and p99 <= bound_ms and errors <= max_error and kept_up


async def sweep(cfg: LoadConfig, *, bound_ms: float, rate_max: float, step_duration: float, bisect: int = 3,
                max_error: float = 0.01) -> dict:
    """Highest open-loop rate the service sustains: p99 (of 200s) under ``bound_ms``, at most ``max_error``
    of requests failing, and achieved >= ``SUSTAINED_SHARE`` x offered (no growing queue). Doubles from
    ``cfg.rate`` until a step fails, then bisects ``bisect`` times. Rates in the summary are the steps'
    realised offered rates, not the nominal ones asked of the load generator."""
    steps, good, bad = [], None, None
    rate = cfg.rate
    while rate <= rate_max:
        step = await run_once(cfg, rate, step_duration)
        step["meets_bound"] = _meets(step, bound_ms, max_error)
        steps.append(step)
        if not step["meets_bound"]:
            bad = rate
            break
        good = rate
        rate *= 2
    for _ in range(bisect if (good is not None and bad is not None) else 0):
        rate = (good + bad) / 2
        step = await run_once(cfg, rate, step_duration)
        step["meets_bound"] = _meets(step, bound_ms, max_error)
        steps.append(step)
        good, bad = (rate, bad) if step["meets_bound"] else (good, rate)
    steps.sort(key=lambda s: s["offered_rate"])
    for s in steps[:-1]:
        s["samples"] = []  # keep the JSON small: only the heaviest step keeps its samples
    met = [s for s in steps if s["meets_bound"]]
    over = [s for s in steps if not s["meets_bound"]]
    best = max(met, key=lambda s: s["offered_rate"]) if met else None
    first_over = min(over, key=lambda s: s["offered_rate"]) if over else None
    return {"config": {**cfg.public(), "mode": "open"}, "sweep": True, "p99_bound_ms": bound_ms,
            "max_error": max_error, "sustained_share": SUSTAINED_SHARE,
            "max_rate_under_bound": best["offered_rate"] if best else None,
            "achieved_at_max_rate": best["achieved_rate"] if best else None,
            "first_rate_over_bound": first_over["offered_rate"] if first_over else None,
            "max_nominal_rate_under_bound": good, "steps": steps}


def _print(rep: dict, out=None) -> None:
    out = out or sys.stdout

    def line(r: dict) -> str:
        lat = r["latency_ms"]
        def f(v) -> str:
            return "-" if v is None else f"{v:.0f}"

        srv = r["server"]
        return (f"offered {r['offered_rate']:6.2f}/s  achieved {r['achieved_rate']:6.2f}/s  "
                f"p50 {f(lat['p50'])} p90 {f(lat['p90'])} p95 {f(lat['p95'])} p99 {f(lat['p99'])} "
                f"max {f(lat['max'])} ms  queue p50 {f(srv['queue_ms']['p50'])} compute p50 "
                f"{f(srv['compute_ms']['p50'])} ms  statuses {r['status_counts']}"
                + (f" client_dropped {r['client_dropped']}" if r["client_dropped"] else ""))

    if rep.get("sweep"):
        for s in rep["steps"]:
            print(("ok  " if s["meets_bound"] else "over") + "  " + line(s), file=out)
        best = rep["max_rate_under_bound"]
        share = rep.get("sustained_share", SUSTAINED_SHARE)
        print(f"highest sustained rate (p99 <= {rep['p99_bound_ms']:.0f} ms, achieved >= {share:.0%} of offered): "
              + (f"{best:.2f}/s offered, {rep['achieved_at_max_rate']:.2f}/s achieved" if best is not None
                 else "none of the steps"), file=out)
    else:
        print(line(rep), file=out)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="silica-load", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("url", help="service base URL, e.g. http://127.0.0.1:8000")
    p.add_argument("--images", nargs="+", required=True, help="image files or folders (used round robin)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--rate", type=float, help="open loop: Poisson arrivals per second (sweep: the start rate)")
    g.add_argument("--concurrency", type=int, help="closed loop: this many clients back to back")
    p.add_argument("--transport", choices=("http", "ws"), default="http")
    p.add_argument("--streams", type=int, default=1, help="ws open loop: frames spread over this many streams")
    p.add_argument("--duration", type=float, default=10.0, help="seconds of offered load")
    p.add_argument("--outputs", help="comma list, e.g. mask,disparity")
    p.add_argument("--formats", help="e.g. mask:rle")
    p.add_argument("--depth", type=Path, help="a depth PNG/.npy sent with every frame (same size as the images)")
    p.add_argument("--depth-scale", type=float, help="units per metre of --depth PNGs (default 1000)")
    p.add_argument("--depth-encoding", choices=["png16", "u16.zst", "jxl16", "npy"], default=None,
                   help="send --depth (a 16-bit PNG) re-encoded: u16.zst (cheapest), jxl16 (smallest; imagecodecs)")
    p.add_argument("--intrinsics", help="fx,fy,cx,cy")
    p.add_argument("--timeout", type=float, default=30.0, help="per-request deadline, seconds (sent as timeout_ms)")
    p.add_argument("--format", dest="response_format", choices=("binary", "json", "msgpack"), default="binary",
                   help="response format to ask for (default: the binary container)")
    p.add_argument("--api-key")
    p.add_argument("--max-in-flight", type=int, default=512, help="open loop: cap on outstanding requests")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sweep", action="store_true", help="find the highest rate with p99 under --p99-max")
    p.add_argument("--p99-max", type=float, default=1000.0, help="sweep: p99 bound in ms")
    p.add_argument("--max-error", type=float, default=0.01, help="sweep: most non-200 share a passing step may have")
    p.add_argument("--rate-max", type=float, default=256.0, help="sweep: stop doubling here")
    p.add_argument("--step-duration", type=float, default=10.0, help="sweep: seconds per step")
    p.add_argument("--bisect", type=int, default=3, help="sweep: bisection steps after the first failing rate")
    p.add_argument("--out", type=Path, default=Path("silica-load.json"), help="JSON report path")
    p.add_argument("--plot", type=Path, help="PNG path (default: the JSON path with .png)")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: Optional[list[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    mode = "closed" if args.concurrency else "open"
    if args.sweep and mode == "closed":
        raise SystemExit("silica-load: --sweep is an open-loop search; give --rate (the start rate), not --concurrency")
    cfg = LoadConfig(url=args.url, images=find_images(args.images), mode=mode, transport=args.transport,
                     rate=args.rate or 1.0, concurrency=args.concurrency or 1, streams=args.streams,
                     duration=args.duration, outputs=args.outputs, formats=args.formats, timeout=args.timeout,
                     response_format=args.response_format, depth=args.depth, depth_scale=args.depth_scale,
                     depth_encoding=args.depth_encoding,
                     intrinsics=args.intrinsics, api_key=args.api_key, max_in_flight=args.max_in_flight,
                     seed=args.seed, progress=not args.no_progress)
    if args.sweep:
        rep = asyncio.run(sweep(cfg, bound_ms=args.p99_max, rate_max=args.rate_max, step_duration=args.step_duration,
                                bisect=args.bisect, max_error=args.max_error))
    else:
        rep = asyncio.run(run_once(cfg))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(orjson.dumps(rep, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY))
    png = plot_report(rep, args.plot or args.out.with_suffix(".png"))
    _print(rep)
    print(f"wrote {args.out} and {png}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
