"""permessage-deflate (RFC 7692) is declined by default: stream frames and results are JPEG / PNG / zstd
already, and deflating them again cost the server about as much CPU per frame as decoding the depth."""

from __future__ import annotations

import asyncio

import orjson
import pytest
from client_helpers import make_app

from silica_harness.loopback import LoopbackServer


async def _extensions(url: str) -> tuple[str | None, dict]:
    from websockets.asyncio.client import connect

    # a client that offers deflate, as the websockets library and browsers do by default
    async with connect(url.replace("http", "ws") + "/v1/stream", compression="deflate") as ws:
        offered = ws.request.headers.get("Sec-WebSocket-Extensions")
        assert offered and "permessage-deflate" in offered
        await ws.send(orjson.dumps({"outputs": ["mask"]}).decode())
        ready = orjson.loads(await asyncio.wait_for(ws.recv(), 30))
        return ws.response.headers.get("Sec-WebSocket-Extensions"), ready


@pytest.mark.parametrize("deflate", [False, True])
def test_the_server_declines_deflate_unless_asked(small_pipeline, deflate):
    with LoopbackServer(make_app(small_pipeline, ws_deflate=deflate)) as srv:
        accepted, ready = asyncio.run(_extensions(srv.url))
    assert ready["type"] == "ready"
    if deflate:
        assert accepted and "permessage-deflate" in accepted
    else:
        assert accepted is None


def test_the_sdk_stream_does_not_offer_deflate(small_pipeline, monkeypatch):
    import websockets.asyncio.client as wsc

    from silica_client import AsyncSilicaClient

    seen = []
    real = wsc.connect

    def spy(*args, **kw):
        seen.append(kw.get("compression", "deflate"))
        return real(*args, **kw)

    monkeypatch.setattr(wsc, "connect", spy)

    async def go(url):
        async with AsyncSilicaClient(url) as client:
            async with client.stream(outputs=["mask"]) as stream:
                await asyncio.wait_for(stream._connected.wait(), 30)
                return stream.session_id

    with LoopbackServer(make_app(small_pipeline, ws_deflate=True)) as srv:
        ready = asyncio.run(go(srv.url))
    assert ready and seen == [None]
