"""The compose topology without Docker: 2 real ``silica serve`` replicas behind a real nginx started
from deploy/nginx/nginx.conf.template (scripts/cluster.py). HTTP and WebSocket traffic reaches both
replicas; the corpus keeps its contract through the proxy; stopping a replica under load loses
nothing (SIGTERM) or only its own in-flight requests, which the SDK's retry lands on the other
replica (SIGKILL)."""

from __future__ import annotations

import re
import signal
import socket
import threading
import time
import uuid
from collections import Counter

import httpx
import orjson
import pytest

from silica_harness.corpus import H, W, check_response, frame, http_cases, jpeg, png, send_case
from silica_protocol import wire

from .conftest import five_xx

pytestmark = pytest.mark.nginx


def _entries(cluster, prefix: str) -> list[dict]:
    return [e for e in cluster.access_entries() if e["rid"].startswith(prefix)]


def _upgrades(cluster) -> list[dict]:
    return [e for e in cluster.access_entries() if e["request"].startswith("GET /v1/stream") and e["status"] == 101]


def _wait_in_rotation(cluster, node, timeout: float = 30.0) -> None:
    """Requests through nginx until one is answered by ``node``: nginx takes a replica it marked failed back
    only after its fail_timeout (2 s), and then only when a request is sent to it; a state, not a time."""
    tag = "back-" + uuid.uuid4().hex[:8]
    deadline = time.monotonic() + timeout
    with httpx.Client(base_url=cluster.url, timeout=10) as http:
        for i in range(10**6):
            http.get("/healthz", headers={"X-Request-ID": f"{tag}-{i}"})
            if any(node.addr in e["upstream"] and e["status"] == 200 for e in _entries(cluster, tag)):
                return
            assert time.monotonic() < deadline, f"nginx sent nothing to {node.name} for {timeout} s"
            time.sleep(0.05)


def test_http_reaches_both_replicas(cluster):
    tag = "http-" + uuid.uuid4().hex[:8]
    with httpx.Client(base_url=cluster.url, timeout=30) as http:
        for i in range(12):
            r = http.post("/v1/predict", files={"image": ("a.png", png(), "image/png")},
                          headers={"X-Request-ID": f"{tag}-{i}"})
            assert r.status_code == 200, r.text
            assert r.headers["x-request-id"] == f"{tag}-{i}"  # one id end to end, through nginx
            assert r.json()["outputs"]["mask"]["shape"] == [H, W]
        assert http.get("/readyz").status_code == 200
    served = Counter(e["upstream"] for e in _entries(cluster, tag) if e["status"] == 200)
    assert set(served) == set(cluster.by_addr()), served
    assert sum(served.values()) == 12


def test_websocket_upgrade_through_nginx_reaches_both_replicas(cluster):
    from websockets.sync.client import connect

    sessions = []
    upgrades_before = len(_upgrades(cluster))
    for s in range(4):
        with connect(cluster.ws_url, open_timeout=10, close_timeout=5, max_size=2**24) as ws:
            ws.send(orjson.dumps({"outputs": ["mask", "disparity"], "deadline_ms": 30000}).decode())
            ready = orjson.loads(ws.recv(timeout=10))
            assert ready["type"] == "ready", ready
            sessions.append(ready["session_id"])
            for seq in range(3):
                ws.send(frame(jpeg(), seq=seq))
                head, blobs = wire.unpack(ws.recv(timeout=30))
                assert head["type"] == "result" and head["seq"] == seq
                assert head["outputs"]["mask"]["shape"] == [H, W]
            ws.send('{"type": "ping"}')
            assert orjson.loads(ws.recv(timeout=10))["type"] == "pong"
    # nginx writes the 101 line when the tunnel closes: wait for the four sessions' lines, not for a time
    deadline = time.monotonic() + 30
    while len(upgrades := _upgrades(cluster)) < upgrades_before + 4:
        assert time.monotonic() < deadline, f"{len(upgrades) - upgrades_before} of 4 upgrade lines logged"
        time.sleep(0.02)
    assert set(e["upstream"] for e in upgrades[-4:]) == set(cluster.by_addr())
    # each replica counted its own sessions' frames
    for node in cluster.nodes:
        text = httpx.get(node.url + "/metrics").text
        m = re.search(r'^silica_stream_frames_total\{outcome="result"\} ([0-9.]+)$', text, re.M)
        assert m and float(m.group(1)) >= 3, node.name


def test_corpus_through_nginx_keeps_the_contract(cluster):
    """Every HTTP corpus case through the proxy: the same 4xx + JSON error (oversize bodies are now
    refused by nginx itself, in the service's JSON format), 200s intact, zero 5xx anywhere."""
    cases = [c for c in http_cases() if not c.settings]  # the cluster's replicas run with the default settings
    before = {n.name: five_xx(httpx.get(n.url + "/metrics").text) for n in cluster.nodes}
    failures = {}
    tag = "corpus-" + uuid.uuid4().hex[:8]
    with httpx.Client(base_url=cluster.url, timeout=60) as http:
        for i, case in enumerate(cases):
            case.headers = {**case.headers, "X-Request-ID": f"{tag}-{i}"}
            problems = check_response(case, send_case(http, case))
            if problems:
                failures[case.name] = problems
    assert not failures, failures
    assert not [e for e in _entries(cluster, tag) if e["status"] >= 500]
    for node in cluster.nodes:
        assert five_xx(httpx.get(node.url + "/metrics").text) == before[node.name], node.name


def test_a_key_in_the_query_string_is_not_in_nginx_access_log(cluster):
    """nginx logs the request line with its query string: the template's map writes `api_key` values as
    `[redacted]` (the replicas' uvicorn logs do the same: tests/reliability/test_limits.py)."""
    tag = "redact-" + uuid.uuid4().hex[:8]
    httpx.get(cluster.url + f"/v1/info?api_key=k3y-{tag}&x=1", headers={"X-Request-ID": tag})
    deadline = time.monotonic() + 10
    while not (lines := [ln for ln in cluster.access_log.read_text().splitlines() if tag in ln]) and \
            time.monotonic() < deadline:
        time.sleep(0.1)
    assert lines and all(f"k3y-{tag}" not in ln for ln in lines), lines
    assert "/v1/info?api_key=[redacted]&x=1" in lines[0], lines


def _raw_http(port: int, request: bytes, timeout: float = 5.0) -> tuple[int, dict, bytes]:
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall(request)
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        head, _, body = data.partition(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split()[1])
        headers = {k.strip().lower(): v.strip() for k, v in (ln.split(":", 1) for ln in lines[1:] if ":" in ln)}
        n = int(headers.get("content-length", 0))
        while len(body) < n:
            chunk = s.recv(65536)
            if not chunk:
                break
            body += chunk
        return status, headers, body


MALFORMED_UPGRADES = {
    "no_sec_websocket_key": b"GET /v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                            b"Sec-WebSocket-Version: 13\r\n\r\n",
    "bad_websocket_version": b"GET /v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                             b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 99\r\n\r\n",
    "bad_websocket_key": b"GET /v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                         b"Sec-WebSocket-Key: short\r\nSec-WebSocket-Version: 13\r\n\r\n",
    "plain_get_on_stream": b"GET /v1/stream HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
    "upgrade_on_predict": b"GET /v1/predict HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                          b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n",
    "upgrade_on_unknown_path": b"GET /v1/nothing HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n"
                               b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                               b"Sec-WebSocket-Version: 13\r\n\r\n",
}
#: handshakes the app itself answers (a WebSocket denial response): a 404 JSON error from the replica too
APP_ANSWERED = ("upgrade_on_predict", "upgrade_on_unknown_path")


@pytest.mark.parametrize("name", sorted(MALFORMED_UPGRADES))
def test_malformed_websocket_handshake_is_a_4xx(cluster, name):
    """Straight at a replica: a 4xx, never a 5xx or a hang (for a handshake the WebSocket library refuses,
    the body is its own text/plain: the app never runs; a handshake on a path without a WebSocket endpoint
    is the app's 404 JSON error). Through nginx: the same 4xx as a JSON error document."""
    status, headers, body = _raw_http(cluster.nodes[0].port, MALFORMED_UPGRADES[name])
    assert 400 <= status < 500, (name, status, body[:200])
    if name in APP_ANSWERED:
        assert status == 404 and orjson.loads(body)["error"]["code"] == "not_found", (name, status, body[:200])
    status, headers, body = _raw_http(cluster.port, MALFORMED_UPGRADES[name])
    assert 400 <= status < 500, (name, status, body[:200])
    assert headers["content-type"].startswith("application/json"), (name, headers, body[:200])
    err = orjson.loads(body)["error"]
    assert err["code"] in ("bad_handshake", "not_found") and err["request_id"], err


# --- stopping a replica under load (these run last: they stop r1) ---------------------------------


def _load(cluster, seconds_before: float, stop_action, seconds_after: float, threads: int = 4):
    """``threads`` SDK clients (retries on) hammer nginx; ``stop_action()`` runs mid-way."""
    from silica_client import RetryPolicy, SilicaClient

    results, errors = [], []
    stop = threading.Event()
    image = jpeg(240, 320)

    def worker(k: int):
        with SilicaClient(cluster.url, retry=RetryPolicy(max_retries=6, backoff_base=0.05), timeout=30,
                          response_format="json") as c:
            i = 0
            while not stop.is_set():
                fid = f"w{k}-{i}"
                try:
                    r = c.predict(image, frame_id=fid, outputs=["mask"])
                    results.append((fid, r.frame.frame_id, r.attempts, r.mask.shape))
                except Exception as exc:  # counted, never swallowed: the test asserts there are none
                    errors.append((fid, repr(exc)))
                i += 1

    pool = [threading.Thread(target=worker, args=(k,), daemon=True) for k in range(threads)]
    for t in pool:
        t.start()
    time.sleep(seconds_before)
    info = stop_action()
    time.sleep(seconds_after)
    stop.set()
    for t in pool:
        t.join(60)
    return results, errors, info


def test_sigterm_one_replica_under_load_loses_nothing(cluster):
    r1 = cluster.nodes[1]
    start_lines = len(cluster.access_entries())

    def stop():
        t0 = time.monotonic()
        code = cluster.stop_replica(r1, signal.SIGTERM, timeout=30)
        return code, time.monotonic() - t0

    results, errors, (code, exit_s) = _load(cluster, 2.0, stop, 2.0)
    assert not errors, errors[:5]
    assert all(fid == echoed and shape == (240, 320) for fid, echoed, _, shape in results)
    assert code == 0 and exit_s < 15 + 5, (code, exit_s, r1.log()[-2000:])
    entries = cluster.access_entries()[start_lines:]
    on_r1 = Counter(e["status"] for e in entries if r1.addr in e["upstream"] and "/v1/predict" in e["request"])
    # r1 answered what it accepted (200) or refused it at the door while draining (503 shutting_down,
    # never computed, retried by the SDK); nginx never saw it die under a request (its 503 = ustatus 502)
    died_under = [e for e in entries if r1.addr in e["upstream"] and "502" in e["ustatus"]]
    assert on_r1[200] > 0 and not died_under, (on_r1, died_under[:3])
    retried = sum(a > 1 for _, _, a, _ in results)
    print(f"\nSIGTERM r1 under load: {len(results)} requests, 0 errors, {retried} retried by the SDK, "
          f"r1 statuses {dict(on_r1)}, exit {code} after {exit_s:.2f} s")
    cluster.restart(r1)
    _wait_in_rotation(cluster, r1)  # the next test kills r1 while it serves


def test_sigkill_one_replica_under_load_only_its_in_flight_fail_and_are_retried(cluster):
    r1 = cluster.nodes[1]
    start_lines = len(cluster.access_entries())
    results, errors, _ = _load(cluster, 2.0, lambda: cluster.stop_replica(r1, signal.SIGKILL), 2.0)
    assert not errors, errors[:5]  # the SDK's retry landed every failed one on r0
    assert all(fid == echoed for fid, echoed, _, _ in results)
    entries = cluster.access_entries()[start_lines:]
    lost = [e for e in entries if "/v1/predict" in e["request"] and e["status"] == 503
            and r1.addr in e["upstream"].split(",")[0] and "502" in e["ustatus"]]
    # only what r1 had in flight (at most one request per client thread) got the proxy's clear error
    assert len(lost) <= 4, lost
    for e in lost:
        assert e["status"] == 503  # upstream_unavailable JSON + Retry-After (nginx error_page)
    assert sum(a > 1 for _, _, a, _ in results) >= len(lost)
    served_r1 = sum(1 for e in entries if r1.addr in e["upstream"] and e["status"] == 200)
    print(f"\nSIGKILL r1 under load: {len(results)} requests, 0 errors, r1 served {served_r1} before dying, "
          f"{len(lost)} in flight on r1 got 503 upstream_unavailable and were retried on r0")
