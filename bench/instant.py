"""The instant model: the real pipeline whose ``forward`` returns cached maps, and the real service around it.

``InstantPipeline`` keeps everything of the pipeline it wraps (``prepare``, ``finish``, ``info``, the
profile) except ``forward``: the first batch of each padded size runs the real model once, every later
call returns those maps at once. What is left of a request's cost is then the service's own CPU work:
decoding, ``prepare``, ``finish``, geometry, encoding and the HTTP stack. ``bench/ceiling.py`` starts this
file as the server under test::

    python bench/instant.py --port 8123 [--cpu-workers 2] [--model-seconds 0]
    python bench/instant.py --port 8123 --floor answer.bin   # the bare HTTP stack: every POST answered with a file

It imports ``app`` and ``silica_core`` from wherever Python finds them, so the same file serves a copy of
another commit when ``PYTHONPATH`` points at that copy (``ceiling.py --baseline REF``).
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path


class InstantPipeline:
    """A pipeline whose ``forward`` returns cached maps (one real call per padded size)."""

    def __init__(self, pipe, *, model_seconds: float = 0.0):
        self._pipe = pipe
        self._cache: dict = {}
        self._lock = threading.Lock()
        self.model_seconds = model_seconds  # > 0: sleep this long per call (a stand-in GPU that is busy)
        self.calls = 0

    def __getattr__(self, name):
        return getattr(self._pipe, name)

    def forward(self, batch, **kw):
        key = batch[0].batch_key
        with self._lock:
            self.calls += 1
            maps = self._cache.get(key)
            if maps is None:
                maps = self._cache[key] = self._pipe.forward(batch[:1], **kw)[0]
        if self.model_seconds:
            time.sleep(self.model_seconds)
        return [maps] * len(batch)


def floor_app(answer: bytes):
    """A bare ASGI app that reads each request's whole body and answers it with ``answer``: the HTTP stack's
    own cost (uvicorn, its parser and the service's connection layer), with no framework and no work."""

    async def app(scope, receive, send):
        if scope["type"] == "lifespan":
            while True:
                msg = await receive()
                await send({"type": msg["type"] + ".complete"})
                if msg["type"] == "lifespan.shutdown":
                    return
        if scope["type"] != "http":
            return
        more = True
        while more:
            msg = await receive()
            more = msg.get("more_body", False) and msg["type"] == "http.request"
        await send({"type": "http.response.start", "status": 200,
                    "headers": [(b"content-type", b"application/x-silica"),
                                (b"content-length", str(len(answer)).encode())]})
        await send({"type": "http.response.body", "body": answer})

    return app


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--cpu-workers", type=int, default=0, help="SILICA_CPU_WORKERS (0 = the service's default)")
    ap.add_argument("--max-batch-size", type=int, default=4)
    ap.add_argument("--model-seconds", type=float, default=0.0)
    ap.add_argument("--floor", type=Path, default=None,
                    help="serve floor_app answering with this file's bytes instead of the service")
    a = ap.parse_args()

    import uvicorn

    from app.main import create_app
    from app.settings import Settings
    from silica_core.model.pipeline import SilicaPipeline

    settings = Settings(host=a.host, port=a.port, cpu_workers=a.cpu_workers, max_batch_size=a.max_batch_size,
                        log_level="warning", access_log=False)
    if a.floor is not None:
        app = floor_app(a.floor.read_bytes())
    else:
        pipe = InstantPipeline(SilicaPipeline.from_pretrained(device="cpu"), model_seconds=a.model_seconds)
        app = create_app(settings, pipeline=pipe)
    import app as served

    # the service's own uvicorn config (its HTTP protocol, WebSocket settings), where the tree served has one
    if not (Path(served.__file__).parent / "protocol.py").exists():
        uvicorn.run(app, host=a.host, port=a.port, log_level="warning", access_log=False, lifespan="on")
        return
    from app.http.connection import uvicorn_config

    uvicorn.Server(uvicorn_config(app, settings)).run()


if __name__ == "__main__":
    main()
