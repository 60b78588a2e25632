"""``silica serve``: one uvicorn process, one model (run one process per GPU).

SIGTERM / SIGINT drain first: ``/readyz`` turns 503, new work is refused with 503, queued and
in-flight frames are answered, streams are closed with 1012; then the server exits (code 0), at the
latest ``SILICA_DRAIN_TIMEOUT_S`` (+ a few seconds for open connections) later. A second signal
exits at once. A model that cannot be loaded exits with code 1 and says why.
"""

from __future__ import annotations

import asyncio
import logging
import sys

from pydantic import ValidationError

from .http.connection import uvicorn_config
from .main import create_app
from .runtime import preflight
from .settings import Settings

log = logging.getLogger("app.cli")

#: seconds uvicorn waits for open connections after the drain
GRACE_AFTER_DRAIN_S = 3.0
#: seconds the drained server still answers (503 shutting_down; app/http/middleware.py's draining ``Connection:
#: close``) before it closes its connections: a proxy that sent a request on a kept-alive connection just as it
#: closed would see the replica die under it (nginx does not re-send a POST); by then it has seen a 503 and
#: stopped choosing the replica
LINGER_AFTER_DRAIN_S = 0.5


def configure(p) -> None:
    p.add_argument("--host", default=None, help="bind address (SILICA_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="TCP port (SILICA_PORT, default 8000)")
    p.add_argument("--model", default=None, help="checkpoint directory or hub id (SILICA_MODEL; default: embedded)")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:N (SILICA_DEVICE; default: cuda if available)")
    p.add_argument("--dtype", default=None, help="fp32, fp16, bf16 (SILICA_DTYPE; default: bf16/fp16 on GPU)")
    p.add_argument("--family", dest="model_family", default=None,
                   help="silica, lotus-d, marigold (SILICA_MODEL_FAMILY; default: read from the checkpoint)")
    p.add_argument("--variant", dest="model_variant", default=None, help="weight variant, e.g. fp16 (SILICA_MODEL_VARIANT)")
    p.add_argument("--processing-resolution", type=int, default=None,
                   help="long edge the model sees, 0 = native (SILICA_PROCESSING_RESOLUTION; default: the checkpoint's)")
    p.add_argument("--log-level", default=None, help="debug, info, warning (SILICA_LOG_LEVEL)")


def _server_class():
    import uvicorn

    class SilicaServer(uvicorn.Server):
        """uvicorn that drains before it stops and exits non-zero when the model fails to load."""

        def __init__(self, config, runtime):
            super().__init__(config)
            self.runtime = runtime
            self.exit_code = 0
            self._loop = None
            self._draining = False
            runtime.on_fatal = self._fatal

        async def serve(self, sockets=None):
            self._loop = asyncio.get_running_loop()
            await super().serve(sockets)

        def _fatal(self, exc: BaseException) -> None:
            print(f"silica serve: error: the model failed to load: {exc}", file=sys.stderr)
            self.exit_code = 1
            self.should_exit = True

        def handle_exit(self, sig, frame) -> None:
            if self._draining or self._loop is None or not self.started:
                super().handle_exit(sig, frame)  # second signal, or not serving yet: stop now
                return
            self._draining = True
            log.info("signal %s: draining for up to %.1f s", sig, self.runtime.settings.drain_timeout_s)
            self._loop.call_soon_threadsafe(self._start_drain)

        def _start_drain(self) -> None:
            task = self.runtime.begin_drain()
            task.add_done_callback(lambda _t: self._loop.call_later(LINGER_AFTER_DRAIN_S, self._exit))

        def _exit(self) -> None:
            self.should_exit = True

    return SilicaServer


def run(args) -> int:
    overrides = {k: getattr(args, k) for k in ("host", "port", "model", "device", "dtype", "model_family",
                                               "model_variant", "processing_resolution", "log_level")
                 if getattr(args, k, None) is not None}
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        print(f"silica serve: invalid settings:\n{exc}", file=sys.stderr)
        return 2
    preflight(settings)  # a broken --model fails here, in seconds (ModelLoadError -> exit code 1)
    app = create_app(settings)
    # connection timeouts, header and connection limits, half-close: app/http/connection.py
    config = uvicorn_config(app, settings, timeout_graceful_shutdown=GRACE_AFTER_DRAIN_S)
    server = _server_class()(config, app.state.runtime)
    log.info("settings: %s", settings.public())
    server.run()
    if not server.started and server.exit_code == 0:
        return 1
    return server.exit_code
