"""``WS /v1/stream``: the handshake (API key, readiness, stream limit, config), then the session."""

from __future__ import annotations

import asyncio
from typing import Optional

import orjson
from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketState

from silica_protocol import wire
from silica_protocol.errors import InputError

from ..errors import ServiceError, error_doc, error_response, new_request_id
from ..http.auth import UNAUTHORIZED_MESSAGE, ApiKeys
from ..http.origin import origin_allowed
from ..session import CLOSE_POLICY, CLOSE_RESTART, CLOSE_TRY_LATER, StreamSession, parse_config

router = APIRouter()


async def _refuse(ws: WebSocket, code: str, message: str, close_code: int) -> None:
    try:
        await ws.send_text(orjson.dumps({"type": "error", "error": error_doc(code, message, None)}).decode())
        await ws.close(close_code, code)
    except Exception:
        pass


async def _deny(ws: WebSocket, err: ServiceError) -> None:
    """Refuse the handshake itself, before the socket is accepted: the HTTP answer with the JSON error (a server
    without ASGI's WebSocket denial response closes with 1008, which uvicorn answers 403)."""
    if "websocket.http.response" in ws.scope.get("extensions", {}):
        rid = new_request_id(ws.headers.get("x-request-id"))
        await ws.send_denial_response(error_response(err, rid))
    else:
        await ws.close(CLOSE_POLICY, err.code)


@router.websocket("/v1/stream")
async def stream(ws: WebSocket) -> None:
    rt = ws.app.state.runtime
    settings = ws.app.state.settings
    origin = ws.headers.get("origin")
    if not origin_allowed(origin, ws.headers.get("host"), settings.cors_origins):
        await _deny(ws, ServiceError("origin_not_allowed", f"a page from {origin[:200]!r} may not open streams here: "
                                     "only the service's own pages and the origins SILICA_CORS_ORIGINS lists"))
        return
    await ws.accept()
    if not ws.app.state.api_keys.check(ApiKeys.presented(ws.headers, ws.query_params)):
        await _refuse(ws, "unauthorized", UNAUTHORIZED_MESSAGE, CLOSE_POLICY)
        return
    if not rt.ready:
        draining = rt.phase in ("draining", "stopped")
        await _refuse(ws, "shutting_down" if draining else "not_ready",
                      "the service is shutting down" if draining else f"the model is not ready yet ({rt.phase})",
                      CLOSE_RESTART if draining else CLOSE_TRY_LATER)
        return
    # a socket waiting for its config holds a slot too: checking the open sessions alone, 90 sockets opened
    # before any config was sent all became sessions under a cap of 64
    if len(rt.sessions) + rt.stream_handshakes >= settings.max_streams:
        rt.metrics.on_reject("too_many_streams")
        await _refuse(ws, "too_many_streams", f"{settings.max_streams} streams are open already", CLOSE_TRY_LATER)
        return
    rt.stream_handshakes += 1
    try:
        session = await _configure(ws, rt, settings)
    finally:
        rt.stream_handshakes -= 1
    if session is None:
        return
    # the slot passes to the session with no await in between: run() counts it open before it first waits
    await session.run()
    if ws.application_state != WebSocketState.DISCONNECTED:
        try:
            await ws.close()
        except Exception:
            pass


async def _configure(ws: WebSocket, rt, settings) -> Optional[StreamSession]:
    """The config message, checked; the session, its ``ready`` sent (None: refused, the socket closed)."""
    try:
        async with asyncio.timeout(settings.stream_config_timeout_s):
            first = await ws.receive()
    except TimeoutError:
        await _refuse(ws, "bad_config", f"no config message within {settings.stream_config_timeout_s} s",
                      CLOSE_POLICY)
        return
    if first["type"] == "websocket.disconnect":
        return
    if first.get("text") is None:
        await _refuse(ws, "bad_config", "the first message must be the JSON config (a text message)", CLOSE_POLICY)
        return
    try:
        model = rt.service.model_outputs if rt.service is not None else wire.ANY_MODEL
        options = parse_config(orjson.loads(first["text"]), settings, model)
    except orjson.JSONDecodeError:
        await _refuse(ws, "bad_config", "the config is not valid JSON", CLOSE_POLICY)
        return
    except InputError as exc:
        await _refuse(ws, exc.code, str(exc), CLOSE_POLICY)
        return
    session = StreamSession(ws, rt, options)
    m = rt.model_info or {}  # what a robot needs to send a downsized image or to enlarge maps itself
    model = {k: m.get(k) for k in ("processing_resolution", "mask_threshold", "map_resize", "depth_kind")}
    await ws.send_text(orjson.dumps({"type": "ready", "session_id": session.id, "config": options.echo(),
                                     "model": model}).decode())
    return session
