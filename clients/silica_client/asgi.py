"""Run the SDK against an ASGI app in the same process (tests, notebooks, embedding).

``httpx.ASGITransport`` neither runs the app's lifespan (where the service loads its model) nor
works with the sync ``httpx.Client``; these two helpers fill both gaps::

    with SyncASGITransport(create_app()) as t:
        client = SilicaClient("http://silica", transport=t)

    async with lifespan(app):
        client = AsyncSilicaClient("http://silica", transport=httpx.ASGITransport(app))
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from typing import Any

import httpx


@contextlib.asynccontextmanager
async def lifespan(app: Any, timeout: float = 120.0):
    """Drive the ASGI lifespan protocol: startup before the block, shutdown after it."""
    to_app: asyncio.Queue = asyncio.Queue()
    from_app: asyncio.Queue = asyncio.Queue()

    async def receive():
        return await to_app.get()

    async def send(msg):
        await from_app.put(msg)

    task = asyncio.create_task(app({"type": "lifespan", "asgi": {"version": "3.0"}, "state": {}}, receive, send))
    await to_app.put({"type": "lifespan.startup"})
    msg = await asyncio.wait_for(from_app.get(), timeout)
    if msg["type"] == "lifespan.startup.failed":
        raise RuntimeError(f"app startup failed: {msg.get('message')}")
    try:
        yield app
    finally:
        await to_app.put({"type": "lifespan.shutdown"})
        try:
            await asyncio.wait_for(from_app.get(), timeout)
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task


class SyncASGITransport(httpx.BaseTransport):
    """A sync httpx transport that serves requests from an ASGI app on a private event-loop thread
    (lifespan included). Use as a context manager or call :meth:`close`."""

    def __init__(self, app: Any, *, run_lifespan: bool = True, startup_timeout: float = 120.0):
        self.app = app
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="asgi-transport", daemon=True)
        self._thread.start()
        self._inner = httpx.ASGITransport(app)
        self._lifespan = None
        if run_lifespan:
            self._lifespan = lifespan(app, startup_timeout)
            self._call(self._lifespan.__aenter__(), startup_timeout)

    def _call(self, coro, timeout=None):
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    def __enter__(self) -> "SyncASGITransport":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        body = request.read()

        async def run():
            areq = httpx.Request(request.method, request.url, headers=request.headers, content=body,
                                 extensions=request.extensions)
            resp = await self._inner.handle_async_request(areq)
            content = await resp.aread()
            return resp.status_code, resp.headers, content

        status, headers, content = self._call(run())
        headers = [(k, v) for k, v in headers.multi_items() if k.lower() != "content-encoding"]
        return httpx.Response(status, headers=headers, content=content, request=request)

    def close(self) -> None:
        if self._loop.is_closed():
            return
        if self._lifespan is not None:
            with contextlib.suppress(Exception):
                self._call(self._lifespan.__aexit__(None, None, None), 30)
            self._lifespan = None
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5)
        self._loop.close()
