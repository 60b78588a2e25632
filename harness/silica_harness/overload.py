"""Overload machinery shared by ``bench/overload.py`` and the reliability tests (``test_overload.py``,
``test_memory.py``): a closed-loop saturation probe, an open-loop offer at a fixed arrival schedule, and
the RSS of a server process read from ``/proc/<pid>/status``.

:func:`run` measures saturation with ``concurrency`` clients, then offers ``factor`` x that rate for
``seconds``, every request with ``timeout_ms = deadline_ms``; the result says how many were answered 200
(and how late), how many were refused with 503 (with which codes, with or without Retry-After), what
else came back, and RSS in the first and second half of the offer.
"""

from __future__ import annotations

import asyncio
import time
from typing import Optional

import httpx


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


class RssPeak:
    """``with RssPeak(pid) as peak: ...``: process ``pid``'s RSS sampled every ``every_s`` meanwhile;
    ``peak.start_mb``, ``peak.max_mb`` (a transient buffer of a few ms is seen: a decoded bomb lives far longer)."""

    def __init__(self, pid: int, every_s: float = 0.002):
        import threading

        self.pid, self.every_s = pid, every_s
        self.start_mb = self.max_mb = rss_mb(pid)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.max_mb = max(self.max_mb, rss_mb(self.pid))
            self._stop.wait(self.every_s)

    def __enter__(self) -> "RssPeak":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5)
        self.max_mb = max(self.max_mb, rss_mb(self.pid))

    @property
    def grew_mb(self) -> float:
        return round(self.max_mb - self.start_mb, 1)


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


# ----------------------------------------------------------------------------------------------
# memory under a hostile mix of large frames


def large_png(side: int = 6000) -> bytes:
    """A ``side`` x ``side`` RGB PNG of smooth gradients: about 100 KB on the wire for 6000 (36 Mpx, inside
    the 40 Mpx limit), 108 MB once decoded."""
    import io

    import numpy as np
    from PIL import Image

    ramp = (np.arange(side, dtype=np.uint32) * 255 // max(side - 1, 1)).astype(np.uint8)
    rgb = np.empty((side, side, 3), np.uint8)
    rgb[..., 0] = ramp[None, :]
    rgb[..., 1] = ramp[:, None]
    rgb[..., 2] = 128
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG", optimize=False, compress_level=9)
    return buf.getvalue()


async def _large_upload(http: httpx.AsyncClient, image: bytes, outputs: str) -> tuple:
    t0 = time.perf_counter()
    try:
        r = await http.post("/v1/predict", files={"image": ("big.png", image, "image/png")},
                            data={"outputs": outputs, "timeout_ms": "300000"})
        code = None if r.status_code == 200 else r.json().get("error", {}).get("code")
        return r.status_code, round(time.perf_counter() - t0, 2), code, len(r.content), r.headers.get("retry-after")
    except httpx.HTTPError as exc:
        return -1, round(time.perf_counter() - t0, 2), type(exc).__name__, 0, None


async def _large_mix(url: str, pid: int, image: bytes, n: int, rounds: int, outputs: str, settle_s: float) -> dict:
    samples: list[tuple[float, float]] = []
    stop = asyncio.Event()
    t0 = time.perf_counter()

    async def sample():
        while not stop.is_set():
            samples.append((round(time.perf_counter() - t0, 2), round(rss_mb(pid), 1)))
            try:
                await asyncio.wait_for(stop.wait(), 0.05)
            except asyncio.TimeoutError:
                pass

    start = rss_mb(pid)
    sampler = asyncio.create_task(sample())
    results = []
    async with httpx.AsyncClient(base_url=url, timeout=600, limits=httpx.Limits(max_connections=n)) as http:
        for _ in range(rounds):
            results += await asyncio.gather(*(_large_upload(http, image, outputs) for _ in range(n)))
        t_done = time.perf_counter() - t0
        # memory handed back: the lowest RSS within settle_s after the last answer, polled
        end = time.perf_counter() + settle_s
        after = rss_mb(pid)
        while time.perf_counter() < end:
            await asyncio.sleep(0.1)
            after = min(after, rss_mb(pid))
    stop.set()
    await sampler
    return {"start_mb": round(start, 1), "peak_mb": max(m for _, m in samples), "after_mb": round(after, 1),
            "wall_s": round(t_done, 2), "results": results, "samples": samples}


def large_frame_mix(url: str, pid: int, *, n: int = 8, side: int = 6000, rounds: int = 1, outputs: str = "mask,disparity",
                    settle_s: float = 5.0) -> dict:
    """``rounds`` x ``n`` concurrent uploads of a ``side`` x ``side`` PNG to ``url`` (a server whose pid is
    ``pid``), RSS sampled every 50 ms: RSS at the start, the peak, and after (the lowest within
    ``settle_s`` of the last answer); every answer's status, seconds, error code, bytes, Retry-After."""
    image = large_png(side)
    res = asyncio.run(_large_mix(url, pid, image, n, rounds, outputs, settle_s))
    res.update({"n": n, "side": side, "rounds": rounds, "upload_bytes": len(image), "outputs": outputs})
    statuses: dict = {}
    for status, _, code, _, _ in res["results"]:
        key = str(status) if code is None else f"{status} {code}"
        statuses[key] = statuses.get(key, 0) + 1
    res["statuses"] = statuses
    return res
