"""The SDK's robot stream (clients/silica_client/stream.py) against a small scripted WebSocket server: the
session config and headers it sends, how frames are encoded, the events it reports for every reply,
reconnects and their backoff, refusals, closing, and the thread-based ``Stream``. No model: fast. The
same client against the real app is tests/clients/test_stream.py.

Nothing here sleeps to let something happen: the server records what it got and tests wait on that."""

from __future__ import annotations

import asyncio
import io
import logging
import threading
import time

import numpy as np
import orjson
import pytest
from PIL import Image

from silica_client.errors import SilicaClientError
from silica_client.stream import (
    TRANSIENT_CODES,
    AsyncStream,
    Stream,
    StreamConfigError,
    _is_transient,
    _tags,
    ws_url,
)
from silica_protocol import wire
from silica_protocol.wire import codecs

BOUND_S = 10.0


class FakeService:
    """A WebSocket server on loopback, in its own thread and loop, speaking the stream protocol.

    ``hellos``: what to answer each new connection's config with (default: ``ready``); ``script``: what
    to do with each frame in turn (default ``result``): ``result``, ``flat`` (a result with flat tags
    only, as older servers sent), ``stray`` (a result for a seq never sent), ``superseded`` /
    ``expired`` / ``error`` (a status), ``hold`` (no reply until :meth:`release`), ``drop`` (the link
    dies, no close frame), ``noise`` (an unknown text message, then a result)."""

    def __init__(self):
        self.info: dict | None = None  # GET /v1/info answers this (404 when None)
        self.http_headers: list[dict] = []
        self.info_headers: list[dict] = []  # those of the GET /v1/info requests
        self.pong = True
        self.hellos: list[dict] = []
        self.script: list[str] = []
        self.configs: list[dict] = []
        self.headers: list[dict] = []
        self.frames: list[tuple[dict, dict]] = []
        self.held: list = []
        self.pings = 0
        self.ping_sizes: list[int] = []
        self.connections = 0
        self.auto_edge = False  # answer a session that asks resolution=model with maps (an auto stream's edge one)
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)

    def __enter__(self) -> "FakeService":
        self._thread.start()
        assert self._ready.wait(BOUND_S)
        return self

    def __exit__(self, *exc) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(BOUND_S)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def _serve(self) -> None:
        from websockets.asyncio.server import serve

        async def main():
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            async with serve(self._handler, "127.0.0.1", 0, process_request=self._http) as server:
                self.port = next(iter(server.sockets)).getsockname()[1]
                self._ready.set()
                await self._stop.wait()

        asyncio.run(main())

    def release(self) -> None:
        """Answer the held frames now (with results)."""
        async def go():
            for ws, header, blobs in self.held:
                await ws.send(result_body(header, blobs))
            self.held.clear()

        asyncio.run_coroutine_threadsafe(go(), self._loop).result(BOUND_S)

    def drop_held(self) -> None:
        """The link of every held frame dies now (no close frame), their replies with it."""
        async def go():
            for ws, _, _ in self.held:
                ws.transport.abort()
            self.held.clear()

        asyncio.run_coroutine_threadsafe(go(), self._loop).result(BOUND_S)

    def _http(self, connection, request):
        """Plain HTTP on the same port: ``/v1/info`` (what edge fusion asks first)."""
        self.http_headers.append({k.lower(): v for k, v in request.headers.raw_items()})
        if request.path == "/v1/info":
            self.info_headers.append(self.http_headers[-1])
            if self.info is None:
                return connection.respond(404, "no info here")
            return connection.respond(200, orjson.dumps(self.info).decode())
        return None

    async def _handler(self, ws) -> None:
        self.connections += 1
        self.headers.append({k.lower(): v for k, v in ws.request.headers.raw_items()})
        self.configs.append(orjson.loads(await ws.recv()))
        maps_session = self.auto_edge and self.configs[-1].get("resolution") == "model"
        hello = self.hellos.pop(0) if self.hellos else {
            "type": "ready", "session_id": f"s{self.connections}", "config": {"echo": self.configs[-1]}}
        if hello.get("type") == "silent":  # never answers the config
            async for _ in ws:  # until the client (or the server's close) ends the connection
                pass
            return
        await ws.send(orjson.dumps(hello).decode())
        if hello.get("type") != "ready":
            await ws.close()
            return
        async for msg in ws:
            if isinstance(msg, str):
                if orjson.loads(msg).get("type") == "ping":
                    self.pings += 1
                    self.ping_sizes.append(len(msg))
                    if self.pong:
                        await ws.send(orjson.dumps({"type": "pong", "t": 123.0}).decode())
                        await ws.send(orjson.dumps({"type": "pong", "t": 124.0}).decode())  # one too many
                continue
            header, blobs = wire.unpack(msg, magic=wire.FRAME_MAGIC)
            self.frames.append((header, blobs))
            action = self.script.pop(0) if self.script else "edge" if maps_session else "result"
            tags = {k: header.get(k) for k in ("seq", "frame_id", "stamp")}
            if action == "result":
                await ws.send(result_body(header, blobs))
            elif action == "flat":
                await ws.send(result_body(header, blobs, flat=True))
            elif action == "stray":
                await ws.send(result_body({**header, "seq": 999, "frame_id": "stray", "stamp": 1.5}, blobs))
            elif action == "stray-status":  # a status for a frame this client never sent, then the result
                stray = {"seq": 998, "frame_id": "gone", "stamp": 2.5}
                await ws.send(orjson.dumps({"type": "expired", "frame": stray, **stray}).decode())
                await ws.send(result_body(header, blobs))
            elif action == "stray-error":  # an error for a frame this client never sent, then the result
                stray = {"seq": 997, "frame_id": "other", "stamp": 3.5}
                await ws.send(orjson.dumps({"type": "error", "frame": stray, **stray, "error": {
                    "code": "queue_full", "message": "full", "retryable": True}}).decode())
                await ws.send(result_body(header, blobs))
            elif action == "bare-expired":  # a status that names the frame by its seq alone
                await ws.send(orjson.dumps({"type": "expired", "seq": header.get("seq")}).decode())
            elif action == "huge":  # one message just over the client's 64 MiB limit
                try:
                    await ws.send(b"\0" * ((64 << 20) + 1))
                except Exception:  # the client closes the link on it
                    return
            elif action == "edge":  # the maps at a 6x8 model size, as the service answers resolution=model
                await ws.send(edge_body(header))
            elif action == "noise":  # an unknown message and a pong nobody asked for, then the result
                await ws.send(orjson.dumps({"type": "news", "frame": tags}).decode())
                await ws.send(orjson.dumps({"type": "pong", "t": 1.0}).decode())
                await ws.send(result_body(header, blobs))
            elif action in ("superseded", "expired", "error"):
                doc = {"type": action, "frame": tags, **tags}
                if action == "error":
                    doc["error"] = {"code": "bad_frame", "message": "no", "retryable": False}
                await ws.send(orjson.dumps(doc).decode())
            elif action == "hold":
                self.held.append((ws, header, blobs))
            elif action == "drop":
                ws.transport.abort()
                return


def result_body(header: dict, blobs: dict, flat: bool = False) -> bytes:
    rgb = codecs.decode_image(blobs["image"])
    tags = {k: header.get(k) for k in ("seq", "frame_id", "stamp")}
    doc = {"type": "result", **({} if flat else {"frame": tags}), **tags, "request_id": "r1", "model": "fake",
           "image": {"height": rgb.shape[0], "width": rgb.shape[1]}, "alignment": None,
           "timings_ms": {"compute": 2.0}}
    meta, blob = wire.encode_output("mask", rgb[..., 0] > 127)
    return wire.pack({**doc, "outputs": {"mask": meta}}, {"mask": blob})


def edge_body(header: dict) -> bytes:
    """No glass anywhere (glass_prob 0) and a depth map: fused depth is then the robot's own depth."""
    from silica_client.edge import edge_formats

    tags = {k: header.get(k) for k in ("seq", "frame_id", "stamp")}
    fmts = edge_formats()
    maps = {"glass_prob": np.zeros((6, 8), np.float32), "depth_map": np.linspace(0.2, 0.8, 48, dtype=np.float32)
            .reshape(6, 8)}
    metas, blobs = {}, {}
    for name, arr in maps.items():
        metas[name], blobs[name] = wire.encode_output(name, arr, fmts[name])
    doc = {"type": "result", "frame": tags, **tags, "model": "fake", "image": {"height": 24, "width": 32},
           "depth_kind": "disparity", "alignment": None,
           "maps": {"size": [6, 8], "for_size": [24, 32], "resize": "bilinear", "mask_threshold": 0.5}}
    return wire.encode_result(wire.ResultDocument(**doc, outputs=metas), blobs, "binary")


def wait_for(cond, what: str = "condition") -> None:
    end = time.monotonic() + BOUND_S
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"{what}: not reached in {BOUND_S} s")
        time.sleep(0.002)


async def until(cond, what: str = "condition") -> None:
    end = time.monotonic() + BOUND_S
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"{what}: not reached in {BOUND_S} s")
        await asyncio.sleep(0.002)


async def next_event(s: AsyncStream):
    ev = await s.next_event(timeout=BOUND_S)
    assert ev is not None, "no event"
    return ev


RGB = np.zeros((24, 32, 3), np.uint8)
RGB[:, :16] = 200  # the fake's mask: the left half


@pytest.fixture
def service():
    with FakeService() as srv:
        yield srv


# ----------------------------------------------------------------------------------------------
# pure helpers


def test_ws_url():
    assert ws_url("ws://boX/") == "ws://boX/v1/stream"  # only slashes are trimmed
    assert ws_url("http://h:8000") == "ws://h:8000/v1/stream"
    assert ws_url("https://h") == "wss://h/v1/stream"
    assert ws_url("ws://h:1") == "ws://h:1/v1/stream" and ws_url("ws://h:1/") == "ws://h:1/v1/stream"
    assert ws_url("wss://h/v1/stream") == "wss://h/v1/stream"


def test_what_is_transient():
    assert TRANSIENT_CODES == {"not_ready", "shutting_down", "too_many_streams"}
    assert _is_transient({"retryable": True, "code": "bad_config"})
    assert not _is_transient({"retryable": False, "code": "not_ready"})  # the server's flag wins
    for code in TRANSIENT_CODES:
        assert _is_transient({"code": code})
    assert not _is_transient({"code": "bad_config"}) and not _is_transient({})
    assert _is_transient({"retryable": "yes", "code": "not_ready"})  # not a flag: the known codes decide
    assert not _is_transient({"retryable": 1, "code": "bad_config"})


def test_tags_under_frame_else_flat():
    assert _tags({"frame": {"seq": 1, "frame_id": "a", "stamp": 2.0}, "seq": 9}) == {
        "seq": 1, "frame_id": "a", "stamp": 2.0}
    assert _tags({"seq": 3, "frame_id": "b", "stamp": None, "frame": "x"}) == {"seq": 3, "frame_id": "b", "stamp": None}
    assert _tags({}) == {"seq": None, "frame_id": None, "stamp": None}


def test_config_error_text():
    e = StreamConfigError({"code": "bad_outputs", "message": "no normals"})
    assert str(e) == "bad_outputs: no normals" and e.error["code"] == "bad_outputs"


# ----------------------------------------------------------------------------------------------
# the session config


def test_the_session_config_is_the_services_own_declaration():
    s = AsyncStream("http://h", outputs=["mask", "fused_depth"], formats={"mask": "rle"}, deadline_ms=500,
                    fusion="fill", intrinsics=(500, 501, 16, 12), depth_units="mm")
    assert s.url == "ws://h/v1/stream"
    assert s.config == {"type": "config", "outputs": ["mask", "fused_depth"], "formats": {"mask": "rle"},
                        "deadline_ms": 500.0, "fusion": "fill", "intrinsics": [500.0, 501.0, 16.0, 12.0],
                        "depth_scale": 1000.0}
    assert AsyncStream("http://h", depth_scale=5000).config == {"type": "config", "depth_scale": 5000.0}
    assert AsyncStream("http://h", depth_units="m").config == {"type": "config", "depth_scale": 1000.0}
    assert AsyncStream("http://h").config == {"type": "config"}
    assert AsyncStream("http://h", extra_config={"surprise": 1}).config == {"type": "config", "surprise": 1}
    assert (s.session_id, s.server_config, s.connects, s.in_flight, s.connected) == (None, None, 0, 0, False)
    assert s.stats == {**dict.fromkeys(("sent", "result", "superseded", "expired", "error", "dropped", "lost"), 0),
                       "modes": dict.fromkeys(("full", "lean_depth", "model_image", "edge_fusion"), 0),
                       "switches": 0, "probes": 0}
    assert (s.reconnect, s.max_backoff, s.connect_timeout) == (True, 2.0, 10.0)


@pytest.mark.parametrize("kw,code", [({"outputs": ["normals"]}, "bad_outputs"), ({"deadline_ms": -1}, "bad_timeout"),
                                     ({"fusion": "blend"}, "bad_parameter"),
                                     ({"formats": {"mask": "jpeg"}}, "bad_format")])
def test_a_bad_config_fails_in_the_constructor(kw, code):
    with pytest.raises(ValueError, match=rf"\[{code}\]$"):
        AsyncStream("http://h", **kw)


async def test_config_and_api_key_go_with_every_connection(service):
    async with AsyncStream(service.url, outputs=["mask"], deadline_ms=250, api_key="k1") as s:
        assert s.connected and s.session_id == "s1" and s.connects == 1
        assert s.server_config == {"echo": {"type": "config", "outputs": ["mask"], "deadline_ms": 250.0}}
    assert service.configs == [{"type": "config", "outputs": ["mask"], "deadline_ms": 250.0}]
    assert service.headers[0]["authorization"] == "Bearer k1" and service.headers[0]["x-api-key"] == "k1"
    async with AsyncStream(service.url):
        pass
    assert "authorization" not in service.headers[1] and "x-api-key" not in service.headers[1]


# ----------------------------------------------------------------------------------------------
# frames and events


async def test_frames_carry_their_tags_and_results_come_back_as_events(service):
    async with AsyncStream(service.url, image_encoding="png") as s:
        assert s.send(RGB, frame_id="cam/1", stamp=1000.5) == 0
        ev = await next_event(s)
        t = time.time()
        assert s.send(RGB) == 1
        second = await next_event(s)
        assert s.send(RGB, seq=41) == 41
        third = await next_event(s)
        assert s.send(RGB) == 2  # the counter goes on from its own count
        assert (await next_event(s)).seq == 2
    header, blobs = service.frames[0]
    assert header == {"seq": 0, "frame_id": "cam/1", "stamp": 1000.5}
    np.testing.assert_array_equal(codecs.decode_image(blobs["image"]), RGB)  # png: lossless
    assert ev.kind == "result" and ev.ok and (ev.seq, ev.frame_id, ev.stamp) == (0, "cam/1", 1000.5)
    assert ev.age == pytest.approx(ev.received_at - 1000.5) and ev.error is None
    np.testing.assert_array_equal(ev.result.mask, RGB[..., 0] > 127)
    assert ev.result.format == "binary" and ev.result.timings.compute == 2.0 and ev.result.nbytes > 0
    assert (second.kind, second.seq, second.frame_id) == ("result", 1, "1") and abs(second.stamp - t) < 5
    assert service.frames[1][0]["frame_id"] == "1" and (third.kind, third.seq, third.frame_id) == ("result", 41, "41")
    assert s.stats["sent"] == 4 and s.stats["result"] == 4 and s.in_flight == 0


async def test_images_are_sent_as_jpeg_by_default(service):
    async with AsyncStream(service.url, jpeg_quality=95) as s:
        s.send(RGB)
        await next_event(s)
        s.send(b"\x89PNG\r\n\x1a\nnot really")  # bytes go untouched
        await until(lambda: len(service.frames) == 2)
    first = service.frames[0][1]["image"]
    assert first[:3] == b"\xff\xd8\xff"  # JPEG
    assert first == codecs.encode_jpeg(RGB, quality=95)
    assert service.frames[1][1]["image"] == b"\x89PNG\r\n\x1a\nnot really"


async def test_depth_in_each_encoding(service, tmp_path):
    depth_m = np.full((24, 32), 1.25, np.float32)
    depth_m[0, 0] = np.nan
    png = codecs.encode_depth_png16(depth_m)
    (tmp_path / "d.png").write_bytes(png)
    async with AsyncStream(service.url, depth_units="mm") as s:
        s.send(RGB, depth_m * 1000.0)  # an array in mm -> 16-bit PNG of mm
        await next_event(s)
        s.send(RGB, png)  # bytes: untouched
        await next_event(s)
        s.send(RGB, tmp_path / "d.png")  # a path: the file's bytes
        await next_event(s)
    sent = [b["depth"] for _, b in service.frames]
    np.testing.assert_array_equal(codecs.decode_depth_png16(sent[0]), depth_m)
    assert sent[1] == png and sent[2] == png
    service.frames.clear()
    async with AsyncStream(service.url, depth_scale=5000) as s:
        s.send(RGB, depth_m * 5000.0)  # TUM units: the PNG is written in the session's 5000 units per metre
        await next_event(s)
    assert service.configs[-1]["depth_scale"] == 5000.0
    np.testing.assert_allclose(codecs.decode_depth_png16(service.frames[0][1]["depth"], 5000.0), depth_m, atol=1e-4)
    service.frames.clear()
    async with AsyncStream(service.url, depth_units="m", depth_encoding="npy") as s:
        s.send(RGB, depth_m)
        await next_event(s)
    np.testing.assert_array_equal(codecs.decode_depth_npy(service.frames[0][1]["depth"]), depth_m)  # bit exact


async def test_a_frame_that_cannot_be_encoded_is_an_error_event_and_the_stream_goes_on(service):
    async with AsyncStream(service.url) as s:  # no depth units
        s.send(RGB, np.ones((24, 32), np.float32), frame_id="bad")
        ev = await next_event(s)
        assert ev.kind == "error" and ev.frame_id == "bad" and ev.error == {
            "code": "client_encode_error",
            "message": "depth arrays need depth_units ('m' / 'mm') or depth_scale on the stream"}
        s.send(RGB)
        assert (await next_event(s)).kind == "result"
    assert s.stats["error"] == 1 and s.stats["sent"] == 1 and len(service.frames) == 1


async def test_status_replies_are_events_of_their_kind(service):
    service.script = ["superseded", "expired", "error", "flat", "stray", "noise"]
    async with AsyncStream(service.url) as s:
        events = []
        for i in range(6):
            s.send(RGB, frame_id=f"f{i}")
            events.append(await next_event(s))
            if i == 4:  # the stray result, then the reply-less frame 4 is still in flight
                assert s.in_flight == 1
    events.append(await next_event(s))  # closed: frame 4 never got its reply
    kinds = [(e.kind, e.seq, e.frame_id) for e in events]
    assert kinds == [("superseded", 0, "f0"), ("expired", 1, "f1"), ("error", 2, "f2"), ("result", 3, "f3"),
                     ("result", 999, "stray"), ("result", 5, "f5"), ("lost", 4, "f4")]
    assert events[2].error == {"code": "bad_frame", "message": "no", "retryable": False}
    assert events[0].error is None and events[4].stamp == 1.5 and events[4].result.mask.shape == (24, 32)
    assert s.stats == {"sent": 6, "result": 3, "superseded": 1, "expired": 1, "error": 1, "dropped": 0, "lost": 1,
                       "modes": {"full": 2, "lean_depth": 0, "model_image": 0, "edge_fusion": 0}, "switches": 0,
                       "probes": 0}  # (the stray result came for no frame of this stream: no mode)


async def test_ping_round_trip(service):
    async with AsyncStream(service.url) as s:
        rtt = await s.ping()
        assert 0 < rtt < BOUND_S and service.pings == 1


async def test_on_event_gets_every_event_and_its_errors_do_not_stop_the_stream(service, caplog):
    got = []

    def handler(ev):
        got.append(ev)
        if len(got) == 1:
            raise RuntimeError("robot code failed")

    with caplog.at_level(logging.ERROR, logger="silica.stream"):
        async with AsyncStream(service.url, on_event=handler) as s:
            s.send(RGB)
            await until(lambda: len(got) == 1)
            s.send(RGB)
            await until(lambda: len(got) == 2)
            assert await s.next_event(timeout=0.01) is None  # with a callback, nothing is queued
    assert [e.kind for e in got] == ["result", "result"] and s.stats["result"] == 2
    assert [(r.getMessage(), r.exc_info[0]) for r in caplog.records] == [
        ("stream on_event callback raised", RuntimeError)]


async def test_the_async_iterator_ends_when_the_stream_closes(service):
    s = AsyncStream(service.url)
    await s.start()
    s.send(RGB)
    seen = []
    async for ev in s:
        seen.append(ev.kind)
        break
    await s.close()
    assert [ev async for ev in s] == [] and [ev async for ev in s] == []  # ended, and stays ended
    assert await s.next_event(timeout=BOUND_S) is None and await s.next_event(timeout=BOUND_S) is None
    assert seen == ["result"]


# ----------------------------------------------------------------------------------------------
# the link: refusals, drops, reconnects, closing


async def test_a_final_refusal_raises_from_start_and_later_sends(service):
    service.hellos = [{"type": "error", "error": {"code": "bad_config", "message": "nope", "retryable": False}}]
    s = AsyncStream(service.url, on_event=None)
    with pytest.raises(StreamConfigError, match="^bad_config: nope$"):
        await s.start()
    ev = await next_event(s)
    assert ev.kind == "error" and ev.error["code"] == "bad_config" and s.stats["error"] == 1
    assert await s.next_event(timeout=BOUND_S) is None  # then the end of the stream
    with pytest.raises(StreamConfigError):
        s.send(RGB)
    await s.close()
    assert service.connections == 1  # never retried


async def test_an_unexpected_hello_is_final_too(service):
    service.hellos = [{"type": "welcome"}]
    with pytest.raises(StreamConfigError) as ei:
        async with AsyncStream(service.url):
            pass
    assert ei.value.error == {"code": "unexpected", "message": "{'type': 'welcome'}"}


async def test_a_transient_refusal_is_retried_with_growing_backoff(service, monkeypatch):
    busy = {"type": "error", "error": {"code": "too_many_streams", "message": "full", "retryable": True}}
    service.hellos = [busy, busy, busy]
    waits = []
    real_wait_for = asyncio.wait_for

    def recording_wait_for(aw, timeout):
        if getattr(aw, "__name__", "") == "_wait_closing":
            waits.append(timeout)
        return real_wait_for(aw, timeout)

    monkeypatch.setattr("silica_client.stream.asyncio.wait_for", recording_wait_for)
    s = AsyncStream(service.url, max_backoff=0.15)
    ranges = []

    def uniform(a, b):  # the middle of the jitter range, to check the backoff itself
        ranges.append((a, b))
        return 0.5 * (a + b)

    s._rng.uniform = uniform
    async with s:
        assert s.connects == 1 and service.connections == 4 and s.session_id == "s4"
        assert waits == pytest.approx([0.0375, 0.075, 0.1125])  # 0.05 * 2 ** attempt, capped, times the jitter
        assert ranges == [(0.5, 1.0)] * 3
        service.script = ["drop"]
        s.send(RGB)
        await until(lambda: s.connects == 2, "reconnected")
        assert waits == pytest.approx([0.0375, 0.075, 0.1125, 0.0375])  # an open session resets the backoff
    jitter = AsyncStream("http://h")._rng.uniform
    assert all(0.5 <= jitter(0.5, 1.0) <= 1.0 for _ in range(20))


async def test_a_dropped_link_reports_the_frame_in_flight_lost_then_reconnects_with_the_same_config(service, caplog):
    service.script = ["drop"]
    caplog.set_level(logging.INFO, logger="silica.stream")
    async with AsyncStream(service.url, outputs=["mask"]) as s:
        assert any(t.get_name() == "silica-stream" for t in asyncio.all_tasks())
        s.send(RGB, frame_id="in-flight")
        ev = await next_event(s)
        assert ev.kind == "lost" and ev.frame_id == "in-flight" and ev.result is None
        await until(lambda: s.connects == 2, "reconnected")
        assert s.session_id == "s2" and s.connected
        s.send(RGB)
        assert (await next_event(s)).kind == "result"
    assert service.configs == [{"type": "config", "outputs": ["mask"]}] * 2
    assert [r.getMessage().startswith(f"stream connection to {s.url} failed or dropped: ") for r in caplog.records
            if r.levelno == logging.INFO] == [True]  # the drop, once (not the close)


async def test_a_transient_refusal_is_logged_with_what_the_service_said(service, caplog):
    service.hellos = [{"type": "error", "error": {"code": "not_ready", "message": "loading", "retryable": True}}]
    with caplog.at_level(logging.INFO, logger="silica.stream"):
        async with AsyncStream(service.url) as s:
            assert s.connects == 1
    assert [r.getMessage() for r in caplog.records] == [
        f"stream connection to {s.url} failed or dropped: {{'code': 'not_ready', 'message': 'loading', "
        f"'retryable': True}}"]


async def test_no_reconnect_when_asked_not_to(service):
    service.script = ["drop"]
    s = AsyncStream(service.url, reconnect=False)
    await s.start()
    s.send(RGB)
    assert (await next_event(s)).kind == "lost"
    await until(lambda: s._task.done(), "the stream gave up")
    assert not s.connected and service.connections == 1
    await s.close()


async def test_no_session_within_the_connect_timeout(service):
    service.hellos = [{"type": "silent"}]
    s = AsyncStream(service.url, connect_timeout=0.2)
    with pytest.raises(SilicaClientError, match=rf"^no stream session with {s.url} after 0.2 s$"):
        await s.start()
    await s.close()


async def test_start_without_waiting_then_frames_wait_in_a_one_slot_outbox(service):
    service.hellos = [{"type": "silent"}] * 100
    s = AsyncStream(service.url, connect_timeout=0.5)
    await s.start(wait=False)
    assert not s.connected
    s.send(RGB, frame_id="old")
    s.send(RGB, frame_id="new")  # the older unsent frame is worthless now
    ev = await next_event(s)
    assert (ev.kind, ev.frame_id) == ("dropped", "old")
    await s.close()
    ev = await next_event(s)
    assert (ev.kind, ev.frame_id) == ("dropped", "new")  # closed before it could be sent
    assert s.stats["dropped"] == 2 and s.stats["sent"] == 0
    with pytest.raises(SilicaClientError, match="^stream is closed$"):
        s.send(RGB)


async def test_close_waits_for_replies_when_asked(service):
    service.script = ["hold", "hold"]
    s = AsyncStream(service.url)
    await s.start()
    s.send(RGB, frame_id="a")
    await until(lambda: len(service.frames) == 1 and s.in_flight == 1)
    closing = asyncio.create_task(s.close(drain=BOUND_S))
    done, _ = await asyncio.wait({closing}, timeout=0.3)
    assert not done  # waiting for the reply (it cannot finish while the server holds it)
    await asyncio.to_thread(service.release)
    await asyncio.wait_for(closing, BOUND_S)
    assert (await next_event(s)).kind == "result"
    s2 = AsyncStream(service.url)
    await s2.start()
    s2.send(RGB, frame_id="b")
    await until(lambda: s2.in_flight == 1)
    await s2.close()  # no drain: its reply is not waited for
    ev = await next_event(s2)
    assert (ev.kind, ev.frame_id) == ("lost", "b") and s2.in_flight == 0


# ----------------------------------------------------------------------------------------------
# the thread-based Stream


def test_sync_stream_events_and_stats(service):
    s = Stream(service.url, outputs=["mask"])
    with s:
        assert s.session_id == "s1" and s.stream.connected
        s.send(RGB, frame_id="x", stamp=5.0)
        ev = s.get(timeout=BOUND_S)
        assert (ev.kind, ev.frame_id, ev.stamp) == ("result", "x", 5.0)
        t = time.time()
        s.send(RGB)
        ev = s.get(timeout=BOUND_S)
        assert abs(ev.stamp - t) < 5 and s.stats["result"] == 2 and s.stats is not s.stream.stats
        assert s.get(timeout=0.01) is None
        assert list(s.events(timeout=0.05)) == []  # nothing within the timeout: the iteration ends
    assert list(s.events(timeout=BOUND_S)) == []  # closed: the end
    s.close()  # twice is fine


def test_sync_stream_events_iterates_until_closed(service):
    got = []
    with Stream(service.url) as s:
        for i in range(3):
            s.send(RGB, frame_id=str(i))
            wait_for(lambda: s.stats["result"] == i + 1)
        for ev in s.events(timeout=BOUND_S):
            got.append(ev.frame_id)
            if len(got) == 3:
                break
    assert got == ["0", "1", "2"]


def test_sync_stream_callback(service):
    got = []
    with Stream(service.url, on_event=got.append) as s:
        s.send(RGB)
        wait_for(lambda: len(got) == 1)
        assert s.get(timeout=0.01) is None
    assert got[0].kind == "result"


def test_sync_stream_refused_at_start_raises_and_cleans_up(service):
    service.hellos = [{"type": "error", "error": {"code": "unauthorized", "message": "key", "retryable": False}}]
    s = Stream(service.url)
    with pytest.raises(StreamConfigError, match="^unauthorized: key$"):
        s.start()
    assert s._loop is None and not s._thread.is_alive()
    s.close()  # nothing to close


def test_sync_send_after_a_later_final_refusal_is_logged_not_raised(service, caplog):
    service.script = ["drop"]
    service.hellos = [{"type": "ready", "session_id": "s1", "config": {}},
                      {"type": "error", "error": {"code": "unauthorized", "message": "key revoked", "retryable": False}}]
    with caplog.at_level(logging.WARNING, logger="silica.stream"), Stream(service.url) as s:
        s.send(RGB)
        wait_for(lambda: s.stats["error"] == 1, "the refusal")
        s.send(RGB)  # the robot's loop does not die on it
        wait_for(lambda: any(r.getMessage().startswith("stream send failed") for r in caplog.records))
    assert [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING] == [
        "stream send failed: unauthorized: key revoked"]


def test_image_sent_as_png_when_asked_is_lossless(service):
    img = Image.fromarray(RGB)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    with Stream(service.url, image_encoding="png") as s:
        s.send(RGB)
        wait_for(lambda: len(service.frames) == 1)
    assert service.frames[0][1]["image"] == codecs.encode_png_rgb(RGB)


# ----------------------------------------------------------------------------------------------
# pings, the in-flight window, the image size, depth encodings, edge fusion


async def test_a_ping_without_an_answer_times_out_and_stray_pongs_are_ignored(service):
    async with AsyncStream(service.url) as s:
        assert await s.ping() > 0  # (answered twice: the second pong is ignored)
        s.send(RGB)
        assert (await next_event(s)).kind == "result"  # (after the second pong, on the same socket)
        service.pong = False
        with pytest.raises(asyncio.TimeoutError):
            await s.ping(timeout=0.2)
        service.script = ["noise"]  # a pong while none is awaited
        s.send(RGB)
        assert (await next_event(s)).kind == "result"


async def test_constructor_refusals():
    with pytest.raises(ValueError, match=r"^depth_encoding must be one of png16, u16\.zst, jxl16, npy, not 'tiff'$"):
        AsyncStream("http://h", depth_encoding="tiff")
    with pytest.raises(ValueError, match=r"^image_size must be None or 'model', not 'half'$"):
        AsyncStream("http://h", image_size="half")
    with pytest.raises(ValueError, match=r"^max_in_flight must be at least 1 \(or None for no bound\)$"):
        AsyncStream("http://h", max_in_flight=0)
    assert AsyncStream("http://h").max_in_flight == 2 and AsyncStream("http://h", max_in_flight=None).max_in_flight \
        is None


async def test_the_window_holds_newer_frames_until_a_reply_makes_room(service):
    service.script = ["hold", "hold", "result", "result"]
    async with AsyncStream(service.url, max_in_flight=2) as s:
        s.send(RGB, frame_id="a")
        await until(lambda: len(service.frames) == 1)
        s.send(RGB, frame_id="b")
        await until(lambda: len(service.frames) == 2)
        s.send(RGB, frame_id="c")  # two unanswered: it waits in the outbox
        done, _ = await asyncio.wait({asyncio.ensure_future(until(lambda: len(service.frames) == 3))}, timeout=0.3)
        assert not done and s.in_flight == 2  # (it cannot go while both are held)
        await asyncio.to_thread(service.release)
        await until(lambda: len(service.frames) == 3, "c sent once there was room")
        kinds = [(await next_event(s)).frame_id for _ in range(3)]
    assert sorted(kinds) == ["a", "b", "c"]
    service.frames.clear()
    service.script = ["hold"] * 3
    async with AsyncStream(service.url, max_in_flight=None) as s:  # no bound: each frame goes at once
        for i in range(3):
            s.send(RGB, frame_id=str(i))
            await until(lambda: len(service.frames) == i + 1)
        assert s.in_flight == 3


async def test_images_sent_at_the_models_size(service):
    service.hellos = [{"type": "ready", "session_id": "s1", "config": {}, "model": {"processing_resolution": 16}}]
    async with AsyncStream(service.url, image_size="model", image_encoding="png") as s:
        assert s.server_model == {"processing_resolution": 16}
        s.send(RGB)
        await next_event(s)
    assert codecs.decode_image(service.frames[0][1]["image"]).shape == (12, 16, 3)  # long edge 16, aspect kept
    service.frames.clear()
    async with AsyncStream(service.url, image_encoding="png") as s:  # not asked: as given
        s.send(RGB)
        await next_event(s)
    assert codecs.decode_image(service.frames[0][1]["image"]).shape == (24, 32, 3)


@pytest.mark.parametrize("encoding", ["png16", "u16.zst"])
async def test_depth_arrays_travel_as_integer_units(service, encoding):
    depth_mm = np.full((24, 32), 1234.0)
    depth_mm[0, 0] = 0.0
    async with AsyncStream(service.url, depth_units="mm", depth_encoding=encoding) as s:
        s.send(RGB, depth_mm)
        await next_event(s)
    blob = service.frames[0][1]["depth"]
    if encoding == "png16":
        assert blob.startswith(codecs.PNG_MAGIC)
        got = codecs.decode_depth_png16(blob)
    else:
        assert blob.startswith(codecs.ZSTD_MAGIC)
        units = codecs.decode_npy(blob)
        assert units.dtype == np.uint16 and units[1, 1] == 1234 and units[0, 0] == 0  # millimetres, 0 = none
        got = codecs.decode_depth_u16zst(blob)
    assert got[1, 1] == pytest.approx(1.234) and np.isnan(got[0, 0])


async def test_edge_fusion_asks_for_the_maps_keeps_the_depth_and_reports_what_it_cannot_fuse(service):
    from silica_client.edge import edge_formats

    service.info = {"outputs": {"glass_prob": {}, "depth_map": {}, "mask": {}}}
    depth = np.full((24, 32), 1.5)
    async with AsyncStream(service.url, edge_fusion=True, depth_units="m", intrinsics=(30, 30, 16, 12),
                           outputs=["mask", "fused_depth"]) as s:
        assert s.config["outputs"] == ["glass_prob", "depth_map"] and s.config["resolution"] == "model"
        assert s.config["formats"] == {o: edge_formats()[o] for o in ("glass_prob", "depth_map")}
        assert "intrinsics" not in s.config  # the intrinsics, like the depth, stay on the robot
        for i in range(2):  # the fake answers without maps: fusion here fails, for each frame
            s.send(RGB, depth, frame_id=f"e{i}")
            ev = await next_event(s)
            assert (ev.kind, ev.frame_id, ev.error) == ("error", f"e{i}", {
                "code": "client_fusion_error",
                "message": "the result has no 'maps' description: it was not asked for at resolution=model"})
    assert all("depth" not in blobs for _, blobs in service.frames)  # never sent over the link
    assert s.stats["error"] == 2 and s.stats["result"] == 0


async def test_edge_fusion_needs_the_services_info(service):
    s = AsyncStream(service.url, edge_fusion=True, depth_units="m")
    with pytest.raises(SilicaClientError, match=rf"^edge fusion needs {service.url}/v1/info: 404 no info here$"):
        await s.start()


async def test_the_backoff_is_waited(service):
    busy = {"type": "error", "error": {"code": "not_ready", "message": "loading", "retryable": True}}
    service.hellos = [busy, busy]
    s = AsyncStream(service.url, max_backoff=1.0)
    s._rng.uniform = lambda _a, b: b
    t0 = time.monotonic()
    async with s:
        assert s.connects == 1 and service.connections == 3
    assert time.monotonic() - t0 >= 0.05 + 0.1  # both backoffs slept in full (a lower bound: never shorter)


def test_sync_stream_before_start_and_its_thread(service):
    s = Stream(service.url, connect_timeout=0.5)  # a short connect timeout still leaves start its time
    assert s.stream is None
    s.close()  # never started: nothing to do
    with s:
        names = {t.name: t for t in threading.enumerate()}
        assert "silica-stream" in names and names["silica-stream"].daemon  # it never keeps the robot alive
        s.send(RGB, seq=77, frame_id="x")
        ev = s.get(timeout=BOUND_S)
        assert (ev.seq, ev.frame_id) == (77, "x") and service.frames[-1][0]["seq"] == 77
    assert s._q.get_nowait() is None  # closed: the end-of-stream marker is queued for get() / events()


async def test_a_status_for_a_frame_not_in_flight_keeps_its_own_tags(service):
    service.script = ["stray-status"]
    async with AsyncStream(service.url) as s:
        s.send(RGB, frame_id="mine")
        stray, mine = await next_event(s), await next_event(s)
    assert (stray.kind, stray.seq, stray.frame_id, stray.stamp) == ("expired", 998, "gone", 2.5)
    assert (mine.kind, mine.frame_id) == ("result", "mine")


async def test_unknown_messages_are_logged_at_debug(service, caplog):
    service.script = ["noise"]
    with caplog.at_level(logging.DEBUG, logger="silica.stream"):
        async with AsyncStream(service.url) as s:
            s.send(RGB)
            await next_event(s)
    assert any(r.levelno == logging.DEBUG and r.getMessage().startswith("ignoring stream message {'type': 'news'")
               for r in caplog.records)


@pytest.mark.parametrize("how", ["array", "png", "npy", "path", "jxl"])
async def test_edge_fusion_uses_the_depth_given_to_send_in_any_form(service, tmp_path, how):
    """The fused depth outside glass is the robot's own depth, whichever way it was handed to send()."""
    service.info = {"outputs": {"glass_prob": {}, "depth_map": {}}}
    service.script = ["edge"]
    depth_m = np.linspace(0.5, 3.0, 24 * 32, dtype=np.float32).reshape(24, 32)
    depth_m[0, 0] = 0.0  # no reading: no depth there (outside glass nothing is invented)
    mm = np.rint(depth_m * 1000)
    given = {"array": mm, "png": codecs.encode_depth_png16(depth_m), "npy": codecs.encode_npy(depth_m),
             "jxl": codecs.encode_depth_jxl(depth_m) if how == "jxl" else None}.get(how)
    if how == "path":
        given = tmp_path / "d.png"
        given.write_bytes(codecs.encode_depth_png16(depth_m))
    async with AsyncStream(service.url, edge_fusion=True, depth_units="mm", intrinsics=(30, 31, 16, 12),
                           api_key="k9") as s:
        s.send(RGB, given)
        ev = await next_event(s)
    assert ev.kind == "result", ev.error
    fused = ev.result.fused_depth
    assert fused.shape == (24, 32) and np.isnan(fused[0, 0])
    want = depth_m if how == "npy" else mm / 1000.0  # float metres travel as they are; the rest in millimetres
    np.testing.assert_allclose(fused.ravel()[1:], want.ravel()[1:], atol=1e-6)
    assert ev.result.points is not None and ev.result.mask.shape == (24, 32) and not ev.result.mask.any()
    assert service.http_headers[-1]["authorization"] == "Bearer k9"  # /v1/info asked with the key


def _info_answers_busy(monkeypatch) -> list:
    """Every /v1/info the SDK asks for is answered 503 "busy"; returns the URLs asked."""
    import httpx

    asked = []

    async def get(self, url, **kw):  # noqa: ARG001 (httpx's signature)
        asked.append(url)
        return httpx.Response(503, text="busy")

    monkeypatch.setattr(httpx.AsyncClient, "get", get)
    return asked


async def test_edge_fusion_asks_the_info_of_the_streams_own_origin(monkeypatch):
    asked = _info_answers_busy(monkeypatch)
    for base in ("https://robot.example:8443", "http://10.0.0.2:8000"):
        with pytest.raises(SilicaClientError, match="^edge fusion needs .*: 503 busy$"):
            await AsyncStream(base, edge_fusion=True, depth_units="m").start()
    assert asked == ["https://robot.example:8443/v1/info", "http://10.0.0.2:8000/v1/info"]


# ----------------------------------------------------------------------------------------------
# what a robot sees at the edges: defaults, the link's limits and timeouts, replies that name a frame
# only in part, edge fusion's options (issue 17: each test from a mutant the suite let through)


async def test_before_start_the_stream_has_no_model_facts_and_closes_cleanly():
    s = AsyncStream("http://h")
    assert s.server_model == {} and s.server_model.get("processing_resolution") is None
    await s.close()  # never started: nothing to stop, and the iteration ends
    assert await s.next_event(timeout=BOUND_S) is None


async def test_close_leaves_no_task_behind_and_the_stream_disconnected(service):
    s = AsyncStream(service.url)
    await s.start()
    assert s.connected and any(t.get_name() == "silica-stream" for t in asyncio.all_tasks())
    await s.close()
    assert not s.connected
    assert not any(t.get_name() == "silica-stream" for t in asyncio.all_tasks())  # its task ended with close()


async def test_images_are_sent_as_jpeg_of_quality_90_by_default(service):
    async with AsyncStream(service.url) as s:
        s.send(RGB)
        await next_event(s)
    assert service.frames[0][1]["image"] == codecs.encode_jpeg(RGB, quality=90)  # docs/sdk.md: default 90


async def test_the_image_goes_as_given_unless_the_models_size_is_asked_for(service):
    ready = {"type": "ready", "session_id": "s1", "config": {}, "model": {"processing_resolution": 16}}
    service.hellos = [dict(ready)]
    async with AsyncStream(service.url, image_encoding="png") as s:  # the service says its size; not asked
        assert s.server_model == {"processing_resolution": 16}
        s.send(RGB)
        await next_event(s)
    assert codecs.decode_image(service.frames[0][1]["image"]).shape == (24, 32, 3)


async def test_float16_depth_arrays_are_converted_to_metres_in_float64(service):
    """A float16 depth map in millimetres: its metres are the exact quotient rounded once (float32 on the
    wire), not a float16 division (1234 / 1000 in float16 is 1.234375)."""
    depth_mm = np.full((24, 32), 1234.0, np.float16)
    async with AsyncStream(service.url, depth_units="mm", depth_encoding="npy") as s:
        s.send(RGB, depth_mm)
        await next_event(s)
    got = codecs.decode_depth_npy(service.frames[0][1]["depth"])
    assert got.dtype == np.float32 and got[3, 3] == np.float32(1.234)


async def test_a_status_naming_its_frame_by_seq_alone_keeps_the_tags_the_frame_was_sent_with(service):
    service.script = ["bare-expired"]
    async with AsyncStream(service.url) as s:
        s.send(RGB, frame_id="cam/7", stamp=77.5)
        ev = await next_event(s)
    assert (ev.kind, ev.seq, ev.frame_id, ev.stamp) == ("expired", 0, "cam/7", 77.5) and ev.error is None


async def test_an_error_for_a_frame_not_in_flight_carries_the_services_error(service):
    service.script = ["stray-error"]
    async with AsyncStream(service.url) as s:
        s.send(RGB, frame_id="mine")
        stray, mine = await next_event(s), await next_event(s)
    assert (stray.kind, stray.seq, stray.frame_id, stray.stamp) == ("error", 997, "other", 3.5)
    assert stray.error == {"code": "queue_full", "message": "full", "retryable": True}
    assert (mine.kind, mine.frame_id) == ("result", "mine") and s.stats["error"] == 1 and s.stats["result"] == 1


async def test_the_socket_limits_and_keepalive_asked_of_websockets(service, monkeypatch):
    """64 MiB messages at most, the handshake bounded by connect_timeout, a WebSocket ping every 10 s and
    the link declared dead 20 s without its pong."""
    import inspect

    import websockets.asyncio.client as wsc

    real, asked = wsc.connect, []

    def connect(url, **kw):
        asked.append((url, kw))
        return real(url, **kw)

    monkeypatch.setattr(wsc, "connect", connect)
    async with AsyncStream(service.url, connect_timeout=3.5, api_key="k2") as s:
        pass
    defaults = {k: p.default for k, p in inspect.signature(real).parameters.items() if p.default is not p.empty}
    ((url, kw),) = asked
    used = {**defaults, **kw}  # what websockets works with: a value left out is its default
    headers = {k.lower(): v for k, v in used.pop("additional_headers").items()}  # (names are case-insensitive)
    assert url == s.url and headers == {"authorization": "Bearer k2", "x-api-key": "k2"}
    assert (used["max_size"], used["open_timeout"], used["ping_interval"], used["ping_timeout"]) == (
        64 << 20, 3.5, 10, 20)
    assert used["compression"] is None  # no permessage-deflate offered: frames are JPEG / PNG / zstd already


async def test_a_message_over_64_mib_drops_the_link_and_the_stream_reconnects(service):
    service.script = ["huge"]
    async with AsyncStream(service.url) as s:
        s.send(RGB, frame_id="big")
        ev = await next_event(s)
        assert (ev.kind, ev.frame_id) == ("lost", "big")  # refused unread: its reply died with the link
        await until(lambda: s.connects == 2, "reconnected")
        s.send(RGB)
        assert (await next_event(s)).kind == "result"
    assert service.connections == 2


async def test_a_service_that_never_answers_the_config_is_tried_again_after_connect_timeout(service):
    service.hellos = [{"type": "silent"}] * 100
    s = AsyncStream(service.url, connect_timeout=0.2)
    await s.start(wait=False)
    await until(lambda: service.connections >= 3, "two more tries after the silent ones")
    await s.close()
    assert not s.connected and s.connects == 0


async def test_a_handshake_that_never_completes_is_abandoned_after_connect_timeout():
    """A TCP peer that accepts and never speaks WebSocket: each try gives up after connect_timeout."""
    accepted = []

    async def mute(reader, writer):
        accepted.append(1)
        await reader.read()  # until the client gives up
        writer.close()

    server = await asyncio.start_server(mute, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    s = AsyncStream(f"http://127.0.0.1:{port}", connect_timeout=0.2)
    try:
        await s.start(wait=False)
        await until(lambda: len(accepted) >= 3, "two more tries after the first handshake hung")
    finally:
        await s.close()
        server.close()


async def test_edge_fusion_gives_up_on_an_info_request_after_connect_timeout():
    import httpx

    async def mute(reader, writer):
        await reader.read()
        writer.close()

    server = await asyncio.start_server(mute, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    s = AsyncStream(f"http://127.0.0.1:{port}", edge_fusion=True, depth_units="m", connect_timeout=0.2)
    t0 = time.monotonic()
    try:
        with pytest.raises(httpx.TimeoutException):
            await s.start()
    finally:
        server.close()
    assert time.monotonic() - t0 < 4.0  # its own 0.2 s, not httpx's default 5 s


async def test_edge_fusion_quotes_at_most_200_characters_of_a_refusal(monkeypatch):
    import httpx

    async def get(self, url, **kw):  # noqa: ARG001 (httpx's signature)
        return httpx.Response(502, text="x" * 300)

    monkeypatch.setattr(httpx.AsyncClient, "get", get)
    with pytest.raises(SilicaClientError) as ei:
        await AsyncStream("http://gw", edge_fusion=True, depth_units="m").start()
    assert str(ei.value) == "edge fusion needs http://gw/v1/info: 502 " + "x" * 200


async def test_edge_fusion_rewrites_only_the_scheme_of_the_streams_url(monkeypatch):
    """A path that itself holds a ws:// or wss:// text (a relay's) is kept as it is."""
    asked = _info_answers_busy(monkeypatch)
    for base in ("http://gw/relay/ws://inner/ws://x", "https://gw/relay/wss://inner/wss://x"):
        with pytest.raises(SilicaClientError):
            await AsyncStream(base, edge_fusion=True, depth_units="m").start()
    assert asked == ["http://gw/relay/ws://inner/ws://x/v1/info", "https://gw/relay/wss://inner/wss://x/v1/info"]


async def test_edge_fusion_keeps_only_the_outputs_asked_for_and_fuses_as_asked(service):
    service.info = {"outputs": {"glass_prob": {}, "depth_map": {}}}
    service.script = ["edge", "edge"]
    depth_m = np.linspace(0.5, 3.0, 24 * 32, dtype=np.float32).reshape(24, 32)
    depth_m[0, 0] = 0.0  # no reading there
    async with AsyncStream(service.url, edge_fusion=True, depth_units="m", intrinsics=(30, 31, 16, 12),
                           outputs=["fused_depth"], fusion="fill") as s:
        s.send(RGB, depth_m)
        ev = await next_event(s)
    assert ev.kind == "result", ev.error
    assert set(ev.result.outputs) == {"fused_depth"}  # no mask, no points: not asked for
    assert ev.result.header["fusion"]["mode"] == "fill"  # as asked, not the default
    async with AsyncStream(service.url, edge_fusion=True, depth_units="m", outputs=["fused_depth"]) as s:
        s.send(RGB, depth_m)
        ev = await next_event(s)
    assert ev.result.header["fusion"]["mode"] == "replace"


async def test_a_frame_edge_fusion_cannot_fuse_does_not_cost_the_connection(service):
    service.info = {"outputs": {"glass_prob": {}, "depth_map": {}}}
    service.script = ["result", "edge"]  # the first answer has no maps: fusion fails for it
    async with AsyncStream(service.url, edge_fusion=True, depth_units="m") as s:
        s.send(RGB, np.ones((24, 32)), frame_id="a")
        assert (await next_event(s)).kind == "error"
        s.send(RGB, np.ones((24, 32)), frame_id="b")
        ev = await next_event(s)
        assert (ev.kind, ev.frame_id) == ("result", "b") and s.connects == 1
    assert service.connections == 1


async def test_the_backoff_is_the_capped_exponential_times_the_drawn_jitter(service):
    busy = {"type": "error", "error": {"code": "not_ready", "message": "loading", "retryable": True}}
    service.hellos = [busy, busy]
    s = AsyncStream(service.url, max_backoff=1.0)
    drawn = []

    def uniform(a, b):
        drawn.append((a, b))
        return 3.0  # a factor no real draw gives: only a product waits this long

    s._rng.uniform = uniform
    t0 = time.monotonic()
    async with s:
        assert s.connects == 1 and service.connections == 3
    assert time.monotonic() - t0 >= (0.05 + 0.1) * 3.0 and drawn == [(0.5, 1.0)] * 2


def test_sync_send_stamps_the_frame_when_it_is_called_not_when_the_thread_gets_to_it(service):
    with Stream(service.url) as s:
        busy, go = threading.Event(), threading.Event()

        def block():
            busy.set()
            go.wait(BOUND_S)

        s._loop.call_soon_threadsafe(block)  # the stream's thread is busy
        assert busy.wait(BOUND_S)
        t0 = time.time()
        s.send(RGB)
        t1 = time.time()
        go.set()
        ev = s.get(timeout=BOUND_S)
    assert t0 <= ev.stamp <= t1


def recording_sleeps(monkeypatch) -> list:
    """asyncio.sleep records what it was asked to sleep (and sleeps at most 1 ms)."""
    slept, real = [], asyncio.sleep

    async def sleep(delay, *a, **kw):
        slept.append(delay)
        return await real(min(delay, 0.001), *a, **kw)

    monkeypatch.setattr("silica_client.stream.asyncio.sleep", sleep)
    return slept


async def test_close_with_drain_polls_for_the_replies_every_10_ms(service, monkeypatch):
    service.script = ["hold"]
    async with AsyncStream(service.url) as s:
        s.send(RGB)
        await until(lambda: s.in_flight == 1)
        slept = recording_sleeps(monkeypatch)
        closing = asyncio.create_task(s.close(drain=BOUND_S))
        await until(lambda: slept.count(0.01) >= 2, "close waiting for the reply")
        await asyncio.to_thread(service.release)
        await asyncio.wait_for(closing, BOUND_S)
        monkeypatch.undo()
    assert max(slept) == 0.01 and (await next_event(s)).kind == "result"


async def test_close_without_drain_does_not_wait_for_replies(service, monkeypatch):
    service.script = ["hold"]
    s = AsyncStream(service.url)
    await s.start()
    s.send(RGB, frame_id="h")
    await until(lambda: s.in_flight == 1)
    slept = recording_sleeps(monkeypatch)
    await s.close()
    monkeypatch.undo()
    assert 0.01 not in slept and (await next_event(s)).kind == "lost"


def test_sync_close_without_drain_does_not_wait_for_replies(service, monkeypatch):
    service.script = ["hold"]
    s = Stream(service.url)
    s.start()
    s.send(RGB)
    wait_for(lambda: s.stream.in_flight == 1)
    slept = recording_sleeps(monkeypatch)
    s.close()
    monkeypatch.undo()
    assert 0.01 not in slept and s.get(timeout=BOUND_S).kind == "lost"


async def test_ping_waits_5_s_for_its_pong_and_close_5_s_for_the_connection_to_end(service, monkeypatch):
    """The bounds, as asked of asyncio.wait_for: a ping's default timeout, and how long close() waits for the
    connection task before cancelling it."""
    bounds, real_wait_for = [], asyncio.wait_for

    def recording_wait_for(aw, timeout):
        bounds.append((getattr(aw, "get_name", lambda: type(aw).__name__)(), timeout))
        return real_wait_for(aw, timeout)

    s = AsyncStream(service.url)
    await s.start()
    monkeypatch.setattr("silica_client.stream.asyncio.wait_for", recording_wait_for)
    await s.ping()
    await s.close()
    monkeypatch.undo()
    assert ("Future", 5.0) in bounds and ("silica-stream", 5.0) in bounds


async def test_results_and_statuses_keep_the_connection(service):
    service.script = ["result", "expired", "result", "result"]
    async with AsyncStream(service.url) as s:
        kinds = []
        for i in range(4):
            s.send(RGB, frame_id=f"k{i}")
            kinds.append((await next_event(s)).kind)
        assert kinds == ["result", "expired", "result", "result"]
        assert s.connects == 1 and s.connected
    assert service.connections == 1 and s.stats["lost"] == 0


@pytest.fixture
def sync_bounds(monkeypatch):
    """What the thread-based Stream waits with: (what, timeout) of every Future.result and Thread.join call
    (the robot's thread must never wait unbounded on the stream's)."""
    import concurrent.futures

    calls, robot = [], threading.current_thread()  # only the calling thread's waits (not asyncio's own)
    real_result, real_join = concurrent.futures.Future.result, threading.Thread.join

    def result(self, timeout=None):
        if threading.current_thread() is robot:
            calls.append(("result", timeout))
        return real_result(self, timeout)

    def join(self, timeout=None):
        if threading.current_thread() is robot:
            calls.append((f"join {self.name}", timeout))
        return real_join(self, timeout)

    monkeypatch.setattr(concurrent.futures.Future, "result", result)
    monkeypatch.setattr(threading.Thread, "join", join)
    return calls


def test_sync_start_and_close_wait_bounded(service, sync_bounds):
    s = Stream(service.url, connect_timeout=2.0)
    s.start()
    assert sync_bounds == [("result", 7.0)]  # the session's connect timeout + 5 s
    sync_bounds.clear()
    s.close(drain=0.5)
    assert sync_bounds == [("result", 10.5), ("join silica-stream", 5)]  # drain + 10 s, then the thread 5 s


def test_a_refused_sync_start_cleans_up_with_bounded_waits(service, sync_bounds):
    service.hellos = [{"type": "error", "error": {"code": "unauthorized", "message": "key", "retryable": False}}]
    s = Stream(service.url, connect_timeout=1.0)
    with pytest.raises(StreamConfigError):
        s.start()
    assert sync_bounds == [("result", 6.0), ("result", 10), ("join silica-stream", 5)]


async def test_close_cancels_a_connection_that_does_not_end_in_5_s_and_reports_its_frames_lost(service, monkeypatch):
    """A reply still being decoded (on a worker thread) when close() gives up waiting: the connection task is
    cancelled and every frame still in flight is reported lost, once; then the stream ends."""
    from silica_client import stream as stream_mod

    service.script = ["result", "hold"]
    decoding, go = threading.Event(), threading.Event()
    real_from_document = stream_mod.PredictResult.from_document

    def slow_from_document(*a, **kw):
        decoding.set()
        go.wait(BOUND_S)
        return real_from_document(*a, **kw)

    real_wait_for = asyncio.wait_for

    def impatient_wait_for(aw, timeout):
        if getattr(aw, "get_name", lambda: "")() == "silica-stream":
            raise asyncio.TimeoutError  # as if its 5 s had passed
        return real_wait_for(aw, timeout)

    s = AsyncStream(service.url)
    await s.start()
    monkeypatch.setattr(stream_mod.PredictResult, "from_document", slow_from_document)
    try:
        s.send(RGB, frame_id="a")
        await until(lambda: len(service.frames) == 1)
        s.send(RGB, frame_id="b")
        await until(lambda: len(service.frames) == 2 and decoding.is_set(), "a's reply decoding, b in flight")
        monkeypatch.setattr("silica_client.stream.asyncio.wait_for", impatient_wait_for)
        await s.close()
        lost = [await next_event(s), await next_event(s)]
        assert sorted((e.kind, e.seq, e.frame_id) for e in lost) == [("lost", 0, "a"), ("lost", 1, "b")]
        assert await s.next_event(timeout=BOUND_S) is None and s.stats["lost"] == 2 and s.in_flight == 0
    finally:
        go.set()
        monkeypatch.undo()
    await until(lambda: s._task.done(), "the connection task cancelled")
    assert s.stats["lost"] == 2 and s.stats["result"] == 0  # (reported once: not again by the task's own teardown)


async def test_edge_fusion_asks_the_info_with_the_api_key(service):
    service.info = {"outputs": {"glass_prob": {}, "depth_map": {}}}
    async with AsyncStream(service.url, edge_fusion=True, depth_units="m", api_key="k7"):
        pass
    assert len(service.info_headers) == 1
    assert service.info_headers[0]["authorization"] == "Bearer k7" and service.info_headers[0]["x-api-key"] == "k7"


@pytest.mark.parametrize("how", ["png", "npy-units", "jxl"])
async def test_edge_fusion_reads_depth_files_in_the_streams_own_scale(service, how):
    """A TUM-style depth file (5000 units per metre) given to send(): the fused depth is in metres."""
    service.info = {"outputs": {"glass_prob": {}, "depth_map": {}}}
    service.script = ["edge"]
    depth_m = np.linspace(0.5, 3.0, 24 * 32, dtype=np.float32).reshape(24, 32)
    units = np.rint(depth_m * 5000).astype(np.uint16)
    given = {"png": lambda: codecs.encode_depth_png16(depth_m, 5000.0),
             "npy-units": lambda: codecs.encode_npy(units),
             "jxl": lambda: codecs.encode_depth_jxl(depth_m, 5000.0)}[how]()
    async with AsyncStream(service.url, edge_fusion=True, depth_scale=5000) as s:
        s.send(RGB, given)
        ev = await next_event(s)
    assert ev.kind == "result", ev.error
    np.testing.assert_allclose(ev.result.fused_depth, units / 5000.0, atol=1e-6)  # no glass: the sensor's own


def held_encoding(s: AsyncStream, frame_id: str):
    """Make the stream's encoding of the frame ``frame_id`` wait (on its worker thread) for the returned
    ``go`` event, the first time only; ``encoding`` is set once it waits."""
    encoding, go, real = threading.Event(), threading.Event(), s._encode
    held = []

    def encode(p):
        if p.frame_id == frame_id and not held:
            held.append(p)
            encoding.set()
            go.wait(BOUND_S)
        return real(p)

    s._encode = encode
    return encoding, go


async def a_in_flight_b_being_encoded(service):
    """A started stream whose frame "a" is held by the service and whose frame "b" is held in its encoding;
    returns the stream and the event that lets b's encoding go on."""
    service.script = ["hold"]
    s = AsyncStream(service.url)
    await s.start()
    encoding, go = held_encoding(s, "b")
    s.send(RGB, frame_id="a")
    await until(lambda: len(service.frames) == 1, "a sent")
    s.send(RGB, frame_id="b")
    await until(encoding.is_set, "b being encoded")
    return s, go


async def test_a_frame_being_encoded_when_the_link_drops_is_sent_on_the_next_connection(service):
    s, go = await a_in_flight_b_being_encoded(service)
    try:
        await asyncio.to_thread(service.drop_held)
        lost = await next_event(s)
        assert (lost.kind, lost.frame_id) == ("lost", "a")
        await until(lambda: s.connects == 2, "reconnected")
        ev = await next_event(s)
        assert (ev.kind, ev.frame_id) == ("result", "b")  # taken off the outbox, put back first in line
        assert [h["frame_id"] for h, _ in service.frames] == ["a", "b"] and s.stats["dropped"] == 0
    finally:
        go.set()
        await s.close()


async def test_close_with_drain_waits_for_a_frame_being_encoded(service):
    s = AsyncStream(service.url)
    await s.start()
    encoding, go = held_encoding(s, "c")
    s.send(RGB, frame_id="c")
    await until(encoding.is_set, "c being encoded")
    assert s.in_flight == 0  # neither in flight nor in the outbox: being encoded
    closing = asyncio.create_task(s.close(drain=BOUND_S))
    done, _ = await asyncio.wait({closing}, timeout=0.3)
    assert not done  # waiting for it (it cannot be sent while its encoding is held)
    go.set()
    await asyncio.wait_for(closing, BOUND_S)
    ev = await next_event(s)
    assert (ev.kind, ev.frame_id) == ("result", "c") and s.stats["sent"] == 1


async def test_closing_while_a_frame_is_encoded_reports_it_dropped(service):
    s = AsyncStream(service.url)
    await s.start()
    encoding, go = held_encoding(s, "d")
    s.send(RGB, frame_id="d")
    await until(encoding.is_set, "d being encoded")
    try:
        await s.close()  # no drain: it is never sent
        ev = await next_event(s)
        assert (ev.kind, ev.frame_id) == ("dropped", "d") and s.stats["sent"] == 0
        assert await s.next_event(timeout=BOUND_S) is None
    finally:
        go.set()


async def test_the_frame_put_back_goes_before_a_newer_one_and_a_lost_frame_is_not_sent_again(service):
    """a in flight, b being encoded, c in the outbox when the link drops: a is lost (never sent again), and
    the next connection gets b, then c."""
    s, go = await a_in_flight_b_being_encoded(service)
    try:
        s.send(RGB, frame_id="c")  # waits in the outbox (b is not there to be replaced)
        await asyncio.to_thread(service.drop_held)
        assert (await next_event(s)).frame_id == "a"
        got = [await next_event(s), await next_event(s)]
        assert [(e.kind, e.frame_id) for e in got] == [("result", "b"), ("result", "c")]
        assert [h["frame_id"] for h, _ in service.frames] == ["a", "b", "c"]
    finally:
        go.set()
        await s.close()


async def test_a_frame_lost_with_the_link_is_not_sent_again_on_the_next(service):
    service.script = ["drop"]
    async with AsyncStream(service.url) as s:
        s.send(RGB, frame_id="gone")
        assert (await next_event(s)).kind == "lost"
        await until(lambda: s.connects == 2, "reconnected")
        s.send(RGB, frame_id="next")
        assert (await next_event(s)).frame_id == "next"
    assert [h["frame_id"] for h, _ in service.frames] == ["gone", "next"]


async def test_a_frame_that_cannot_be_encoded_leaves_nothing_to_put_back_or_drop(service):
    async with AsyncStream(service.url) as s:  # no depth units: the array cannot be encoded
        s.send(RGB, np.ones((24, 32), np.float32), frame_id="bad")
        assert (await next_event(s)).kind == "error"
    assert await s.next_event(timeout=BOUND_S) is None  # closed cleanly: no "dropped" for it, nothing else
    assert s.stats["error"] == 1 and s.stats["dropped"] == 0 and s.stats["sent"] == 0
