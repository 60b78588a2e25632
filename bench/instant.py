"""The instant model: the real pipeline whose ``forward`` returns cached maps, and the real service around it.

``InstantPipeline`` keeps everything of the pipeline it wraps (``prepare``, ``finish``, ``info``, the
profile) except ``forward``: the first batch of each padded size runs the real model once, every later
call returns those maps at once. What is left of a request's cost is then the service's own CPU work:
decoding, ``prepare``, ``finish``, geometry, encoding and the HTTP stack. ``bench/ceiling.py`` starts this
file as the server under test::

    python bench/instant.py --port 8123 [--cpu-workers 2] [--model-seconds 0]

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--cpu-workers", type=int, default=0, help="SILICA_CPU_WORKERS (0 = the service's default)")
    ap.add_argument("--max-batch-size", type=int, default=4)
    ap.add_argument("--model-seconds", type=float, default=0.0)
    a = ap.parse_args()

    import uvicorn

    from app.main import create_app
    from app.settings import Settings
    from silica_core.model.pipeline import SilicaPipeline

    pipe = InstantPipeline(SilicaPipeline.from_pretrained(device="cpu"), model_seconds=a.model_seconds)
    settings = Settings(host=a.host, port=a.port, cpu_workers=a.cpu_workers, max_batch_size=a.max_batch_size,
                        log_level="warning", access_log=False)
    app = create_app(settings, pipeline=pipe)
    import app as served

    # the service's own uvicorn config (its HTTP protocol, WebSocket settings), where the tree served has one
    if not (Path(served.__file__).parent / "protocol.py").exists():
        uvicorn.run(app, host=a.host, port=a.port, log_level="warning", access_log=False, lifespan="on")
        return
    from app.protocol import uvicorn_config

    uvicorn.Server(uvicorn_config(app, settings)).run()


if __name__ == "__main__":
    main()
