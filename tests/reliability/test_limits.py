"""Limits that could be walked around (issue 26), on a real uvicorn with both HTTP parsers where the parser
matters: the stream cap against many handshakes at once, admission counting the size a frame's outputs are
made at, the API key in a query string kept out of the logs, and the method label of the request metrics."""

from __future__ import annotations

import asyncio
import logging
import re
import threading

import httpx
import orjson
import pytest

from silica_harness.corpus import RAW_SETTINGS, _png_chunk, depth_png16, frame, http_head, png
from silica_harness.loopback import LoopbackServer as Loopback
from silica_harness.pipeline_proxy import ProxyPipeline
from silica_harness.rawhttp import exchange
from silica_protocol import wire

from .conftest import make_app

PARSERS = ("httptools", "h11")


async def _flood_streams(url: str, n: int) -> list[dict]:
    """``n`` WebSocket handshakes completed at once, and only then a config on each: the first message of each."""
    from websockets.asyncio.client import connect

    sockets = await asyncio.gather(*(connect(url, open_timeout=20, max_size=None) for _ in range(n)))
    try:
        config = orjson.dumps({"outputs": ["mask"], "deadline_ms": 30000}).decode()
        await asyncio.gather(*(ws.send(config) for ws in sockets), return_exceptions=True)
        firsts = await asyncio.gather(*(asyncio.wait_for(ws.recv(), 20) for ws in sockets))
        return [orjson.loads(m) for m in firsts]
    finally:
        await asyncio.gather(*(ws.close() for ws in sockets), return_exceptions=True)


def test_stream_cap_holds_against_handshakes_that_send_their_config_later(small_pipeline):
    """12 sockets open before any config is sent, with SILICA_MAX_STREAMS=4: 4 sessions, 8 `too_many_streams`
    (the cap used to be checked before the config was read and the session counted after it: all 12 ready)."""
    with Loopback(make_app(small_pipeline, max_streams=4)) as srv:
        firsts = asyncio.run(_flood_streams(srv.url.replace("http", "ws") + "/v1/stream", 12))
        kinds = sorted(m["type"] if m["type"] == "ready" else m["error"]["code"] for m in firsts)
        assert kinds == ["ready"] * 4 + ["too_many_streams"] * 8, kinds
        assert all(m["error"]["retryable"] for m in firsts if m["type"] == "error")
        # the refused ones left no slot behind: once the sessions close, 4 new ones fit again
        firsts = asyncio.run(_flood_streams(srv.url.replace("http", "ws") + "/v1/stream", 4))
        assert [m["type"] for m in firsts] == ["ready"] * 4, firsts


def _depth_png(h: int, w: int) -> bytes:
    """A flat 16-bit depth PNG of any size, made by hand (zlib of one row repeated)."""
    import struct
    import zlib

    row = b"\x00" + (1500).to_bytes(2, "big") * w
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib.compress(row * h, 6)) \
        + _png_chunk(b"IEND", b"")


@pytest.mark.parametrize("way", ["http", "stream"])
def test_admission_counts_the_size_the_outputs_are_made_at(small_pipeline, way):
    """A 100x100 image with an 800x800 depth is answered at 800x800 (the image sent downsized): it holds
    640,000 pixels of the budget while it is computed, not the image's 10,000 (a 790x790 image with a
    6320x6320 depth was admitted as 0.62 Mpx and answered with 40 Mpx outputs)."""
    from PIL import Image

    from silica_harness.corpus import _save

    image = _save(Image.new("RGB", (100, 100), (90, 120, 150)), "PNG")
    depth = _depth_png(800, 800)
    proxy = ProxyPipeline(small_pipeline, hold=True)
    with Loopback(make_app(proxy, max_pixels=5_000_000, max_pixels_in_flight=5_000_000)) as srv:
        result = {}

        def send():
            if way == "http":
                r = httpx.post(srv.url + "/v1/predict", files={"image": ("a.png", image, "image/png"),
                                                               "depth": ("d.png", depth, "image/png")},
                               data={"outputs": "mask"}, timeout=60)
                result["status"], result["size"] = r.status_code, r.json()["image"]
            else:
                from websockets.sync.client import connect

                with connect(srv.url.replace("http", "ws") + "/v1/stream", max_size=None) as ws:
                    ws.send(orjson.dumps({"outputs": ["mask"], "deadline_ms": 60000}).decode())
                    assert orjson.loads(ws.recv(20))["type"] == "ready"
                    ws.send(frame(image, depth))
                    head, _ = wire.unpack(ws.recv(60))
                    result["status"], result["size"] = 200, head["image"]

        t = threading.Thread(target=send)
        t.start()
        try:
            proxy.wait_entered(1, timeout=60)
            held = srv.metric("silica_pixels_in_flight")
        finally:
            proxy.release()
            t.join(60)
        assert result == {"status": 200, "size": {"height": 800, "width": 800}}, result
        assert held == 800 * 800, held
        assert srv.wait_metric("silica_pixels_in_flight", 0, timeout=10) == 0


def test_api_key_in_the_query_string_is_never_logged(small_pipeline):
    """uvicorn's access log and its WebSocket lines write the path with its query string: an `api_key`
    there (browsers cannot set WebSocket headers) used to be logged verbatim, for the stream and for
    refused predicts. Now its value is `[redacted]` in every log line."""
    secret = "s3cr3t-key-26"
    app = make_app(small_pipeline, api_keys=secret, access_log=True, log_level="info")
    seen: list[str] = []

    class Collect(logging.Handler):
        def emit(self, record):
            seen.append(record.getMessage())

    handler = Collect(level=logging.DEBUG)
    loggers = [logging.getLogger(n) for n in ("uvicorn.access", "uvicorn.error", "uvicorn")]
    with Loopback(app, access_log=True, log_level="info") as srv:
        for lg in loggers:
            lg.addHandler(handler)
        try:
            httpx.post(srv.url + f"/v1/predict?api_key={secret}&seq=1", files={"image": ("a.png", png(), "image/png")})
            httpx.get(srv.url + f"/v1/info?x=1&api_key={secret}")
            from websockets.sync.client import connect

            with connect(srv.url.replace("http", "ws") + f"/v1/stream?api_key={secret}") as ws:
                ws.send(orjson.dumps({"outputs": ["mask"]}).decode())
                assert orjson.loads(ws.recv(20))["type"] == "ready"
        finally:
            for lg in loggers:
                lg.removeHandler(handler)
    lines = "\n".join(seen)
    assert "/v1/predict?api_key=[redacted]&seq=1" in lines and "/v1/info?x=1&api_key=[redacted]" in lines, lines
    assert "/v1/stream?api_key=[redacted]" in lines, lines
    assert secret not in lines, lines


@pytest.mark.parametrize("parser", PARSERS)
def test_request_metrics_have_a_bounded_method_label(small_pipeline, parser):
    """300 requests with made-up method tokens: h11 takes any token as a method and each used to become a
    new `silica_requests_total` series (/metrics 21 -> 94 KB); now they are all `method="other"`."""
    with Loopback(make_app(small_pipeline, http_parser=parser, **RAW_SETTINGS)) as srv:
        before = len(httpx.get(srv.url + "/metrics").content)
        for i in range(300):
            exchange(srv.port, http_head(f"X{i:03d}Q", "/healthz", {"Connection": "close"}), timeout=10)
        text = httpx.get(srv.url + "/metrics").text
    methods = set(re.findall(r'^silica_requests_total\{[^}]*method="([^"]*)"', text, re.M))
    assert methods <= {"GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS", "TRACE", "CONNECT", "other"}, methods
    assert len(text.encode()) < before + 4096, (before, len(text.encode()))


def test_depth_png_helper_is_a_real_png():
    from silica_protocol.wire.codecs import decode_units_png16

    assert decode_units_png16(_depth_png(3, 5)).tolist() == [[1500] * 5] * 3
    assert decode_units_png16(depth_png16(2, 2)).shape == (2, 2)
