"""HTTP clients are balanced against each other: each client (API key, else address) is its own
round-robin lane, so one client's backlog does not make another's frame wait behind all of it."""

from __future__ import annotations

import asyncio
import io
from types import SimpleNamespace

import httpx
import pytest
from PIL import Image
from service_helpers import ProxyPipeline, async_wait_until, make_settings
from starlette.requests import Request

from app.http.auth import ApiKeys, client_identity
from app.main import create_app


def _jpeg(w: int, h: int) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (w, h), (120, 90, 60)).save(buf, format="JPEG")
    return buf.getvalue()


def _position_of_the_light_client(srv, proxy) -> int:
    heavy, light = _jpeg(64, 48), _jpeg(50, 40)

    async def go():
        async with httpx.AsyncClient(base_url=srv.url, timeout=60) as c:
            def post(body, key):
                return asyncio.create_task(c.post("/v1/predict", content=body,
                                                  headers={"Content-Type": "image/jpeg", "X-API-Key": key}))

            scheduler = srv.app.state.runtime.service.scheduler
            proxy.hold()  # A's six frames are in (one in the model, five queued) before B sends one
            backlog = [post(heavy, "key-a") for _ in range(6)]
            await asyncio.to_thread(proxy.wait_entered)
            await async_wait_until(lambda: scheduler.depth == 5, "A's backlog queued")
            light_one = post(light, "key-b")
            await async_wait_until(lambda: scheduler.depth == 6, "B's frame queued")
            proxy.release()
            rs = await asyncio.gather(light_one, *backlog)
            assert [r.status_code for r in rs] == [200] * 7

    asyncio.run(go())
    assert srv.app.state.runtime.service.scheduler._lanes == {}  # per-client lanes go when they empty
    sizes = proxy.computed_sizes()
    assert sorted(sizes) == sorted([(40, 50)] + [(48, 64)] * 6)  # (h, w)
    return sizes.index((40, 50))


@pytest.mark.parametrize("mode", ["client", "shared"])
def test_a_light_client_is_not_queued_behind_a_heavy_one(small_pipeline, loopback, mode):
    proxy = ProxyPipeline(small_pipeline)
    srv = loopback(create_app(make_settings(max_batch_size=1, max_batch_delay_ms=0, http_fairness=mode,
                                            api_keys=["key-a", "key-b"]), pipeline=proxy))
    pos = _position_of_the_light_client(srv, proxy)
    if mode == "client":  # A's frame in the model, then one of A's and B's in turn: B's is the third computed
        assert pos == 2, f"B's frame computed {pos + 1}th of 7"
    else:  # one shared lane is first come, first served: B waits for A's whole backlog
        assert pos == 6


def _request(headers: dict, host: str | None, keys: list[str]) -> Request:
    app = SimpleNamespace(state=SimpleNamespace(api_keys=ApiKeys(keys)))
    scope = {"type": "http", "headers": [(k.lower().encode(), v.encode()) for k, v in headers.items()],
             "client": (host, 5000) if host else None, "app": app}
    return Request(scope)


def test_client_identity_is_the_checked_key_else_the_address():
    with_key = _request({"X-API-Key": "secret-a"}, "10.0.0.1", ["secret-a", "secret-b"])
    same_key_elsewhere = _request({"Authorization": "Bearer secret-a"}, "10.0.0.2", ["secret-a", "secret-b"])
    other_key = _request({"X-API-Key": "secret-b"}, "10.0.0.1", ["secret-a", "secret-b"])
    assert client_identity(with_key) == client_identity(same_key_elsewhere) != client_identity(other_key)
    assert "secret" not in client_identity(with_key)
    # keys not configured: a made-up key buys no lane of its own, the address decides
    assert client_identity(_request({"X-API-Key": "made-up-1"}, "10.0.0.1", [])) == \
        client_identity(_request({"X-API-Key": "made-up-2"}, "10.0.0.1", [])) == "addr:10.0.0.1"
    assert client_identity(_request({}, None, [])) == "addr:unknown"
