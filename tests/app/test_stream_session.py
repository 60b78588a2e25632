"""One WebSocket session (app/session.py) message by message: what every reply says, word for word, for each
way a frame can end (result, superseded, expired, refused before or after decoding, a failed batch), and
the drain. The real app and model (64 px); a gate on the model keeps frames inside it instead of sleeping.
The broader stream behaviour (latest wins, deadlines, two streams, closing) is tests/app/test_ws_stream.py."""

from __future__ import annotations

import asyncio
import io
import re
import time

import numpy as np
import orjson
import pytest
from fastapi.testclient import TestClient
from PIL import Image
from service_helpers import ProxyPipeline, make_settings, metric, wait_ready, wait_until
from starlette.websockets import WebSocketDisconnect
from test_ws_stream import frame, receive, start

from app.main import create_app
from silica_protocol import wire

NO_TAGS = {"seq": None, "frame_id": None, "stamp": None}


def jpeg(w: int, h: int) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (w, h), (90, 120, 150)).save(buf, format="JPEG")
    return buf.getvalue()


@pytest.fixture(scope="module")
def gated(small_pipeline):
    """max_queue 1, one frame per model call, a 77x77 image poisons the model; the gate open between tests."""
    proxy = ProxyPipeline(small_pipeline, poison_size=(77, 77))
    app = create_app(make_settings(max_batch_size=1, max_queue=1), pipeline=proxy)
    with TestClient(app) as c:
        wait_ready(c)
        c.proxy = proxy
        c.scheduler = app.state.runtime.service.scheduler
        yield c


@pytest.fixture
def c(gated):
    gated.proxy.release()
    yield gated
    gated.proxy.release()
    wait_until(lambda: gated.scheduler.depth == 0 and gated.scheduler.running == 0, "the model idle")


def error(session: str, code: str, message: str, *, retryable: bool = False, **tags) -> dict:
    """The exact error message a session sends (frame tags under ``frame`` and flat)."""
    t = {**NO_TAGS, **tags}
    return {"type": "error", "frame": t, **t,
            "error": {"code": code, "message": message, "request_id": session, "retryable": retryable}}


def test_ready_names_the_session_and_its_config(c):
    with c.websocket_connect("/v1/stream") as ws:
        ready = start(ws, outputs=["mask"])
    assert re.fullmatch(r"ws-[0-9a-f]{16}", ready["session_id"])
    cfg = ready["config"]
    assert cfg["outputs"] == ["mask"] and cfg["deadline_ms"] == 1000.0 and cfg["fusion"] == "replace"  # defaults


def test_pings_and_text_that_is_not_a_frame(c):
    with c.websocket_connect("/v1/stream") as ws:
        sid = start(ws)["session_id"]
        ws.send_text('{"type": "ping", "id": "a7"}')
        pong = receive(ws)
        assert set(pong) == {"type", "t", "id"} and pong["type"] == "pong" and pong["id"] == "a7"
        assert abs(pong["t"] - time.time()) < 60
        ws.send_text('{"type": "ping"}')
        assert set(receive(ws)) == {"type", "t"}  # no id asked, none sent
        ws.send_text("not json")
        assert receive(ws) == error(sid, "bad_frame",
                                    "a text message must be JSON: {'type': 'ping'}; frames are binary SLF1 messages")
        ws.send_text('{"type": "hello"}')
        assert receive(ws) == error(sid, "bad_frame",
                                    "unknown message type 'hello'; send binary SLF1 frames or {'type': 'ping'}")
        ws.send_text("[1, 2]")
        assert receive(ws)["error"]["message"].startswith("unknown message type 'None';")
        ws.send_text(orjson.dumps({"type": "x" * 100}).decode())
        assert f"'{'x' * 64}'" in receive(ws)["error"]["message"]  # an echo of at most 64 characters


def test_binary_that_is_not_a_frame(c):
    with c.websocket_connect("/v1/stream") as ws:
        sid = start(ws)["session_id"]
        ws.send_bytes(b"SLC1 wrong magic")
        got = receive(ws)
        assert got == error(sid, "bad_frame", got["error"]["message"]) and "SLF1" in got["error"]["message"]
        ws.send_bytes(wire.pack({"seq": "seven"}, {"image": b"x"}, magic=wire.FRAME_MAGIC))  # tags it cannot echo
        got = receive(ws)
        assert got == error(sid, "bad_frame", got["error"]["message"]) and got["error"]["message"].startswith("seq: ")
        ws.send_bytes(wire.pack({"seq": 4, "frame_id": "f4", "stamp": 4.5}, {}, magic=wire.FRAME_MAGIC))
        assert receive(ws) == error(sid, "bad_frame", "the frame has no 'image' blob", seq=4, frame_id="f4", stamp=4.5)
        ws.send_bytes(frame(5, b"garbage"))
        got = receive(ws)
        assert got == error(sid, "unsupported_format", got["error"]["message"], seq=5, frame_id="f5", stamp=1005.0)
    text = c.get("/metrics").text
    assert metric(text, 'silica_stream_frames_total{outcome="error"}') >= 2


def test_every_ending_of_a_frame_is_one_tagged_reply(c, small_jpeg):
    """In the model (result), replaced while queued (superseded), refused at the full queue (queue_full,
    retryable), and the newer frame of the replaced one computed (result)."""
    before = c.get("/metrics").text
    c.proxy.hold()
    with c.websocket_connect("/v1/stream") as a, c.websocket_connect("/v1/stream") as b, \
            c.websocket_connect("/v1/stream") as d:
        start(a, deadline_ms=30_000)
        start(b, deadline_ms=30_000)
        sid_d = start(d, deadline_ms=30_000)["session_id"]
        a.send_bytes(frame(1, small_jpeg))
        c.proxy.wait_entered()  # a's frame holds the model
        b.send_bytes(frame(2, small_jpeg))
        wait_until(lambda: c.scheduler.depth == 1, "b's frame queued: the queue is full")
        d.send_bytes(frame(3, small_jpeg))
        assert receive(d) == error(sid_d, "queue_full", "the queue is full (1 frames waiting); retry later",
                                   retryable=True, seq=3, frame_id="f3", stamp=1003.0)
        b.send_bytes(frame(4, small_jpeg))  # replaces b's queued frame
        r = receive(b)
        assert r == {"type": "superseded", "frame": {"seq": 2, "frame_id": "f2", "stamp": 1002.0}, "seq": 2,
                     "frame_id": "f2", "stamp": 1002.0}
        c.proxy.release()
        r = receive(a)
        assert r["type"] == "result" and r["frame"] == {"seq": 1, "frame_id": "f1", "stamp": 1001.0} and r["seq"] == 1
        assert receive(b)["type"] == "result"
    after = c.get("/metrics").text
    for outcome, n in (("result", 2), ("superseded", 1)):
        key = f'silica_stream_frames_total{{outcome="{outcome}"}}'
        assert metric(after, key) - metric(before, key) == n, outcome


def test_a_failed_batch_is_an_internal_error_for_its_frame(c):
    with c.websocket_connect("/v1/stream") as ws:
        sid = start(ws)["session_id"]
        ws.send_bytes(frame(6, jpeg(77, 77)))  # poisons the model
        got = receive(ws)
    assert got == error(sid, "internal_error", got["error"]["message"], seq=6, frame_id="f6", stamp=1006.0)
    assert sid in got["error"]["message"] and "poison" not in got["error"]["message"]  # details stay in the log


def test_a_frame_past_its_deadline_before_it_is_queued_is_expired(c):
    # decoding a 1600x1200 noise PNG alone takes tens of milliseconds (no draft decoding for a PNG): the 1 ms
    # deadline is over before the frame can be queued (a small JPEG now decodes and prepares within it)
    noise = np.random.default_rng(9).integers(0, 256, (1200, 1600, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(noise).save(buf, format="PNG", compress_level=1)
    with c.websocket_connect("/v1/stream") as ws:
        start(ws, deadline_ms=1)
        ws.send_bytes(frame(9, buf.getvalue()))
        got = receive(ws)
    assert got == {"type": "expired", "frame": {"seq": 9, "frame_id": "f9", "stamp": 1009.0}, "seq": 9,
                   "frame_id": "f9", "stamp": 1009.0}


def test_a_frame_sent_while_draining_is_refused_and_the_session_closes(small_pipeline, small_jpeg):
    proxy = ProxyPipeline(small_pipeline)
    app = create_app(make_settings(max_batch_size=1), pipeline=proxy)
    with TestClient(app) as c:
        wait_ready(c)
        with c.websocket_connect("/v1/stream") as ws:
            sid = start(ws)["session_id"]
            proxy.hold()
            ws.send_bytes(frame(1, small_jpeg))
            proxy.wait_entered()
            c.portal.call(lambda: app.state.runtime.begin_drain() and None)
            wait_until(lambda: app.state.runtime.phase == "draining", "draining")
            ws.send_bytes(frame(2, small_jpeg))
            assert receive(ws) == error(sid, "shutting_down", "the service is shutting down", retryable=True, seq=2,
                                        frame_id="f2", stamp=1002.0)
            proxy.release()
            assert receive(ws)["type"] == "result"  # the frame in flight is answered
            assert receive(ws) == error(sid, "shutting_down", "the service is shutting down", retryable=True)
            with pytest.raises(WebSocketDisconnect) as info:
                ws.receive_text()
            assert (info.value.code, info.value.reason) == (1012, "service restart")
        assert metric(c.get("/metrics").text, "silica_stream_sessions") == 0


def test_a_model_without_a_glass_head_refuses_a_mask_in_the_config(small_pipeline):
    proxy = ProxyPipeline(small_pipeline)
    proxy.has_mask = False  # as a depth-only checkpoint says
    with TestClient(create_app(make_settings(), pipeline=proxy)) as c:
        wait_ready(c)
        with c.websocket_connect("/v1/stream") as ws:
            ws.send_text(orjson.dumps({"outputs": ["mask"]}).decode())
            err = receive(ws)
    assert err["type"] == "error" and err["error"]["code"] == "output_unavailable"
    assert "mask" in err["error"]["message"] and "no glass head" in err["error"]["message"]


@pytest.mark.parametrize("stage", ["prepare", "finish"])
def test_a_failure_outside_the_model_is_an_internal_error_for_its_frame_and_the_session_goes_on(
        small_pipeline, small_jpeg, stage):
    proxy = ProxyPipeline(small_pipeline)
    real = getattr(small_pipeline, stage)
    calls = []

    def failing_once(*args, **kw):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError(f"{stage} broke")
        return real(*args, **kw)

    setattr(proxy, stage, failing_once)
    with TestClient(create_app(make_settings(), pipeline=proxy)) as c:
        wait_ready(c)
        with c.websocket_connect("/v1/stream") as ws:
            sid = start(ws)["session_id"]
            ws.send_bytes(frame(1, small_jpeg))
            got = receive(ws)
            assert got == error(sid, "internal_error", got["error"]["message"], seq=1, frame_id="f1", stamp=1001.0)
            assert f"{stage} broke" not in got["error"]["message"]  # details stay in the log
            ws.send_bytes(frame(2, small_jpeg))
            assert receive(ws)["type"] == "result"


def test_closing_with_a_frame_queued_is_logged_and_counted(c, small_jpeg, caplog):
    import logging

    c.proxy.hold()
    with caplog.at_level(logging.INFO, logger="app.session"):
        with c.websocket_connect("/v1/stream") as busy:
            start(busy)
            busy.send_bytes(frame(0, small_jpeg))
            c.proxy.wait_entered()
            before = metric(c.get("/metrics").text, "silica_cancelled_total")
            with c.websocket_connect("/v1/stream") as ws:
                sid = start(ws)["session_id"]
                ws.send_bytes(frame(1, small_jpeg))
                wait_until(lambda: c.scheduler.depth == 1, "queued behind the busy frame")
            wait_until(lambda: any(r.getMessage() == f"{sid} closed: 1 queued frames cancelled"
                                   for r in caplog.records), "the session's closing logged")
            assert metric(c.get("/metrics").text, "silica_cancelled_total") == before + 1
            c.proxy.release()
            assert receive(busy)["type"] == "result"


def held_decoding(proxy):
    """Make ``prepare`` (the decoding of a frame, in the CPU pool) wait for the returned event; ``entered``
    counts the frames that reached it."""
    import threading

    real = proxy._pipe.prepare
    gate, entered = threading.Event(), []

    def prepare(*args, **kw):
        entered.append(1)
        assert gate.wait(30), "the test never let decoding go on"
        return real(*args, **kw)

    proxy.prepare = prepare
    return gate, entered


def test_frames_whose_deadline_passes_before_and_while_decoding_are_expired(small_pipeline, small_jpeg):
    """Frame 1's deadline passes while it is decoded (the queue refuses it), frame 2's while it waits for
    the decoder: both are answered expired, neither reaches the model."""
    proxy = ProxyPipeline(small_pipeline)
    gate, entered = held_decoding(proxy)
    with TestClient(create_app(make_settings(), pipeline=proxy)) as c:
        wait_ready(c)
        with c.websocket_connect("/v1/stream") as ws:
            sid = start(ws, deadline_ms=100)["session_id"]
            names = c.portal.call(lambda: {t.get_name() for t in asyncio.all_tasks()})
            assert f"{sid}-decode" in names
            ws.send_bytes(frame(1, small_jpeg))
            wait_until(lambda: len(entered) == 1, "frame 1 decoding")
            ws.send_bytes(frame(2, small_jpeg))  # waits for the decoder
            time.sleep(0.2)  # both deadlines pass (time that must pass, not synchronisation)
            gate.set()
            got = {r["seq"]: r for r in (receive(ws), receive(ws))}
    for seq in (1, 2):
        assert got[seq] == {"type": "expired", "frame": {"seq": seq, "frame_id": f"f{seq}", "stamp": 1000.0 + seq},
                            "seq": seq, "frame_id": f"f{seq}", "stamp": 1000.0 + seq}
    assert proxy.calls == [] and len(entered) == 1  # frame 2 was not even decoded


def test_a_frame_waiting_for_the_decoder_when_the_socket_closes_is_cancelled(small_pipeline, small_jpeg, caplog):
    import logging

    proxy = ProxyPipeline(small_pipeline)
    gate, entered = held_decoding(proxy)
    with TestClient(create_app(make_settings(), pipeline=proxy)) as c:
        wait_ready(c)
        with caplog.at_level(logging.INFO, logger="app.session"):
            with c.websocket_connect("/v1/stream") as ws:
                sid = start(ws)["session_id"]
                ws.send_bytes(frame(1, small_jpeg))
                wait_until(lambda: len(entered) == 1, "frame 1 decoding")
                ws.send_bytes(frame(2, small_jpeg))  # waiting behind it
                session = next(iter(c.app.state.runtime.sessions))
                wait_until(lambda: session._waiting is not None, "frame 2 received and waiting")
            wait_until(lambda: any(r.getMessage() == f"{sid} closed: 1 queued frames cancelled" for r in caplog.records),
                       "the waiting frame cancelled")
        assert metric(c.get("/metrics").text, "silica_cancelled_total") == 1
        gate.set()
        wait_until(lambda: c.app.state.runtime.service.pixels.in_flight == 0, "the decoding frame's pixels back")


def test_frames_wait_for_pixels_in_flight_expire_there_or_are_refused(small_pipeline, small_jpeg):
    """Room for one 160x120 frame in flight: while one holds the model, a second waits for room (and expires
    there), a third finds the waiting room full (503 overloaded, retryable); all pixels come back."""
    proxy = ProxyPipeline(small_pipeline, hold=True)
    app = create_app(make_settings(max_batch_size=1, max_pixels=20_000, max_pixels_in_flight=20_000), pipeline=proxy)
    with TestClient(app) as c:
        wait_ready(c)
        pixels = app.state.runtime.service.pixels
        with c.websocket_connect("/v1/stream") as busy, c.websocket_connect("/v1/stream") as w, \
                c.websocket_connect("/v1/stream") as v:
            start(busy, deadline_ms=30_000)
            start(w, deadline_ms=1000)
            sid_v = start(v, deadline_ms=30_000)["session_id"]
            busy.send_bytes(frame(1, small_jpeg))
            proxy.wait_entered()
            w.send_bytes(frame(2, small_jpeg))
            wait_until(lambda: pixels.waiting == 19_200, "frame 2 waiting for room")
            v.send_bytes(frame(3, small_jpeg))
            assert receive(v) == error(sid_v, "overloaded", "too many image pixels in flight (19200 computing, 19200 "
                                       "waiting, limit 20000); retry later", retryable=True, seq=3, frame_id="f3",
                                       stamp=1003.0)
            assert receive(w) == {"type": "expired", "frame": {"seq": 2, "frame_id": "f2", "stamp": 1002.0}, "seq": 2,
                                  "frame_id": "f2", "stamp": 1002.0}
            proxy.release()
            assert receive(busy)["type"] == "result"
        wait_until(lambda: pixels.in_flight == 0 and pixels.waiting == 0, "every pixel given back")
        assert proxy.calls == [[(120, 160)]]
