"""WS /v1/stream through the real app: config, frames, latest-wins, deadlines, heartbeats, close."""

from __future__ import annotations

import time

import numpy as np
import orjson
import pytest
from expected_depth import K, check, glass_scene, npy_bytes
from fastapi.testclient import TestClient
from service_helpers import ProxyPipeline, make_settings, metric, wait_ready, wait_until
from starlette.websockets import WebSocketDisconnect

from app.main import create_app
from silica_protocol import wire
from silica_protocol.wire import codecs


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


@pytest.mark.parametrize("fusion", ["replace", "fill"])
def test_stream_depth_and_points_inside_glass_match_an_independent_fit(client, fusion):
    """Through the stream, the same metric answer as over HTTP: alignment, aligned and fused depth and the
    point cloud equal numpy's least squares and the pinhole model from the returned map and mask."""
    rgb, sensor = glass_scene()
    with client.websocket_connect("/v1/stream") as ws:
        start(ws, outputs=["mask", "depth_map", "aligned_depth", "fused_depth", "points"], intrinsics=list(K),
              formats={"depth_map": "f32.zst", "aligned_depth": "f32.zst", "fused_depth": "f32.zst"}, fusion=fusion)
        ws.send_bytes(frame(3, codecs.encode_png_rgb(rgb), npy_bytes(sensor)))
        r = receive(ws)
    assert r["type"] == "result" and r["frame"] == {"seq": 3, "frame_id": "f3", "stamp": 1003.0}, r
    check(r["alignment"], r["fusion"], r["arrays"], sensor, mode=fusion)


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
        # the SDK's auto uplink probes the link with a padded ping (silica_client.stream.PROBE_ID): a small pong
        ws.send_text('{"type": "ping", "id": "uplink-probe", "pad": "%s"}' % ("0" * 160_000))
        pong = receive(ws)
        assert pong["type"] == "pong" and pong["id"] == "uplink-probe" and "pad" not in pong
        ws.send_text("not json")
        err = receive(ws)  # not a frame at all: bad_frame with null frame tags (docs/api.md)
        assert err["error"]["code"] == "bad_frame" and err["frame"]["seq"] is None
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
def gated_client(small_pipeline):
    """The app with one frame per model call and a gate on the model: ``proxy.hold()`` keeps the next batch
    inside the model until ``proxy.release()`` (tests/app: no test sleeps to let the model be busy)."""
    proxy = ProxyPipeline(small_pipeline)
    with TestClient(create_app(make_settings(max_batch_size=1), pipeline=proxy)) as c:
        wait_ready(c)
        c.proxy = proxy
        c.scheduler = c.app.state.runtime.service.scheduler
        try:
            yield c
        finally:
            proxy.release()


def test_latest_frame_wins_and_every_frame_is_answered_once(gated_client, small_jpeg):
    c = gated_client
    c.proxy.hold()
    with c.websocket_connect("/v1/stream") as ws:
        start(ws, deadline_ms=10_000)
        ws.send_bytes(frame(0, small_jpeg))
        c.proxy.wait_entered()  # frame 0 is in the model
        for seq in range(1, 6):
            ws.send_bytes(frame(seq, small_jpeg))
        replies = {}
        while len(replies) < 4:  # each newer arrival made the waiting one stale, while the model was held
            r = receive(ws)
            assert r["seq"] not in replies, f"frame {r['seq']} answered twice"
            replies[r["seq"]] = r["type"]
        c.proxy.release()
        while len(replies) < 6:
            r = receive(ws)
            assert r["seq"] not in replies, f"frame {r['seq']} answered twice"
            replies[r["seq"]] = r["type"]
        assert replies == {0: "result", 1: "superseded", 2: "superseded", 3: "superseded", 4: "superseded",
                           5: "result"}  # the one in the model and the newest are computed, nothing else
        assert len(c.proxy.calls) == 2  # stale frames never reached the model
    text = c.get("/metrics").text
    assert metric(text, "silica_superseded_total") == 4
    assert metric(text, 'silica_stream_frames_total{outcome="superseded"}') == 4
    assert metric(text, 'silica_stream_frames_total{outcome="result"}') == 2


def test_frame_past_its_deadline_is_expired_not_computed(gated_client, small_jpeg):
    c = gated_client
    c.proxy.hold()
    with c.websocket_connect("/v1/stream") as busy, c.websocket_connect("/v1/stream") as ws:
        start(busy, deadline_ms=10_000)
        start(ws, deadline_ms=150)
        busy.send_bytes(frame(100, small_jpeg))
        c.proxy.wait_entered()  # the busy stream's frame holds the model
        ws.send_bytes(frame(1, small_jpeg))
        r = receive(ws)  # answered at its deadline, while the model is still held
        assert r["type"] == "expired" and r["seq"] == 1 and r["frame"]["frame_id"] == "f1" and "error" not in r
        assert c.proxy.held and len(c.proxy.calls) == 1
        c.proxy.release()
        assert receive(busy)["type"] == "result"
        wait_until(lambda: c.scheduler.depth == 0 and c.scheduler.running == 0, "the model idle")
        assert c.proxy.calls == [[(120, 160)]]  # the expired frame was never computed
    assert metric(c.get("/metrics").text, "silica_expired_total") == 1


def test_two_streams_both_progress(gated_client, small_jpeg):
    with gated_client.websocket_connect("/v1/stream") as a, gated_client.websocket_connect("/v1/stream") as b:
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


def test_closing_the_socket_cancels_queued_frames(gated_client, small_jpeg):
    c = gated_client
    c.proxy.hold()
    with c.websocket_connect("/v1/stream") as busy:
        start(busy)
        busy.send_bytes(frame(0, small_jpeg))
        c.proxy.wait_entered()  # occupies the model
        with c.websocket_connect("/v1/stream") as ws:
            start(ws)
            ws.send_bytes(frame(1, small_jpeg))
            wait_until(lambda: c.scheduler.depth == 1, "the frame decoded and queued behind the busy one")
        wait_until(lambda: c.scheduler.depth == 0, "the closed stream's frame dropped")
        assert metric(c.get("/metrics").text, "silica_cancelled_total") == 1
        c.proxy.release()
        assert receive(busy)["type"] == "result"
    wait_until(lambda: c.scheduler.running == 0, "the model idle")
    assert len(c.proxy.calls) == 1  # the cancelled frame never reached the model
    assert metric(c.get("/metrics").text, "silica_stream_sessions") == 0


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
    proxy = ProxyPipeline(small_pipeline)
    app = create_app(make_settings(max_batch_size=1), pipeline=proxy)
    with TestClient(app) as c:
        wait_ready(c)
        with c.websocket_connect("/v1/stream") as ws:
            start(ws)
            proxy.hold()
            ws.send_bytes(frame(1, small_jpeg))
            proxy.wait_entered()  # in flight when the drain begins
            c.portal.call(lambda: app.state.runtime.begin_drain() and None)  # start it; the portal must not await it
            proxy.release()
            assert receive(ws)["type"] == "result"
            assert receive(ws)["error"]["code"] == "shutting_down"
            with pytest.raises(WebSocketDisconnect) as info:
                ws.receive_text()
            assert info.value.code == 1012
        assert c.get("/readyz").status_code == 503
        with c.websocket_connect("/v1/stream") as ws:
            assert receive(ws)["error"]["code"] == "shutting_down"
