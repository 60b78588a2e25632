"""HTTP over raw sockets, for what an HTTP client library will not send: half-closed requests, heads and
bodies that never finish, oversized heads, malformed framing, many slow clients at once. Used by the
raw-socket corpus (:func:`silica_harness.corpus.raw_cases`), the reliability tests and ``bench/soak.py``.

- :func:`exchange`: send a request (bytes, or chunks paced over time), optionally half-close, and read
  whatever comes back until the server closes (or a complete response on a kept-alive connection);
- :func:`slow_clients`: many bounded slow clients at once (silent, trickling a head, trickling a body),
  each timed until the server answers or closes it;
- :func:`open_fds`: a process's open file descriptors.
"""

from __future__ import annotations

import asyncio
import os
import select
import socket
import time
from dataclasses import dataclass, field
from typing import Iterable, Optional, Union

import orjson


@dataclass
class RawReply:
    """What came back on one raw connection."""

    status: Optional[int]  # None: closed (or timed out) without a response
    headers: dict = field(default_factory=dict)
    body: bytes = b""
    elapsed_s: float = 0.0  # from the first byte sent (or the connect) to the answer / close
    closed: bool = False  # the server closed the connection (EOF or reset)
    timed_out: bool = False  # nothing conclusive within the client's own deadline
    sent: int = 0  # bytes the client managed to send
    raw: bytes = b""  # everything received (several responses on a kept-alive connection)

    def json(self) -> dict:
        return orjson.loads(self.body)

    @property
    def error_code(self) -> Optional[str]:
        try:
            return self.json()["error"]["code"]
        except Exception:
            return None


def parse_response(data: bytes) -> tuple[Optional[int], dict, bytes, bool]:
    """(status, headers, body, complete) from the bytes received so far (one response, after any interim
    1xx responses, which HTTP/1.1 clients must accept and skip)."""
    while data.startswith(b"HTTP/1.1 1") and b"\r\n\r\n" in data and not data.startswith(b"HTTP/1.1 101"):
        data = data.partition(b"\r\n\r\n")[2]
    head, sep, rest = data.partition(b"\r\n\r\n")
    if not sep:
        return None, {}, b"", False
    lines = head.decode("latin-1").split("\r\n")
    try:
        status = int(lines[0].split()[1])
    except (IndexError, ValueError):
        return None, {}, b"", False
    headers = {k.strip().lower(): v.strip() for k, v in (ln.split(":", 1) for ln in lines[1:] if ":" in ln)}
    if "content-length" in headers:
        n = int(headers["content-length"])
        return status, headers, rest[:n], len(rest) >= n
    return status, headers, rest, False  # until close


def parse_responses(data: bytes) -> list[tuple[int, dict, bytes]]:
    """Every whole response in ``data`` (pipelined answers on one connection), in order; a last one without
    a Content-Length runs to the end. Interim 1xx responses are skipped."""
    out = []
    while data:
        status, headers, body, complete = parse_response(data)
        if status is None:
            break
        out.append((status, headers, body))
        if not complete or "content-length" not in headers:
            break
        while data.startswith(b"HTTP/1.1 1") and not data.startswith(b"HTTP/1.1 101"):
            data = data.partition(b"\r\n\r\n")[2]
        data = data.partition(b"\r\n\r\n")[2][len(body):]
    return out


Chunks = Union[bytes, Iterable[bytes]]


def exchange(port: int, request: Chunks, *, half_close: bool = False, pace_s: float = 0.0, timeout: float = 30.0,
             host: str = "127.0.0.1", stop_at_complete: bool = False) -> RawReply:
    """Send ``request`` (bytes, or an iterable of chunks sent ``pace_s`` apart), shut down the sending side
    when ``half_close``, then read until the server closes (or, with ``stop_at_complete``, until one whole
    response with a Content-Length is in). Sending stops as soon as the server has answered or closed (it
    may refuse a request before the client has finished sending it). Never waits past ``timeout``."""
    chunks = [request] if isinstance(request, (bytes, bytearray)) else request
    t0 = time.monotonic()
    deadline = t0 + timeout
    data = b""
    closed = False
    sent = 0
    with socket.create_connection((host, port), timeout=timeout) as s:
        s.setblocking(False)

        def pump(wait: float) -> bool:
            """Wait up to ``wait`` for the server, read once; True once it has said or done something."""
            nonlocal data, closed
            r, _, _ = select.select([s], [], [], max(0.0, min(wait, deadline - time.monotonic())))
            if not r:
                return bool(data) or closed
            try:
                chunk = s.recv(1 << 20)
            except BlockingIOError:
                return bool(data)
            except ConnectionResetError:
                chunk = b""
            if not chunk:
                closed = True
            data += chunk
            return True

        answered = False
        for chunk in chunks:
            view = memoryview(bytes(chunk))
            while view and not answered:
                try:
                    n = s.send(view)
                    sent += n
                    view = view[n:]
                except BlockingIOError:
                    answered = pump(0.05)
                except (BrokenPipeError, ConnectionResetError):
                    answered = True
                if time.monotonic() > deadline:
                    break
            if answered or time.monotonic() > deadline:
                break
            answered = pump(pace_s) if pace_s else pump(0.0)
            if answered:
                break
        if half_close and not answered:
            try:
                s.shutdown(socket.SHUT_WR)
            except OSError:
                pass
        while not closed and time.monotonic() < deadline:
            if stop_at_complete and parse_response(data)[3]:
                break
            pump(deadline - time.monotonic())
    status, headers, body, complete = parse_response(data)
    return RawReply(status, headers, body, round(time.monotonic() - t0, 3), closed,
                    timed_out=not closed and not (stop_at_complete and complete), sent=sent, raw=data)


def open_fds(pid: Optional[int] = None) -> int:
    """How many file descriptors process ``pid`` (default: this one) has open."""
    return len(os.listdir(f"/proc/{pid or os.getpid()}/fd"))


# ----------------------------------------------------------------------------------------------
# many slow clients at once (asyncio: hundreds of sockets, one thread)

SLOW_KINDS = ("silent", "trickle_head", "trickle_body")


@dataclass
class SlowResult:
    kind: str
    status: Optional[int]  # the answer, or None when closed without one
    code: Optional[str]
    held_s: float  # from connect to the server's answer / close
    closed: bool  # False: still open at the client's own limit


async def _slow_one(host: str, port: int, kind: str, pace_s: float, limit_s: float) -> SlowResult:
    t0 = time.monotonic()
    reader, writer = await asyncio.open_connection(host, port)
    data = b""
    closed = False

    async def read_all():
        nonlocal data, closed
        try:
            while True:
                chunk = await reader.read(65536)
                if not chunk:
                    closed = True
                    return
                data += chunk
        except (ConnectionError, OSError):
            closed = True

    async def trickle(payload: bytes):
        try:
            for i in range(len(payload)):
                writer.write(payload[i:i + 1])
                await writer.drain()
                await asyncio.sleep(pace_s)
        except (ConnectionError, OSError):
            pass

    reading = asyncio.create_task(read_all())
    sending = None
    if kind == "trickle_head":
        sending = asyncio.create_task(trickle(b"POST /v1/predict HTTP/1.1\r\nHost: slow\r\n" + b"X-Slow: " + b"a" * 10_000))
    elif kind == "trickle_body":
        head = b"POST /v1/predict HTTP/1.1\r\nHost: slow\r\nContent-Type: image/png\r\nContent-Length: 1000000\r\n\r\n"
        writer.write(head)
        sending = asyncio.create_task(trickle(b"\x89PNG" + b"\x00" * 100_000))
    try:
        await asyncio.wait_for(asyncio.shield(reading), limit_s)
    except asyncio.TimeoutError:
        pass
    held = time.monotonic() - t0
    if sending is not None:
        sending.cancel()
    reading.cancel()
    writer.close()
    status, _, body, _ = parse_response(data)
    code = None
    if status is not None:
        try:
            code = orjson.loads(body)["error"]["code"]
        except Exception:
            code = None
    return SlowResult(kind, status, code, round(held, 3), closed)


async def slow_clients(port: int, n: int, *, pace_s: float = 0.2, limit_s: float = 60.0,
                       host: str = "127.0.0.1", kinds: tuple[str, ...] = SLOW_KINDS) -> list[SlowResult]:
    """``n`` slow clients at once, the kinds in turn: ``silent`` (connects, sends nothing),
    ``trickle_head`` (one byte of a head every ``pace_s``, never finishing it), ``trickle_body`` (a complete
    head promising 1 MB, then one body byte every ``pace_s``). Each is timed until the server answers or
    closes it, and given up at ``limit_s``."""
    return list(await asyncio.gather(*(_slow_one(host, port, kinds[i % len(kinds)], pace_s, limit_s)
                                       for i in range(n))))


def slow_client_run(url: str, port: int, pid: int, n: int, *, pace_s: float = 0.2, limit_s: float = 90.0,
                    settle_s: float = 15.0) -> dict:
    """:func:`slow_clients` against the server at ``url`` / ``port`` (process ``pid``), while a probe asks
    ``/readyz`` every 100 ms: the results, the server's file descriptors before, at their peak and after
    (polled until back within 2 of before, at most ``settle_s``), and the probe's latencies."""
    from .readyz_probe import ReadyzProbe

    fds_before = open_fds(pid)
    fds_seen = [fds_before]
    t0 = time.monotonic()
    with ReadyzProbe(url, on_probe=lambda: fds_seen.append(open_fds(pid))) as probe:
        results = asyncio.run(slow_clients(port, n, pace_s=pace_s, limit_s=limit_s))
        wall = time.monotonic() - t0
    end = time.monotonic() + settle_s
    while open_fds(pid) > fds_before + 2 and time.monotonic() < end:
        time.sleep(0.05)
    held = sorted(r.held_s for r in results)
    outcome: dict = {}
    for r in results:
        key = f"{r.kind}: " + (f"{r.status} {r.code}" if r.status is not None else
                               "closed" if r.closed else "still open at the client's limit")
        outcome[key] = outcome.get(key, 0) + 1
    return {
        "clients": n, "pace_s": pace_s, "wall_s": round(wall, 2), "outcomes": outcome,
        "held_s": {"min": held[0], "p50": held[len(held) // 2], "max": held[-1]} if held else None,
        "still_open": sum(not r.closed for r in results),
        "fds": {"before": fds_before, "peak": max(fds_seen), "after": open_fds(pid)},
        "readyz_ms": probe.summary(),
        "results": results,
    }
