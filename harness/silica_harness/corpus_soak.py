"""The whole hostile corpus, several times over, against one running server: every HTTP, WebSocket and raw-socket
case (:mod:`silica_harness.corpus`; the raw cases that wait for a timeout are left to their own tests), and
stream sessions that send a frame and close or drop the socket at once. Meanwhile ``/readyz`` is asked every
100 ms; afterwards the server's ``silica_pixels_in_flight``, open file descriptors and RSS must come back to
what they were before the first round (the pixels exactly, the others within a bound). Used by
``tests/reliability/test_soak.py`` and ``bench/hostile.py``.

The server is started with :data:`SERVER_ENV` (the corpus's upload limit, allowed origin and connection
settings).
"""

from __future__ import annotations

import re
import socket
import time
from typing import Optional

import httpx
import orjson

from .corpus import (
    ALLOWED_ORIGIN,
    CORPUS_MAX_UPLOAD,
    RAW_SETTINGS,
    check_raw,
    check_response,
    frame,
    http_cases,
    png,
    raw_cases,
    send_case,
    ws_cases,
)
from .overload import rss_mb
from .rawhttp import exchange, open_fds
from .readyz_probe import ReadyzProbe

#: the environment of a ``silica serve`` the corpus runs against as it is written
SERVER_ENV = {
    "SILICA_MAX_UPLOAD_BYTES": str(CORPUS_MAX_UPLOAD), "SILICA_CORS_ORIGINS": ALLOWED_ORIGIN,
    **{f"SILICA_{k.upper()}": str(v) for k, v in RAW_SETTINGS.items()},
}


def metric(url: str, name: str) -> Optional[float]:
    text = httpx.get(url + "/metrics", timeout=10).text
    m = re.search(rf"^{re.escape(name)} ([0-9.e+-]+)$", text, re.M)
    return float(m.group(1)) if m else None


def _ws_case(ws_url: str, origin: str, case) -> list[str]:
    """One WebSocket case against a real server: what is wrong with what came back."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    headers = dict(case.headers)
    if case.own_origin:
        headers["Origin"] = origin
    try:
        ws = connect(ws_url, additional_headers=headers, max_size=None, open_timeout=20,
                     origin=headers.pop("Origin", None))
    except InvalidStatus as exc:
        if case.denied is None:
            return [f"handshake refused with {exc.response.status_code}"]
        code = orjson.loads(exc.response.body or b"{}").get("error", {}).get("code")
        ok = exc.response.status_code == case.denied and code in case.codes
        return [] if ok else [f"denied {exc.response.status_code} {code}, expected {case.denied} {case.codes}"]
    with ws:
        if case.denied is not None:
            return ["the handshake was accepted"]
        ws.send(case.config)
        first = orjson.loads(ws.recv(20))
        if case.then is None:
            ok = first.get("type") == "error" and first["error"]["code"] in case.codes
            return [] if ok else [f"config answered {first}"]
        if first.get("type") != "ready":
            return [f"config answered {first}"]
        ws.send(case.then())
        reply = ws.recv(30)
        reply = orjson.loads(reply) if isinstance(reply, str) else {"type": "result (binary)"}
        if reply.get("type") != "error" or reply["error"]["code"] not in case.codes:
            return [f"answered {str(reply)[:200]}"]
        ws.send(frame(png(), seq=42))  # the session survives
        if not isinstance(ws.recv(30), bytes):
            return ["no result for a good frame after the bad one"]
    return []


def _churn(ws_url: str, sessions: int) -> None:
    """Sessions that send a frame and leave at once: half close the socket politely, half drop it."""
    from websockets.sync.client import connect

    for i in range(sessions):
        ws = connect(ws_url, max_size=None, open_timeout=20)
        ws.send(orjson.dumps({"outputs": ["mask"], "deadline_ms": 30000}).decode())
        ws.recv(20)
        ws.send(frame(png(), seq=i))
        if i % 2:
            ws.close()
        else:
            ws.socket.shutdown(socket.SHUT_RDWR)
            ws.socket.close()


def run(url: str, port: int, pid: int, *, rounds: int = 3, churn: int = 20, settle_s: float = 20.0,
        rss_slack_mb: float = 60.0, fd_slack: int = 2) -> dict:
    """The corpus ``rounds`` times against the server at ``url`` (its process ``pid``); returns the figures:
    cases run and what was wrong, /readyz latencies, and the pixels in flight, fds and RSS before, at their
    peak and after (polled for at most ``settle_s`` until back within the bounds)."""
    ws_url = url.replace("http", "ws", 1) + "/v1/stream"
    with httpx.Client(base_url=url, timeout=60) as http:  # warm: allocator pools, thread stacks, lazy imports
        for _ in range(3):
            http.post("/v1/predict", files={"image": ("a.png", png(), "image/png")})
    for case in http_cases():  # the payloads built once, before the clock and the RSS are read
        (case.files or case.body or (lambda: None))()
    time.sleep(0.5)
    idle = {"pixels_in_flight": metric(url, "silica_pixels_in_flight"), "fds": open_fds(pid), "rss_mb": rss_mb(pid)}
    peak = dict(idle)

    def sample():
        peak["fds"] = max(peak["fds"], open_fds(pid))
        peak["rss_mb"] = max(peak["rss_mb"], rss_mb(pid))

    probe = ReadyzProbe(url, on_probe=sample).start()
    wrong: dict = {}
    counts = {"http": 0, "ws": 0, "raw": 0, "churned_sessions": 0}
    t0 = time.monotonic()
    try:
        with httpx.Client(base_url=url, timeout=60) as http:
            for r in range(rounds):
                for case in http_cases():
                    problems = check_response(case, send_case(http, case))
                    counts["http"] += 1
                    if problems:
                        wrong[f"{r}:{case.name}"] = problems[:2]
                for case in ws_cases():
                    problems = _ws_case(ws_url, url, case)
                    counts["ws"] += 1
                    if problems:
                        wrong[f"{r}:{case.name}"] = problems[:2]
                for case in raw_cases():
                    if case.waits_for:
                        continue
                    reply = exchange(port, case.request(), half_close=case.half_close, pace_s=case.pace_s, timeout=30)
                    problems = check_raw(case, reply, slack_s=10.0)
                    counts["raw"] += 1
                    if problems:
                        wrong[f"{r}:{case.name}"] = problems[:2]
                _churn(ws_url, churn)
                counts["churned_sessions"] += churn
    finally:
        wall = time.monotonic() - t0
        probe.stop()
    end = time.monotonic() + settle_s
    while True:
        after = {"pixels_in_flight": metric(url, "silica_pixels_in_flight"), "fds": open_fds(pid),
                 "rss_mb": rss_mb(pid)}
        settled = (after["pixels_in_flight"] == idle["pixels_in_flight"] and after["fds"] <= idle["fds"] + fd_slack
                   and after["rss_mb"] <= idle["rss_mb"] + rss_slack_mb)
        if settled or time.monotonic() > end:
            break
        time.sleep(0.2)
    return {
        "rounds": rounds, "cases": counts, "wall_s": round(wall, 1), "wrong": wrong,
        "idle": {**idle, "rss_mb": round(idle["rss_mb"], 1)},
        "peak": {**peak, "rss_mb": round(peak["rss_mb"], 1),
                 "pixels_in_flight": metric(url, "silica_pixels_in_flight_max")},  # (since the server started)
        "after": {**after, "rss_mb": round(after["rss_mb"], 1)}, "settled": settled,
        "bounds": {"pixels_in_flight": "equal", "fds": f"+{fd_slack}", "rss_mb": f"+{rss_slack_mb:g}",
                   "settle_s": settle_s},
        "readyz_ms": probe.summary(),
    }
