"""Helpers of the service tests: settings, readiness, a loopback server (and the pipeline proxy)."""

from __future__ import annotations

import time

from fastapi.testclient import TestClient

from app.settings import Settings
from app.testing.loopback import LoopbackServer as Loopback  # noqa: F401  (re-exported for the tests)
from app.testing.loopback import free_port  # noqa: F401  (re-exported for the tests)
from app.testing.pipeline_proxy import ProxyPipeline  # noqa: F401  (re-exported for the tests)


def make_settings(**overrides) -> Settings:
    opts = {"warmup": False, "access_log": False, "log_level": "warning", "max_batch_delay_ms": 2.0, **overrides}
    return Settings(**opts)


def wait_ready(client: TestClient, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if client.get("/readyz").status_code == 200:
            return
        time.sleep(0.05)
    raise AssertionError(f"not ready after {timeout} s: {client.get('/readyz').json()}")


