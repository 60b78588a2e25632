"""WS /v1/stream through the real app: config, frames, latest-wins, deadlines, heartbeats, close."""

from __future__ import annotations

import time

import numpy as np
import orjson
import pytest
from fastapi.testclient import TestClient
from service_helpers import ProxyPipeline, make_settings, wait_ready
from starlette.websockets import WebSocketDisconnect

from app.main import create_app
from silica_core import wire


def frame(seq, image, depth=None, **extra):
    blobs = {"image": image}
    if depth is not None:
        blobs["depth"] = depth
    return wire.pack({"seq": seq, "frame_id": f"f{seq}", "stamp": 1000.0 + seq, **extra}, blobs, magic=wire.FRAME_MAGIC)


def receive(ws) -> dict:
    """One reply as a dict: a result's header (with decoded arrays under ``arrays``) or a status."""
    msg = ws.receive()
    if msg.get("bytes") is not None:
        header, blobs = wire.unpack(msg["bytes"], magic=wire.RESULT_MAGIC)
        header["arrays"] = wire.decode_outputs(header, blobs)
        return header
    if msg.get("text") is not None:
        return orjson.loads(msg["text"])
    raise AssertionError(f"unexpected message {msg}")


def start(ws, **config) -> dict:
    ws.send_text(orjson.dumps(config).decode())
    ready = receive(ws)
    assert ready["type"] == "ready", ready
    return ready


def test_session_result_echoes_frame_and_carries_outputs(client, small_jpeg, small_depth_png):
    with client.websocket_connect("/v1/stream") as ws:
        ready = start(ws, outputs=["mask", "fused_depth"], formats={"mask": "rle"}, depth_scale=1000, deadline_ms=5000,
                      intrinsics=[200, 200, 80, 60])
        assert ready["session_id"].startswith("ws-") and ready["config"]["formats"] == {"mask": "rle"}
        assert ready["config"]["deadline_ms"] == 5000 and ready["config"]["intrinsics"] == [200, 200, 80, 60]
        ws.send_bytes(frame(7, small_jpeg, small_depth_png))
        r = receive(ws)
        assert r["type"] == "result" and (r["seq"], r["frame_id"], r["stamp"]) == (7, "f7", 1007.0)
        assert r["outputs"]["mask"]["encoding"] == "rle" and r["arrays"]["mask"].shape == (120, 160)
        assert r["arrays"]["fused_depth"].dtype == np.float32 and r["image"] == {"height": 120, "width": 160}
        assert set(r["timings_ms"]) >= {"queue", "compute", "encode"} and r["alignment"] is not None


def test_default_outputs_follow_each_frame(client, small_jpeg, small_depth_png):
    with client.websocket_connect("/v1/stream") as ws:
        start(ws)
        ws.send_bytes(frame(1, small_jpeg))
        assert set(receive(ws)["outputs"]) == {"mask", "disparity"}
        ws.send_bytes(frame(2, small_jpeg, small_depth_png))
        assert set(receive(ws)["outputs"]) == {"mask", "disparity", "fused_depth"}


def test_ping_pong_and_bad_messages_keep_the_session(client, small_jpeg):
    with client.websocket_connect("/v1/stream") as ws:
        start(ws)
        ws.send_text('{"type": "ping", "id": 3}')
        pong = receive(ws)
        assert pong["type"] == "pong" and pong["id"] == 3 and abs(pong["t"] - time.time()) < 60
        ws.send_text("not json")
        assert receive(ws)["error"]["code"] == "bad_request"
        ws.send_bytes(b"SLC1 wrong magic")
        err = receive(ws)
        assert err["type"] == "error" and err["error"]["code"] == "bad_frame"
        ws.send_bytes(frame(4, b"garbage"))
        err = receive(ws)
        assert err["type"] == "error" and err["seq"] == 4 and err["error"]["code"] == "unsupported_format"
        ws.send_bytes(wire.pack({"seq": 5}, {}, magic=wire.FRAME_MAGIC))
        assert receive(ws)["error"]["code"] == "bad_frame"
        ws.send_bytes(frame(6, small_jpeg))  # still alive
        assert receive(ws)["type"] == "result"


def test_metric_outputs_without_depth_are_a_frame_error(client, small_jpeg):
    with client.websocket_connect("/v1/stream") as ws:
        start(ws, outputs=["fused_depth"])
        ws.send_bytes(frame(1, small_jpeg))
        r = receive(ws)
        assert r["type"] == "error" and r["error"]["code"] == "depth_required" and r["seq"] == 1


@pytest.mark.parametrize("config,code", [
    ({"outputs": ["normals"]}, "bad_outputs"),
    ({"outputs": ["points"]}, "intrinsics_required"),
    ({"deadline_ms": -1}, "bad_timeout"),
    ({"depth_scale": "x"}, "bad_depth_scale"),
    ({"intrinsics": [1, 2]}, "bad_intrinsics"),
    ({"surprise": 1}, "bad_config"),
    ({"type": "frame"}, "bad_config"),
])
def test_bad_config_is_refused_and_closed(client, config, code):
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_text(orjson.dumps(config).decode())
        err = receive(ws)
        assert err["type"] == "error" and err["error"]["code"] == code
        with pytest.raises(WebSocketDisconnect) as info:
            ws.receive_text()
        assert info.value.code == 1008


def test_binary_before_config_is_refused(client, small_jpeg):
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_bytes(frame(1, small_jpeg))
        assert receive(ws)["error"]["code"] == "bad_config"


@pytest.fixture
def slow_client(small_pipeline):
    proxy = ProxyPipeline(small_pipeline, delay=0.4)
    with TestClient(create_app(make_settings(max_batch_size=1), pipeline=proxy)) as c:
        wait_ready(c)
        c.proxy = proxy
        yield c


def test_latest_frame_wins_and_every_frame_is_answered_once(slow_client, small_jpeg):
    with slow_client.websocket_connect("/v1/stream") as ws:
        start(ws, deadline_ms=10_000)
        for seq in range(6):
            ws.send_bytes(frame(seq, small_jpeg))
        replies = {}
        while len(replies) < 6:
            r = receive(ws)
            assert r["seq"] not in replies, f"frame {r['seq']} answered twice"
            replies[r["seq"]] = r["type"]
        assert replies[5] == "result"  # the newest is always computed
        assert list(replies.values()).count("superseded") >= 3, replies
        assert set(replies.values()) <= {"result", "superseded"}
        assert len(slow_client.proxy.calls) <= 3  # stale frames never reached the model
    text = slow_client.get("/metrics").text
    assert "silica_superseded_total" in text and 'silica_stream_frames_total{outcome="superseded"}' in text


def test_frame_past_its_deadline_is_expired_not_computed(slow_client, small_jpeg):
    other = slow_client.websocket_connect("/v1/stream")
    with other as busy, slow_client.websocket_connect("/v1/stream") as ws:
        start(busy, deadline_ms=10_000)
        start(ws, deadline_ms=150)
        busy.send_bytes(frame(100, small_jpeg))  # holds the model for 0.4 s
        time.sleep(0.1)
        calls_before = len(slow_client.proxy.calls)
        ws.send_bytes(frame(1, small_jpeg))
        r = receive(ws)
        assert r["type"] == "expired" and r["seq"] == 1
        assert receive(busy)["type"] == "result"
        assert len(slow_client.proxy.calls) == calls_before
    assert "silica_expired_total 1.0" in slow_client.get("/metrics").text


def test_two_streams_both_progress(slow_client, small_jpeg):
    with slow_client.websocket_connect("/v1/stream") as a, slow_client.websocket_connect("/v1/stream") as b:
        start(a)
        start(b)
        for seq in range(3):
            a.send_bytes(frame(seq, small_jpeg))
            b.send_bytes(frame(seq, small_jpeg))
        got = {"a": [], "b": []}
        for name, ws in (("a", a), ("b", b)):
            while len(got[name]) < 3:
                got[name].append(receive(ws)["type"])
        assert "result" in got["a"] and "result" in got["b"]


def test_closing_the_socket_cancels_queued_frames(slow_client, small_jpeg):
    with slow_client.websocket_connect("/v1/stream") as busy:
        start(busy)
        busy.send_bytes(frame(0, small_jpeg))  # occupies the model
        time.sleep(0.1)
        with slow_client.websocket_connect("/v1/stream") as ws:
            start(ws)
            ws.send_bytes(frame(1, small_jpeg))
            time.sleep(0.1)  # decoded and queued behind the busy frame
        time.sleep(0.1)
        assert receive(busy)["type"] == "result"
    time.sleep(0.5)
    text = slow_client.get("/metrics").text
    assert "silica_cancelled_total 1.0" in text
    assert len(slow_client.proxy.calls) == 1 + 0  # the cancelled frame never reached the model


def test_stream_needs_the_api_key_when_configured(small_pipeline, small_jpeg):
    with TestClient(create_app(make_settings(api_keys="s3cret"), pipeline=small_pipeline)) as c:
        wait_ready(c)
        with c.websocket_connect("/v1/stream") as ws:
            assert receive(ws)["error"]["code"] == "unauthorized"
        with c.websocket_connect("/v1/stream", headers={"Authorization": "Bearer s3cret"}) as ws:
            start(ws)
            ws.send_bytes(frame(1, small_jpeg))
            assert receive(ws)["type"] == "result"
        with c.websocket_connect("/v1/stream?api_key=s3cret") as ws:
            start(ws)


def test_stream_limit(small_pipeline):
    with TestClient(create_app(make_settings(max_streams=1), pipeline=small_pipeline)) as c:
        wait_ready(c)
        with c.websocket_connect("/v1/stream") as first:
            start(first)
            with c.websocket_connect("/v1/stream") as second:
                assert receive(second)["error"]["code"] == "too_many_streams"


def test_drain_answers_the_frame_in_flight_then_closes_1012(small_pipeline, small_jpeg):
    proxy = ProxyPipeline(small_pipeline, delay=0.3)
    app = create_app(make_settings(max_batch_size=1), pipeline=proxy)
    with TestClient(app) as c:
        wait_ready(c)
        with c.websocket_connect("/v1/stream") as ws:
            start(ws)
            ws.send_bytes(frame(1, small_jpeg))
            time.sleep(0.1)
            c.portal.call(app.state.runtime.begin_drain)
            assert receive(ws)["type"] == "result"
            assert receive(ws)["error"]["code"] == "shutting_down"
            with pytest.raises(WebSocketDisconnect) as info:
                ws.receive_text()
            assert info.value.code == 1012
        assert c.get("/readyz").status_code == 503
        with c.websocket_connect("/v1/stream") as ws:
            assert receive(ws)["error"]["code"] == "shutting_down"
