"""``create_app(settings)``: the FastAPI application, its lifespan and its routes."""

from __future__ import annotations

from contextlib import asynccontextmanager
from typing import Optional

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

import silica_core

from .errors import ServiceError, error_response, install_handlers, new_request_id
from .http.auth import ApiKeys
from .http.connection import ConnectionMetrics
from .http.middleware import EdgeMiddleware, HeadMiddleware, JsonCORSMiddleware
from .http.openapi import install_openapi, mount_docs
from .metrics import Metrics
from .routes import health, info, predict, stream, web
from .runtime import Runtime
from .settings import Settings

DESCRIPTION = """SILICA: glass segmentation and glass-aware metric depth from one RGB image (+ sensor depth).

See `docs/api.md` (the contract) and `docs/service.md` (running, configuration, the binary layout,
the stream protocol, the scheduler). WebSocket: `WS /v1/stream` (not listed below)."""


def _not_found(default):
    """The router's answer when no route matches: HTTP as before (a 404 error document through the exception
    handlers); a WebSocket handshake on a path with no WebSocket route is answered 404 with the same JSON
    document (ASGI's WebSocket denial response), not Starlette's bare 403 close; a server without that
    extension gets the close with code 1008 and reason ``not_found``."""

    async def not_found(scope, receive, send):
        if scope["type"] != "websocket":
            await default(scope, receive, send)
            return
        rid = new_request_id(dict(scope.get("headers") or []).get(b"x-request-id", b"").decode("latin-1"))
        if "websocket.http.response" in scope.get("extensions", {}):
            err = ServiceError("not_found", f"no WebSocket endpoint at {scope.get('path')!r}; the stream is "
                                            "/v1/stream")
            await error_response(err, rid)(scope, receive, send)
        else:
            await send({"type": "websocket.close", "code": 1008, "reason": "not_found"})

    return not_found


def create_app(settings: Optional[Settings] = None, *, pipeline=None) -> FastAPI:
    """Build the app. ``pipeline`` (an already loaded ``SilicaPipeline`` or a stand-in with ``prepare``
    / ``forward`` / ``finish`` / ``info``) skips loading; otherwise the lifespan loads ``settings.model``
    in the background and ``/readyz`` turns 200 once it is warmed up."""
    settings = settings or Settings()
    metrics = Metrics(settings.max_batch_size)
    runtime = Runtime(settings, metrics, pipeline)

    @asynccontextmanager
    async def lifespan(app: FastAPI):  # noqa: ARG001 (FastAPI's lifespan signature)
        await runtime.startup()
        try:
            yield
        finally:
            await runtime.shutdown()

    app = FastAPI(title="SILICA inference service", version=silica_core.__version__, description=DESCRIPTION,
                  lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url="/openapi.json")
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.runtime = runtime
    app.state.api_keys = ApiKeys(settings.api_keys)
    app.state.connection_metrics = ConnectionMetrics(metrics.registry)  # filled by app/http/connection.py's layer
    install_handlers(app)
    for module in (health, info, predict, stream, web):
        app.include_router(module.router)
    app.router.default = _not_found(app.router.default)
    mount_docs(app, "/docs")  # Swagger UI from a packaged copy (no CDN): app/http/openapi.py
    install_openapi(app, settings)
    app.mount("/static", StaticFiles(directory=web.STATIC_DIR), name="static")
    app.add_middleware(HeadMiddleware)  # inside CORS and the edge: they see the HEAD, the routes a GET
    if settings.cors_origins:
        app.add_middleware(JsonCORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "X-API-Key", "Content-Type", "Accept", "X-Request-ID"],
                           expose_headers=["X-Request-ID", "Retry-After"], max_age=600)
    app.add_middleware(EdgeMiddleware, metrics=metrics, max_body=settings.max_upload_bytes,
                       draining=lambda: runtime.phase in ("draining", "stopped"))
    return app
