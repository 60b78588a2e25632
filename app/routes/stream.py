"""``WS /v1/stream``: the handshake (API key, readiness, stream limit, config), then the session."""

from __future__ import annotations

import asyncio

import orjson
from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketState

from silica_protocol import wire
from silica_protocol.errors import InputError

from ..errors import error_doc
from ..http.auth import UNAUTHORIZED_MESSAGE, ApiKeys
from ..session import CLOSE_POLICY, CLOSE_RESTART, CLOSE_TRY_LATER, StreamSession, parse_config

router = APIRouter()


async def _refuse(ws: WebSocket, code: str, message: str, close_code: int) -> None:
    try:
        await ws.send_text(orjson.dumps({"type": "error", "error": error_doc(code, message, None)}).decode())
        await ws.close(close_code, code)
    except Exception:
        pass


@router.websocket("/v1/stream")
async def stream(ws: WebSocket) -> None:
    rt = ws.app.state.runtime
    settings = ws.app.state.settings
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
    if len(rt.sessions) >= settings.max_streams:
        rt.metrics.on_reject("too_many_streams")
        await _refuse(ws, "too_many_streams", f"{settings.max_streams} streams are open already", CLOSE_TRY_LATER)
        return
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
    await session.run()
    if ws.application_state != WebSocketState.DISCONNECTED:
        try:
            await ws.close()
        except Exception:
            pass
