"""The hostile-input corpus against the real app: every broken input gets its 4xx and a JSON error,
valid-but-unusual ones get 200 at the right size, nothing gets a 5xx, and the service still answers
correctly afterwards."""

from __future__ import annotations

import dataclasses
import time

import orjson
import pytest
from starlette.testclient import WebSocketDenialResponse
from starlette.websockets import WebSocketDisconnect

from silica_harness.corpus import H, W, check_response, frame, http_cases, png, send_case, ws_cases

from .conftest import five_xx

HTTP_CASES = http_cases()
WS_CASES = ws_cases()


def test_corpus_is_large_enough():
    hostile = [c for c in HTTP_CASES if not c.valid]
    assert len(hostile) + len(WS_CASES) >= 30
    assert sum(c.valid for c in HTTP_CASES) >= 4


@pytest.mark.parametrize("case", HTTP_CASES, ids=lambda c: c.name)
def test_http_case(client, case):
    if case.max_s is not None and case.files is not None:
        case.files()  # built (and cached) before the clock starts: only the answer is timed
    t0 = time.perf_counter()
    resp = send_case(client, case)
    took = time.perf_counter() - t0
    assert not check_response(case, resp), check_response(case, resp)
    if case.max_s is not None:  # refused before the work: a CPU bound (generous for a loaded 2-core machine)
        assert took < case.max_s, (case.name, took)


def _recv_json(ws):
    msg = ws.receive()
    assert msg["type"] == "websocket.send" and msg.get("text") is not None, msg
    return orjson.loads(msg["text"])


@pytest.mark.parametrize("case", WS_CASES, ids=lambda c: c.name)
def test_ws_case(client, case):
    if case.own_origin:  # the TestClient's requests go to Host: testserver
        case = dataclasses.replace(case, headers={**case.headers, "Origin": "http://testserver"})
    if case.denied is not None:  # the handshake is refused before the socket is accepted, as JSON
        with pytest.raises(WebSocketDenialResponse) as denied:
            with client.websocket_connect("/v1/stream", headers=case.headers):
                pass
        assert denied.value.status_code == case.denied, denied.value
        assert denied.value.json()["error"]["code"] in case.codes, denied.value.json()
        return
    with client.websocket_connect("/v1/stream", headers=case.headers) as ws:
        if isinstance(case.config, bytes):
            ws.send_bytes(case.config)
        else:
            ws.send_text(case.config)
        first = _recv_json(ws)
        if case.then is None:  # the config itself is refused, then the socket closes
            assert first["type"] == "error" and first["error"]["code"] in case.codes, first
            assert first["error"]["retryable"] is False, first  # a bad config: reconnecting will not help
            with pytest.raises(WebSocketDisconnect) as closed:
                ws.receive_text()
            assert closed.value.code in (1008, 1003, 1011) and closed.value.code != 1011
            return
        assert first["type"] == "ready", first
        bad = case.then()  # built before the clock starts
        t0 = time.perf_counter()
        ws.send_bytes(bad) if isinstance(bad, bytes) else ws.send_text(bad)
        reply = _recv_json(ws)
        if case.max_s is not None:
            assert time.perf_counter() - t0 < case.max_s, (case.name, time.perf_counter() - t0)
        assert reply["type"] == "error" and reply["error"]["code"] in case.codes, reply
        assert set(reply["frame"]) == {"seq", "frame_id", "stamp"}, reply  # tagged, null when not a frame at all
        assert reply["error"]["retryable"] is False, reply
        # the session survives: a heartbeat and a good frame still work
        ws.send_text('{"type": "ping"}')
        assert _recv_json(ws)["type"] == "pong"
        ws.send_bytes(frame(png(), seq=42))
        msg = ws.receive()
        assert msg.get("bytes") is not None, msg
        from silica_protocol import wire

        head, blobs = wire.unpack(msg["bytes"])
        assert head["type"] == "result" and head["seq"] == 42 and head["outputs"]["mask"]["shape"] == [H, W]


def test_no_5xx_and_still_correct_after_the_corpus(client):
    """Runs after the parametrised cases in this module (same app): zero 5xx counted by the service
    itself, and a normal request is still answered correctly."""
    for case in HTTP_CASES:  # the whole corpus once more in one go, against the same process
        send_case(client, case)
    assert five_xx(client.get("/metrics").text) == 0
    assert client.get("/readyz").status_code == 200
    r = client.post("/v1/predict", files={"image": ("a.png", png(), "image/png")})
    assert r.status_code == 200
    doc = r.json()
    assert doc["image"] == {"height": H, "width": W}
    assert doc["outputs"]["mask"]["shape"] == [H, W] and doc["outputs"]["disparity"]["shape"] == [H, W]
