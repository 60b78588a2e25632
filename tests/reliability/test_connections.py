"""The connection layer (app/http/connection.py) on a real uvicorn, with both of uvicorn's HTTP/1.1 parsers
(httptools and h11), over raw sockets: every raw-socket case of the corpus (half-closed requests
answered, heads and bodies that never finish answered 408 or closed at their timeout, oversized heads
431, malformed framing a JSON 400, WebSocket handshakes on unknown paths a JSON 404), the keep-alive
timeout, the connection cap, and many slow clients at once against a real ``silica serve``: each answered
or closed within its timeout + slack, file descriptors back down, /readyz fast throughout."""

from __future__ import annotations

import logging
import socket
import time

import pytest

from silica_harness.corpus import RAW_SETTINGS, check_raw, http_head, raw_cases
from silica_harness.loopback import LoopbackServer as Loopback
from silica_harness.rawhttp import exchange, slow_client_run

from .conftest import make_app

PARSERS = ("httptools", "h11")
RAW_CASES = raw_cases()
#: on a loaded 2-core machine, what an answer may take beyond its timeout
SLACK_S = 6.0


@pytest.fixture(scope="module", params=PARSERS)
def served(request, small_pipeline):
    with Loopback(make_app(small_pipeline, http_parser=request.param, **RAW_SETTINGS)) as srv:
        srv.parser = request.param
        yield srv


def _count(srv, name: str, labels: str) -> float:
    return srv.metric(name, labels)


RAW_SEEN: dict = {}


@pytest.fixture(scope="module")
def raw_seen():
    """(parser, status) -> count over the raw cases, printed once the module's cases are done."""
    yield RAW_SEEN
    if RAW_SEEN:
        assert not [k for k in RAW_SEEN if k[1] is not None and k[1] >= 500], RAW_SEEN
        print(f"\nraw corpus: {len(RAW_CASES)} raw-socket cases x {len(PARSERS)} parsers, answers "
              f"{dict(sorted(RAW_SEEN.items(), key=str))}, 0 5xx")


@pytest.mark.parametrize("case", RAW_CASES, ids=lambda c: c.name)
def test_raw_case(served, case, raw_seen, caplog):
    before_499 = _count(served, "silica_requests_total", '{route="/v1/predict",method="POST",status="499"}')
    with caplog.at_level(logging.ERROR):
        reply = exchange(served.port, case.request(), half_close=case.half_close, pace_s=case.pace_s,
                         timeout=RAW_SETTINGS.get(case.waits_for, 0) + SLACK_S + 10)
        time.sleep(0.05)  # (what the server logs after its answer, e.g. a write after the stream's end)
    problems = check_raw(case, reply, slack_s=SLACK_S)
    problems += [f"logged: {r.getMessage()[:200]}" for r in caplog.records if r.levelno >= logging.ERROR]
    raw_seen[(served.parser, reply.status)] = raw_seen.get((served.parser, reply.status), 0) + 1
    assert not problems, (served.parser, case.name, problems)
    if case.expect == 200 and "predict" in case.name:
        doc = reply.json()
        assert doc["outputs"]["mask"]["shape"] and doc["request_id"], doc
        assert reply.closed  # closed once the answer is written: the client can send nothing more
        assert _count(served, "silica_requests_total",
                      '{route="/v1/predict",method="POST",status="499"}') == before_499  # not counted as gone


def test_half_closed_keepalive_client_gets_every_pipelined_answer(served):
    """Two requests in one write, then a half-close: both answered, in order, then the close."""
    two = http_head("GET", "/healthz") + http_head("GET", "/readyz")
    reply = exchange(served.port, two, half_close=True, timeout=20)
    assert reply.closed and reply.raw.count(b"HTTP/1.1 200 OK") == 2, reply.raw[:600]
    assert reply.raw.index(b'"alive"') < reply.raw.index(b'"ready"'), reply.raw[:600]
    assert reply.elapsed_s < SLACK_S, reply  # closed after the second answer, not by a timeout


def test_idle_keepalive_connection_is_closed(served):
    limit = RAW_SETTINGS["keepalive_timeout_s"]
    with socket.create_connection(("127.0.0.1", served.port), timeout=limit + SLACK_S + 5) as s:
        s.sendall(http_head("GET", "/healthz"))
        data = b""
        while b'"alive"' not in data:
            chunk = s.recv(65536)
            assert chunk, data
            data += chunk
        t0 = time.monotonic()
        assert s.recv(65536) == b""  # the server closes the idle connection
        idle = time.monotonic() - t0
    assert limit * 0.8 <= idle <= limit + SLACK_S, idle


def test_next_request_on_a_kept_alive_connection_has_its_own_head_timeout(served):
    limit = RAW_SETTINGS["header_timeout_s"]
    with socket.create_connection(("127.0.0.1", served.port), timeout=limit + SLACK_S + 5) as s:
        s.sendall(http_head("GET", "/healthz"))
        data = b""
        while b'"alive"' not in data:
            data += s.recv(65536)
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # the next head, never finished
        t0 = time.monotonic()
        rest = b""
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            rest += chunk
        took = time.monotonic() - t0
    assert rest.startswith(b"HTTP/1.1 408") and b'"request_timeout"' in rest, rest[:300]
    assert limit * 0.9 <= took <= limit + SLACK_S, took


def test_connection_cap_refuses_at_once_and_recovers(small_pipeline):
    cap = 8
    with Loopback(make_app(small_pipeline, max_connections=cap, **RAW_SETTINGS)) as srv:
        held = []
        try:
            for _ in range(cap):
                s = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
                held.append(s)
            # the server counts a connection once its event loop has accepted it: wait until it holds all
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                extra = exchange(srv.port, http_head("GET", "/healthz"), timeout=10)
                if extra.status == 503:
                    break
                time.sleep(0.05)
            assert extra.status == 503 and extra.error_code == "too_many_connections", extra
            assert extra.headers.get("retry-after") and extra.json()["error"]["retryable"] is True
            assert extra.elapsed_s < 2.0 and extra.closed, extra
        finally:
            for s in held:
                s.close()
        deadline = time.monotonic() + 10
        while True:  # the held ones are gone: new connections are served again
            r = exchange(srv.port, http_head("GET", "/healthz", {"Connection": "close"}), timeout=10)
            if r.status == 200 or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert r.status == 200, r


N_SLOW = 48


def test_slow_clients_are_answered_or_closed_and_readyz_stays_fast():
    """48 slow clients at once (16 silent, 16 trickling a head, 16 trickling a body) against a real
    ``silica serve``: each is answered 408 or closed within its timeout + slack, the server's file
    descriptors come back down, and /readyz answers fast meanwhile."""
    from silica_harness.cluster import Cluster

    header_s, body_s = 3.0, 3.0
    env = {"SILICA_HEADER_TIMEOUT_S": str(header_s), "SILICA_BODY_TIMEOUT_S": str(body_s)}
    with Cluster(replicas=1, with_nginx=False, env=env) as c:
        node = c.nodes[0]
        run = slow_client_run(node.url, node.port, node.proc.pid, N_SLOW, pace_s=0.2,
                              limit_s=max(header_s, body_s) + 30)
    limit = {"silent": header_s, "trickle_head": header_s, "trickle_body": body_s}
    results = run["results"]
    late = [r for r in results if not r.closed or r.held_s > limit[r.kind] + SLACK_S]
    assert not late, late[:5]
    for r in results:
        if r.kind == "silent":
            assert r.status is None, r  # nothing to answer: closed
        else:
            assert r.status == 408 and r.code == "request_timeout", r
        assert r.held_s >= limit[r.kind] * 0.9, r
    fds = run["fds"]
    assert fds["after"] <= fds["before"] + 2, fds
    assert fds["peak"] >= fds["before"] + N_SLOW // 2, fds  # they really were held open at once
    assert run["readyz_ms"]["probes"] and run["readyz_ms"]["not_200"] == 0, run["readyz_ms"]
    assert run["readyz_ms"]["max"] < 1000, run["readyz_ms"]
    print(f"\nslow clients: {N_SLOW} ({', '.join(f'{k} {sum(r.kind == k for r in results)}' for k in limit)}) held "
          f"{run['held_s']['min']:.2f}-{run['held_s']['max']:.2f} s (timeouts {header_s:g}/{body_s:g} s), all "
          f"answered 408 or closed; server fds {fds['before']} -> {fds['peak']} -> {fds['after']}; /readyz max "
          f"{run['readyz_ms']['max']:.0f} ms over {run['readyz_ms']['probes']} probes")


@pytest.mark.parametrize("parser", PARSERS)
def test_a_client_that_closed_its_socket_is_still_seen_gone(small_pipeline, parser):
    """A full close sends the same FIN as a half-close; the 100 Continue probe tells them apart: the closed
    client's queued frame is dropped (never computed), the half-closed one's is answered."""
    from concurrent.futures import ThreadPoolExecutor

    from silica_harness.corpus import _multipart_request
    from silica_harness.pipeline_proxy import ProxyPipeline

    pipe = ProxyPipeline(small_pipeline, delay=1.5)  # each model call takes 1.5 s: the next frame queues
    with Loopback(make_app(pipe, http_parser=parser, max_batch_size=1, **RAW_SETTINGS)) as srv:
        with ThreadPoolExecutor(2) as pool:
            busy = pool.submit(exchange, srv.port, _multipart_request(), half_close=True, timeout=60)
            assert srv.wait_metric("silica_batch_running", 1) >= 1
            before = srv.metric("silica_cancelled_total")
            s = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
            s.sendall(_multipart_request())
            assert srv.wait_metric("silica_queue_depth", 1) >= 1
            s.close()  # gone, not half-closed
            assert srv.wait_metric("silica_cancelled_total", before + 1, timeout=10) >= before + 1
            assert busy.result().status == 200  # the half-closed one got its answer meanwhile
        assert len(pipe.calls) == 1, pipe.calls  # the vanished client's frame was never computed
