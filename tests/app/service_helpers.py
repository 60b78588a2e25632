"""Helpers of the service tests: settings, a knob-turning pipeline proxy, readiness, a loopback server."""

from __future__ import annotations

import threading
import time

from fastapi.testclient import TestClient

from app.settings import Settings
from loopback import LoopbackServer as Loopback, free_port  # noqa: F401  (re-exported for the tests)


def make_settings(**overrides) -> Settings:
    opts = {"warmup": False, "access_log": False, "log_level": "warning", "max_batch_delay_ms": 2.0, **overrides}
    return Settings(**opts)


class ProxyPipeline:
    """The real pipeline with a knob or two on ``forward``: a delay, a poisoned image size, OOM.

    Everything else (prepare, finish, config, info) is the real pipeline's."""

    def __init__(self, pipe, *, delay: float = 0.0, poison_size=None, exhausted: bool = False):
        self._pipe = pipe
        self.delay = delay
        self.poison_size = poison_size
        self.exhausted = exhausted
        self.calls: list[list[tuple[int, int]]] = []  # original sizes per forward call
        self.lock = threading.Lock()

    def __getattr__(self, name):
        return getattr(self._pipe, name)

    def forward(self, batch, **kw):
        with self.lock:
            self.calls.append([p.original_size for p in batch])
        if self.delay:
            time.sleep(self.delay)
        if self.exhausted:
            from silica_core.pipeline import ResourceExhaustedError

            raise ResourceExhaustedError("out of device memory on a batch of one")
        if self.poison_size is not None and any(p.original_size == self.poison_size for p in batch):
            raise RuntimeError("poisoned frame")
        return self._pipe.forward(batch, **kw)

    def computed_sizes(self) -> list[tuple[int, int]]:
        return [s for call in self.calls for s in call]


def wait_ready(client: TestClient, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if client.get("/readyz").status_code == 200:
            return
        time.sleep(0.05)
    raise AssertionError(f"not ready after {timeout} s: {client.get('/readyz').json()}")


