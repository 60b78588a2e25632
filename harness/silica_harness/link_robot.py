"""The robot side of the link bench: stream RGB-D frames through the SDK's ``AsyncStream`` at an offered
rate for a duration and report what came back (one JSON document on stdout).

Run it inside the robot's network namespace (``bench/link.py`` does, through
:class:`silica_harness.netlink.Link`)::

    ip netns exec ROBOT_NS .venv/bin/python -m silica_harness.link_robot --url http://10.77.1.1:8000 \\
        --rate 10 --duration 30 --stream-kwargs '{"jpeg_quality": 80}'

Frames: the ClearGrasp D435 frames in ``glass_gt/`` of the shared data (``SILICA_SHARED_DATA``, else
``../shared/data`` beside the repository): 1280x720 RGB (decoded from the JPEG) and the sensor's uint16
millimetre depth, handed to ``send()`` as numpy arrays, as a camera driver would, alternating between
the frames; ``--size WxH`` downscales them (intrinsics scaled too).

``--stream-kwargs`` is passed straight to ``AsyncStream(url, **kwargs)`` over this script's defaults
(``outputs``, ``depth_units="mm"``, the intrinsics); a keyword the SDK does not take fails at once
(exit 2, naming it).

Measured, for the ``--duration`` window after ``--warmup`` seconds of streaming (results counted by
their receive time, frames by their send time):

- results/s; result age (receive time - capture stamp) p50 / p90 / p99;
- its breakdown per result (mean and p50, ms): ``outbox_wait`` (stamp -> the SDK starts encoding it:
  the frame waited in the one-slot outbox for the link or for room in the ``max_in_flight`` window),
  ``client_encode`` (the SDK's encode call, timed by wrapping the stream's encode method of this one
  instance: the SDK reports no per-frame encode time), ``server_*`` (the result's ``timings_ms``:
  decode, queue, compute, postprocess, encode, total = the message's arrival to its reply encoded),
  ``client_decode`` (the SDK's), ``client_fusion`` (edge fusion on the robot, timed by wrapping the
  instance's fusion call the same way), and
  ``network`` = age - outbox_wait - client_encode - server_total - client_decode - client_fusion
  (upload incl. socket buffers, download, event-loop hops);
- bytes each way on the robot's interface (``/proc/net/dev`` of this namespace: Ethernet frames, all
  headers, TCP acks and retransmissions included) per result and per sent frame, the frame message size
  (what the SDK's encode returned) and the result message size; TCP segments retransmitted by the robot;
- client CPU (user + system of this process, all threads) per sent frame and per result;
- the stream's counts: sent, result, superseded, expired, error, dropped (client), lost, the results of each
  uplink rung (``modes``: ``full``, ``lean_depth``, ``model_image``, ``edge_fusion``), rung switches and probes;
- with ``--timeline``: every event (receive time, kind, rung, age), the adaptive uplink's estimates every
  0.1 s (``AsyncStream.uplink``) and its switches (``AsyncStream.uplink_switches``), wall times, for the whole
  run (warm-up included).

The line ``LINK_ROBOT_START <wall time>`` is printed when the measured window starts (``bench/link.py``
changes the link's rate at times relative to it).
"""

from __future__ import annotations

import argparse
import asyncio
import inspect
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np

RESULT_PREFIX = "LINK_ROBOT_RESULT "
START_PREFIX = "LINK_ROBOT_START "
REPO = Path(__file__).resolve().parents[2]


def shared_data() -> Path:
    env = os.environ.get("SILICA_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


def load_frames(size: Optional[tuple[int, int]] = None) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[float]]:
    """The glass_gt frames as (RGB uint8 [H, W, 3], depth uint16 mm [H, W]) and intrinsics fx, fy, cx, cy."""
    from PIL import Image

    root = shared_data()
    man = json.loads((root / "manifest.json").read_text())["glass_gt"]
    k = man["intrinsics"]
    w0, h0 = k["width"], k["height"]
    intr = [k["fx"], k["fy"], k["cx"], k["cy"]]
    frames = []
    for key in sorted(man["frames"]):
        f = man["frames"][key]
        if float(f.get("depth_scale", 1000)) != 1000.0:
            raise ValueError(f"frame {key}: depth_scale {f.get('depth_scale')} is not millimetres")
        rgb = Image.open(root / f["rgb"]).convert("RGB")
        depth = Image.open(root / f["depth_sensor"])
        if rgb.size != (w0, h0) or depth.size != (w0, h0):
            raise ValueError(f"frame {key}: {rgb.size} / {depth.size}, manifest says {w0}x{h0}")
        if size is not None and size != (w0, h0):
            rgb = rgb.resize(size, Image.BILINEAR)
            depth = depth.resize(size, Image.NEAREST)
        d = np.asarray(depth)
        if d.dtype != np.uint16:
            d = d.astype(np.uint16)
        frames.append((np.ascontiguousarray(np.asarray(rgb)), np.ascontiguousarray(d)))
    if size is not None and size != (w0, h0):
        sx, sy = size[0] / w0, size[1] / h0
        intr = [intr[0] * sx, intr[1] * sy, (intr[2] + 0.5) * sx - 0.5, (intr[3] + 0.5) * sy - 0.5]
    return frames, intr


def default_stream_kwargs(intrinsics: list[float]) -> dict:
    return {"outputs": ["mask", "fused_depth"], "depth_units": "mm", "intrinsics": intrinsics}


def check_stream_kwargs(kwargs: dict) -> None:
    """Raise TypeError naming any keyword ``AsyncStream`` does not take (and those this script sets), or
    the value its constructor refuses."""
    from silica_client.stream import AsyncStream

    reserved = {"on_event", "base_url"} & set(kwargs)
    if reserved:
        raise TypeError(f"--stream-kwargs may not set {sorted(reserved)}: the link robot sets them")
    sig = inspect.signature(AsyncStream.__init__)
    if not any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values()):
        unknown = sorted(k for k in kwargs if k not in sig.parameters or k == "self")
        if unknown:
            raise TypeError(f"AsyncStream does not take {unknown}; it takes "
                            f"{sorted(k for k in sig.parameters if k not in ('self', 'base_url'))}")
    sig.bind(None, "http://x", **kwargs)
    try:  # values too: the constructor checks them and opens nothing
        AsyncStream("http://127.0.0.1:9", **kwargs)
    except ValueError as exc:
        raise TypeError(f"AsyncStream refused these stream kwargs: {exc}") from exc


def read_netdev(dev: str) -> dict:
    """rx/tx bytes and packets of ``dev`` in this process's network namespace."""
    for line in Path("/proc/net/dev").read_text().splitlines()[2:]:
        name, rest = line.split(":", 1)
        if name.strip() == dev:
            v = [int(x) for x in rest.split()]
            return {"rx_bytes": v[0], "rx_packets": v[1], "tx_bytes": v[8], "tx_packets": v[9]}
    raise ValueError(f"no interface {dev!r} in /proc/net/dev")


def read_tcp_snmp() -> dict:
    lines = [ln.split() for ln in Path("/proc/net/snmp").read_text().splitlines() if ln.startswith("Tcp:")]
    d = dict(zip(lines[0][1:], map(int, lines[1][1:])))
    return {"out_segs": d.get("OutSegs", 0), "retrans_segs": d.get("RetransSegs", 0), "in_segs": d.get("InSegs", 0)}


def cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def pct(values: list[float], q: float) -> Optional[float]:
    return float(np.percentile(values, q)) if values else None


def summary(values: list[float]) -> dict:
    v = [x for x in values if x is not None and not math.isnan(x)]
    if not v:
        return {"n": 0}
    return {"n": len(v), "mean": float(np.mean(v)), "p50": pct(v, 50), "p90": pct(v, 90), "p99": pct(v, 99),
            "max": float(max(v))}


def flat_stats(stats: dict) -> dict:
    """The stream's counts with the per-rung results as ``modes.<rung>`` keys."""
    out = {k: v for k, v in stats.items() if not isinstance(v, dict)}
    out.update({f"modes.{m}": n for m, n in (stats.get("modes") or {}).items()})
    return out


async def sample_uplink(s, into: list, every: float = 0.1) -> None:
    while True:
        u = s.uplink
        into.append({"t": time.time(), "mode": u.get("mode"), "up_mbit_s": u.get("up_mbit_s"),
                     "down_mbit_s": u.get("down_mbit_s"), "service_ms": u.get("service_ms"),
                     "costs_ms": u.get("costs_ms")})
        await asyncio.sleep(every)


async def session(url: str, frames, kwargs: dict, *, rate: float, duration: float, warmup: float,
                  iface: Optional[str], drain: float, timeline: bool = False) -> dict:
    from silica_client.stream import AsyncStream

    events = []
    enc: dict[int, tuple[float, float, float, Optional[int]]] = {}  # seq -> wall start, wall s, cpu s, bytes
    s = AsyncStream(url, on_event=events.append, **kwargs)

    orig = getattr(s, "_encode", None)
    encode_hooked = callable(orig)
    if encode_hooked:  # time the SDK's own encode call of this instance (it reports no per-frame encode time)
        def timed_encode(p, *a, **kw):
            w0, c0, t0 = time.time(), time.thread_time(), time.perf_counter()
            msg = orig(p, *a, **kw)
            t1, c1 = time.perf_counter(), time.thread_time()
            try:
                n = len(msg)
            except TypeError:
                n = None
            enc[p.seq] = (w0, t1 - t0, c1 - c0, n)
            return msg

        s._encode = timed_encode

    fused: dict[int, float] = {}  # seq -> s spent fusing on the robot (edge fusion; the SDK reports no time)
    orig_fuse = getattr(s, "_fuse_here", None)
    if callable(orig_fuse):
        def timed_fuse(p, *a, **kw):
            t0 = time.perf_counter()
            try:
                return orig_fuse(p, *a, **kw)
            finally:
                fused[p.seq] = time.perf_counter() - t0

        s._fuse_here = timed_fuse

    await s.start()
    period = 1.0 / rate
    k = 0
    t_start = time.time()
    t0 = t_start + warmup
    t_end = t0 + duration
    marks: dict = {}

    estimates: list[dict] = []
    sampler = asyncio.create_task(sample_uplink(s, estimates)) if timeline and hasattr(s, "uplink") else None

    def mark(name: str) -> None:
        if name == "start":
            print(START_PREFIX + repr(time.time()), flush=True)
        marks[name] = {"t": time.time(), "cpu": cpu_s(), "stats": flat_stats(s.stats),
                       "net": read_netdev(iface) if iface else None, "tcp": read_tcp_snmp()}

    measuring = warmup <= 0
    if measuring:
        mark("start")
    while True:
        t = t_start + k * period
        if t >= t_end:
            break
        if not measuring and t >= t0:
            await asyncio.sleep(max(0.0, t0 - time.time()))
            mark("start")
            measuring = True
        await asyncio.sleep(max(0.0, t - time.time()))
        rgb, depth = frames[k % len(frames)]
        s.send(rgb, depth)  # stamped now; never blocks
        k += 1
    await asyncio.sleep(max(0.0, t_end - time.time()))
    mark("end")
    if sampler is not None:
        sampler.cancel()
    await s.close(drain=drain)

    w0, w1 = marks["start"]["t"], marks["end"]["t"]
    win_events = [e for e in events if w0 <= e.received_at <= w1]
    results = [e for e in win_events if e.kind == "result"]
    kinds: dict[str, int] = {}
    for e in win_events:
        kinds[e.kind] = kinds.get(e.kind, 0) + 1
    offered = sum(1 for i in range(k) if w0 <= t_start + i * period < w1)
    st0, st1 = marks["start"]["stats"], marks["end"]["stats"]
    counts = {key: st1.get(key, 0) - st0.get(key, 0) for key in st1}
    sent = counts.get("sent", 0)

    comp: dict[str, list[float]] = {key: [] for key in (
        "age", "outbox_wait", "client_encode", "client_encode_cpu", "server_decode", "server_queue",
        "server_compute", "server_postprocess", "server_encode", "server_total", "client_decode", "client_fusion",
        "network")}
    frame_bytes, result_bytes = [], []
    for e in results:
        age = e.age * 1000.0
        comp["age"].append(age)
        tm = e.result.timings
        for key in ("decode", "queue", "compute", "postprocess", "encode", "total"):
            comp[f"server_{key}"].append(getattr(tm, key))
        comp["client_decode"].append(tm.client_decode)
        fuse_ms = fused.get(e.seq, 0.0) * 1000.0
        if e.seq in fused:
            comp["client_fusion"].append(fuse_ms)
        result_bytes.append(e.result.nbytes)
        ent = enc.get(e.seq)
        if ent is not None:
            wait = (ent[0] - e.stamp) * 1000.0
            comp["outbox_wait"].append(wait)
            comp["client_encode"].append(ent[1] * 1000.0)
            comp["client_encode_cpu"].append(ent[2] * 1000.0)
            parts = [wait, ent[1] * 1000.0, tm.total, tm.client_decode, fuse_ms]
            if all(not math.isnan(x) for x in parts):
                comp["network"].append(age - sum(parts))
    sent_in_window = [v for v in enc.values() if w0 <= v[0] < w1]
    frame_bytes = [v[3] for v in sent_in_window if v[3] is not None]
    enc_all = [v[1] * 1000.0 for v in sent_in_window]
    cpu = marks["end"]["cpu"] - marks["start"]["cpu"]
    n_res = len(results)
    doc = {
        "url": url, "rate_offered": rate, "duration_s": w1 - w0, "warmup_s": warmup,
        "stream_kwargs": {k2: v for k2, v in kwargs.items()}, "encode_hooked": encode_hooked,
        "frame_shape": list(frames[0][0].shape), "server_config": s.server_config,
        "offered": offered, "results": n_res, "results_per_s": n_res / (w1 - w0),
        "events_in_window": kinds, "counts": counts, "stats_total": dict(s.stats),
        "age_ms": summary(comp["age"]),
        "breakdown_ms": {key: summary(v) for key, v in comp.items() if key != "age"},
        "client_encode_all_sent_ms": summary(enc_all),
        "frame_message_bytes": summary(frame_bytes), "result_message_bytes": summary(result_bytes),
        "cpu": {"seconds": cpu, "cores": cpu / (w1 - w0), "ms_per_sent_frame": 1000 * cpu / sent if sent else None,
                "ms_per_offered_frame": 1000 * cpu / offered if offered else None,
                "ms_per_result": 1000 * cpu / n_res if n_res else None},
        "load_average": os.getloadavg(),
        "uplink": getattr(s, "uplink", None),
    }
    if timeline:
        doc["timeline"] = {
            "window": [w0, w1],
            "events": [{"t": e.received_at, "stamp": e.stamp, "kind": e.kind, "mode": getattr(e, "mode", None),
                        "seq": e.seq, "age_ms": None if e.age is None else e.age * 1000.0} for e in events],
            "estimates": estimates, "switches": list(getattr(s, "uplink_switches", []))}
    if iface:
        n0, n1 = marks["start"]["net"], marks["end"]["net"]
        d = {key: n1[key] - n0[key] for key in n0}
        doc["net"] = {"iface": iface, **d, "up_bytes_per_result": d["tx_bytes"] / n_res if n_res else None,
                      "down_bytes_per_result": d["rx_bytes"] / n_res if n_res else None,
                      "up_bytes_per_sent_frame": d["tx_bytes"] / sent if sent else None,
                      "up_mbit_s": d["tx_bytes"] * 8 / (w1 - w0) / 1e6,
                      "down_mbit_s": d["rx_bytes"] * 8 / (w1 - w0) / 1e6}
    t0_, t1_ = marks["start"]["tcp"], marks["end"]["tcp"]
    doc["tcp_robot"] = {key: t1_[key] - t0_[key] for key in t0_}
    return doc


def wait_ready(url: str, timeout: float) -> None:
    from silica_client import SilicaClient

    with SilicaClient(url, timeout=2) as c:
        c.wait_ready(timeout, 0.3)


def parse_size(text: Optional[str]) -> Optional[tuple[int, int]]:
    if not text:
        return None
    w, h = text.lower().split("x")
    return int(w), int(h)


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description="stream RGB-D frames through the SDK's AsyncStream (robot side "
                                             "of bench/link.py)")
    ap.add_argument("--url", required=True, help="the service, e.g. http://10.77.1.1:8000")
    ap.add_argument("--rate", type=float, default=10.0, help="frames offered per second")
    ap.add_argument("--duration", type=float, default=30.0, help="measured window, s")
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds streamed before the window")
    ap.add_argument("--drain", type=float, default=0.0, help="seconds to wait for replies after the window")
    ap.add_argument("--stream-kwargs", default="{}", help="JSON object passed to AsyncStream(url, **kwargs)")
    ap.add_argument("--size", default=None, help="downscale the frames to WxH, e.g. 320x180")
    ap.add_argument("--iface", default=None, help="this namespace's link interface, counted in /proc/net/dev")
    ap.add_argument("--wait-ready", type=float, default=0.0, help="first wait up to this long for /readyz")
    ap.add_argument("--ready-only", action="store_true", help="only wait for /readyz, then exit")
    ap.add_argument("--timeline", action="store_true", help="also report every event and the uplink's estimates")
    a = ap.parse_args(argv)

    if a.wait_ready or a.ready_only:
        wait_ready(a.url, a.wait_ready or 60.0)
        if a.ready_only:
            print(RESULT_PREFIX + json.dumps({"ready": True}), flush=True)
            return 0
    try:
        user_kw = json.loads(a.stream_kwargs)
        if not isinstance(user_kw, dict):
            raise TypeError("--stream-kwargs must be a JSON object")
        frames, intr = load_frames(parse_size(a.size))
        kwargs = {**default_stream_kwargs(intr), **user_kw}
        check_stream_kwargs(kwargs)
    except (TypeError, ValueError) as exc:
        print(f"link_robot: {exc}", file=sys.stderr, flush=True)
        return 2
    doc = asyncio.run(session(a.url, frames, kwargs, rate=a.rate, duration=a.duration, warmup=a.warmup,
                              iface=a.iface, drain=a.drain, timeline=a.timeline))
    print(RESULT_PREFIX + json.dumps(doc), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
