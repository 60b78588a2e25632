"""Helpers of the service tests: settings, readiness, a loopback server (and the pipeline proxy)."""

from __future__ import annotations

import time

from fastapi.testclient import TestClient

from app.settings import Settings
from silica_harness.loopback import LoopbackServer as Loopback  # noqa: F401  (re-exported for the tests)
from silica_harness.loopback import free_port  # noqa: F401  (re-exported for the tests)
from silica_harness.pipeline_proxy import ProxyPipeline  # noqa: F401  (re-exported for the tests)


def make_settings(**overrides) -> Settings:
    opts = {"warmup": False, "access_log": False, "log_level": "warning", "max_batch_delay_ms": 2.0, **overrides}
    return Settings(**opts)


def wait_until(cond, what: str = "condition", timeout: float = 30.0) -> None:
    """Poll ``cond()`` until it holds (a state the test waits for, not a time); fails after ``timeout`` s."""
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"{what}: not reached in {timeout} s")
        time.sleep(0.005)


async def async_wait_until(cond, what: str = "condition", timeout: float = 30.0) -> None:
    """:func:`wait_until` for a coroutine (the loop keeps running while it waits)."""
    import asyncio

    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"{what}: not reached in {timeout} s")
        await asyncio.sleep(0.005)


def metric(text: str, sample: str) -> float:
    """The value of one sample line of a /metrics text (``name`` or ``name{labels}``); 0 when absent."""
    for line in text.splitlines():
        if line.startswith(sample + " "):
            return float(line.split()[-1])
    return 0.0


def wait_ready(client: TestClient, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if client.get("/readyz").status_code == 200:
            return
        time.sleep(0.05)
    raise AssertionError(f"not ready after {timeout} s: {client.get('/readyz').json()}")


