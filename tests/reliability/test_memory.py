"""Memory bombs leave no memory behind: a real replica answers a burst of decompression / zstd / npy
bombs with 413 or 4xx and its RSS comes back to where it was (a refused payload must not stay
referenced, e.g. by an exception traceback cycle waiting for the cyclic GC). Large frames are admitted by
pixels in flight (SILICA_MAX_PIXELS_IN_FLIGHT): a hostile burst of them stays within the budget, what does
not fit waits or gets 503 overloaded, and the heap is handed back afterwards (SILICA_TRIM_AFTER_PIXELS)."""

from __future__ import annotations

import time

import httpx
import pytest

BOMBS = ("depth_zstd_bomb", "depth_zstd_bomb_right_shape", "image_decompression_bomb_64mpx", "depth_npy_header_lies",
         "image_huge_dimensions_header")


def test_bombs_leave_no_memory_behind():
    from silica_harness.cluster import Cluster
    from silica_harness.corpus import CORPUS_MAX_UPLOAD, check_response, http_cases, png, send_case
    from silica_harness.overload import rss_mb

    cases = [c for c in http_cases() if c.name in BOMBS]
    assert len(cases) == len(BOMBS)
    with Cluster(replicas=1, with_nginx=False, env={"SILICA_MAX_UPLOAD_BYTES": str(CORPUS_MAX_UPLOAD)}) as c:
        node = c.nodes[0]
        with httpx.Client(base_url=node.url, timeout=60) as http:
            for _ in range(3):  # warm: allocator pools, thread stacks, lazy imports
                http.post("/v1/predict", files={"image": ("a.png", png(), "image/png")})
            base = rss_mb(node.proc.pid)
            after = []
            for _ in range(4):
                for case in cases:
                    assert not check_response(case, send_case(http, case)), case.name
                    after.append(round(rss_mb(node.proc.pid) - base, 1))
            # the last answer is sent before its buffers are freed: wait (bounded) for the RSS to come back down
            deadline = time.monotonic() + 10
            while (end := rss_mb(node.proc.pid) - base) >= 60 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert http.post("/v1/predict", files={"image": ("a.png", png(), "image/png")}).status_code == 200
            peaks = _bounded_cases(node, http)
    print(f"\nRSS growth after each of {len(after)} bombs (MB): {after}; at the end {end:.1f} MB; peak growth "
          f"while each bounded case was answered (MB): {peaks}")
    assert max(after) < 400, after  # one bomb's transient buffer at most, never several held at once
    assert end < 60, after


def _bounded_cases(node, http) -> dict:
    """Every corpus case with an RSS bound (``max_rss_mb``: bombs that passed the size checks, issue 26), on the
    same replica: its answer as the contract says, and the replica's RSS at its peak while it was answered
    within the bound (a few KB of JPEG XL decoded 16 frames, 128 MB, before the 422; a 1 MB stream frame was
    copied 300 times, 300 MB)."""
    import orjson
    from websockets.sync.client import connect

    from silica_harness.corpus import check_response, http_cases, send_case, ws_cases
    from silica_harness.overload import RssPeak

    peaks, failures = {}, {}
    for case in [c for c in http_cases() if c.max_rss_mb]:
        with RssPeak(node.proc.pid) as peak:
            problems = check_response(case, send_case(http, case))
        peaks[case.name] = peak.grew_mb
        if problems or peak.grew_mb >= case.max_rss_mb:
            failures[case.name] = (problems, peak.grew_mb, case.max_rss_mb)
    for case in [c for c in ws_cases() if c.max_rss_mb]:
        with connect(node.url.replace("http", "ws") + "/v1/stream", max_size=None) as ws:
            ws.send(case.config)
            assert orjson.loads(ws.recv(20))["type"] == "ready"
            with RssPeak(node.proc.pid) as peak:
                ws.send(case.then())
                msg = ws.recv(30)
            reply = orjson.loads(msg) if isinstance(msg, str) else {"type": "result (binary)"}
        peaks[case.name] = peak.grew_mb
        if reply.get("error", {}).get("code") not in case.codes or peak.grew_mb >= case.max_rss_mb:
            failures[case.name] = (reply.get("error") or reply.get("type"), peak.grew_mb, case.max_rss_mb)
    assert not failures, failures
    return peaks


# --- admission by pixels in flight (SILICA_MAX_PIXELS_IN_FLIGHT) --------------------------------------


async def test_pixel_budget_admits_in_order_refuses_beyond_waiting_and_times_out():
    import asyncio

    from app.admission import Overloaded, PixelBudget
    from app.scheduler import DeadlineExceeded

    b = PixelBudget(100)
    loop = asyncio.get_running_loop()
    assert await b.acquire(60) == 60 and b.in_flight == 60
    order = []

    async def later(name, pixels, deadline=None):
        held = await b.acquire(pixels, deadline)
        order.append(name)
        return held

    big = asyncio.create_task(later("big", 70))
    await asyncio.sleep(0)
    small = asyncio.create_task(later("small", 10))  # fits, but waits behind the big one (first come first served)
    await asyncio.sleep(0)
    assert b.waiting == 80 and not order
    with pytest.raises(Overloaded):  # 80 waiting + 30 > the limit: refused at once, never queued
        await b.acquire(30)
    b.release(60)
    assert await big == 70 and await small == 10 and order == ["big", "small"] and b.in_flight == 80
    with pytest.raises(DeadlineExceeded):
        await b.acquire(50, deadline=loop.time() + 0.05)
    assert b.waiting == 0 and b.in_flight == 80  # the one that timed out took nothing
    b.release(80)
    assert b.in_flight == 0 and b.peak == 80
    assert await b.acquire(10**9) == 100  # larger than the limit: counted as the limit, never stuck
    assert await PixelBudget(0).acquire(10**9) == 0  # 0 = no bound


def test_large_frames_are_bounded_by_pixels_in_flight_and_memory_comes_back():
    """A hostile mix of large frames against a real replica (8 concurrent 2000x2000 PNG uploads, 4 Mpx each,
    with room for 8 Mpx in flight): at most the budget is ever in flight, what does not fit waits or gets
    503 overloaded + Retry-After (nothing else), and RSS comes back down after each burst (malloc_trim)."""
    from silica_harness.cluster import Cluster
    from silica_harness.overload import large_frame_mix, rss_mb

    budget = 8_000_000
    env = {"SILICA_MAX_PIXELS": "4000000", "SILICA_MAX_PIXELS_IN_FLIGHT": str(budget), "SILICA_CPU_WORKERS": "4",
           "SILICA_TRIM_AFTER_PIXELS": "1000000"}
    with Cluster(replicas=1, with_nginx=False, env=env) as c:
        node = c.nodes[0]
        pid = node.proc.pid
        up = rss_mb(pid)
        large_frame_mix(node.url, pid, n=8, side=2000, settle_s=2.0)  # warm: allocator pools, thread stacks
        runs = []
        for _ in range(3):
            run = large_frame_mix(node.url, pid, n=8, side=2000, settle_s=5.0)  # the lowest RSS within 5 s
            # on a loaded machine the last answers' buffers may take longer to go: wait (bounded) for the state
            deadline = time.monotonic() + 30
            while run["after_mb"] - (runs or [run])[0]["start_mb"] >= 60 and time.monotonic() < deadline:
                time.sleep(0.1)
                run["after_mb"] = min(run["after_mb"], rss_mb(pid))
            runs.append(run)
        text = httpx.get(node.url + "/metrics", timeout=10).text
    in_flight_max = float(next(ln.split()[-1] for ln in text.splitlines()
                               if ln.startswith("silica_pixels_in_flight_max ")))
    results = [r for run in runs for r in run["results"]]
    statuses = {s for s, *_ in results}
    assert statuses <= {200, 503}, [r for r in results if r[0] not in (200, 503)]
    refused = [r for r in results if r[0] == 503]
    assert all(code == "overloaded" and retry_after for _, _, code, _, retry_after in refused), refused
    assert sum(s == 200 for s in statuses) and len(results) - len(refused) >= 3 * 2, results
    assert 0 < in_flight_max <= budget, in_flight_max
    start = runs[0]["start_mb"]
    peaks = [r["peak_mb"] - start for r in runs]
    afters = [r["after_mb"] - start for r in runs]
    # two 4 Mpx frames in flight take about 200 MB; 8 at once (unbounded) would be four times that
    assert max(peaks) < 450, peaks
    # handed back after each burst, not kept: at most about one 4 Mpx frame's footprint (25 B/px, 100 MB) stays in
    # the allocator's arenas (+3 to +80 MB seen, while a burst rises +80 to +180 MB on this machine). At this size
    # glibc's mmap threshold hands most buffers back even without the trim (+30 to +60 MB with
    # SILICA_TRIM_AFTER_PIXELS=0); the trim's own effect is measured at 36 Mpx (bench/results/memory.json).
    assert max(afters) < 120.0, (afters, peaks)
    # and nothing grows burst after burst: the arenas settle (+3, +60, +80 and +59, +78, +78 seen under CI load),
    # where a frame kept per burst would add about 100 MB each time
    assert afters[-1] < max(afters[:-1]) + 40, afters
    print(f"\nlarge frames: 3 x 8 concurrent 2000x2000 PNG (budget {budget / 1e6:g} Mpx in flight, most seen "
          f"{in_flight_max / 1e6:g}): {len(results) - len(refused)} x 200, {len(refused)} x 503 overloaded; RSS "
          f"{up:.0f} MB after start, {start:.0f} MB warm, peak +{max(peaks):.0f} MB, after each burst "
          f"{', '.join(f'{a:+.0f}' for a in afters)} MB")
