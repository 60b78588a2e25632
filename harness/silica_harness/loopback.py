"""The real app under a real uvicorn on 127.0.0.1, in a background thread: real sockets, one process.

Shared by the service, client and reliability tests: ``from silica_harness.loopback import LoopbackServer``.
"""

from __future__ import annotations

import re
import socket
import threading
import time


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LoopbackServer:
    """``with LoopbackServer(app) as srv: httpx.get(srv.url + "/healthz")``; or ``start()`` / ``stop()``."""

    def __init__(self, app, port: int | None = None, *, ready_timeout: float = 60.0, **overrides):
        """``overrides``: uvicorn settings over the test defaults (e.g. ``access_log=True, log_level="info"``)."""
        import uvicorn

        self.app = app
        # bind here and hand the socket to uvicorn: a port picked, released and bound again later could be
        # taken by another test's server in between (an explicit port is bound by uvicorn itself)
        self._sock = None
        if port is None:
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.bind(("127.0.0.1", 0))
            port = self._sock.getsockname()[1]
        self.port = port
        self.url = f"http://127.0.0.1:{self.port}"
        self.ready_timeout = ready_timeout
        test_kw = dict(host="127.0.0.1", port=self.port, log_level="warning", access_log=False, lifespan="on",
                       ws_ping_interval=5, ws_ping_timeout=5, timeout_graceful_shutdown=2)
        test_kw.update(overrides)
        settings = getattr(getattr(app, "state", None), "settings", None)
        if settings is not None:  # the service's app: the connection layer of `silica serve` (app/http/connection.py)
            from app.http.connection import uvicorn_config

            cfg = uvicorn_config(app, settings, **test_kw)
        else:
            cfg = uvicorn.Config(app, **test_kw)
        self.server = uvicorn.Server(cfg)
        sockets = [self._sock] if self._sock is not None else None
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": sockets}, daemon=True)

    def start(self, timeout: float | None = None) -> "LoopbackServer":
        import httpx

        timeout = self.ready_timeout if timeout is None else timeout
        self.thread.start()
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.05)
        raise RuntimeError(f"app on {self.url} not ready after {timeout} s")

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(20)
        if self._sock is not None:
            self._sock.close()

    def __enter__(self) -> "LoopbackServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def metric(self, name: str, labels: str = "") -> float:
        """One sample of the app's ``/metrics`` (0 when absent)."""
        import httpx

        text = httpx.get(self.url + "/metrics", timeout=5).text
        m = re.search(rf"^{re.escape(name)}{re.escape(labels)} ([0-9.e+-]+)$", text, re.M)
        return float(m.group(1)) if m else 0.0

    def wait_metric(self, name: str, at_least: float, labels: str = "", timeout: float = 10.0) -> float:
        """Poll ``metric`` until it reaches ``at_least`` or ``timeout`` passes; returns the last value."""
        end = time.monotonic() + timeout
        while True:
            v = self.metric(name, labels)
            if v >= at_least or time.monotonic() > end:
                return v
            time.sleep(0.02)

