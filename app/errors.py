"""Error codes -> HTTP status, the JSON error body, request ids, and the exception handlers.

Every error a client sees is ``{"error": {"code", "message", "request_id", "retryable"}}`` with a stable ``code``.
Core code raises typed :mod:`silica_protocol.errors`; they are mapped here, at the edge.
"""

from __future__ import annotations

import logging
import re
import uuid
from typing import Optional

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from silica_protocol.errors import CodecError, InputError, SilicaError, TooLargeError, UnsupportedFormatError

log = logging.getLogger("app.errors")

#: code -> HTTP status. Codes not listed fall back on their exception class (see :func:`status_for`).
STATUS_BY_CODE: dict[str, int] = {
    # 400: the request itself is malformed
    "bad_request": 400, "decode_error": 400, "empty_payload": 400, "bad_frame": 400, "pickle_refused": 400,
    "missing_image": 400, "unknown_field": 400, "bad_multipart": 400,
    # 401 / 403 / 404 / 405 / 406
    "unauthorized": 401, "origin_not_allowed": 403, "not_found": 404, "method_not_allowed": 405,
    "not_acceptable": 406, "cors_refused": 400,
    # 413 / 415
    "too_large": 413, "unsupported_format": 415, "unsupported_media_type": 415,
    # 422: well-formed but invalid values
    "invalid_input": 422, "bad_parameter": 422, "bad_image": 422, "bad_depth": 422, "bad_depth_scale": 422,
    "shape_mismatch": 422, "bad_intrinsics": 422, "bad_outputs": 422, "bad_format": 422, "bad_timeout": 422,
    "depth_required": 422, "intrinsics_required": 422, "bad_config": 422, "output_unavailable": 422,
    # 5xx
    "internal_error": 500, "queue_full": 503, "not_ready": 503, "shutting_down": 503, "resource_exhausted": 503,
    "too_many_streams": 503, "overloaded": 503, "too_many_connections": 503, "deadline_exceeded": 504,
    # the connection layer (app/http/connection.py), before the app runs
    "request_timeout": 408, "headers_too_large": 431,
}
#: statuses that tell the client to come back later
RETRYABLE = {503}

_REQUEST_ID_OK = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")


def new_request_id(incoming: Optional[str] = None) -> str:
    """The caller's ``X-Request-ID`` when it is sane, else a fresh random id."""
    if incoming and _REQUEST_ID_OK.match(incoming):
        return incoming
    return uuid.uuid4().hex


class ServiceError(Exception):
    """An error answered to the client as is: stable code, message, status, optional headers."""

    def __init__(self, code: str, message: str, *, status: Optional[int] = None, headers: Optional[dict] = None):
        super().__init__(message)
        self.code = code
        self.message = message
        self.status = status or STATUS_BY_CODE.get(code, 500)
        self.headers = dict(headers or {})


def status_for(exc: BaseException) -> int:
    """HTTP status of any exception the service may meet."""
    if isinstance(exc, ServiceError):
        return exc.status
    code = getattr(exc, "code", None)
    if code in STATUS_BY_CODE:
        return STATUS_BY_CODE[code]
    if isinstance(exc, TooLargeError):
        return 413
    if isinstance(exc, UnsupportedFormatError):
        return 415
    if isinstance(exc, CodecError):
        return 400
    if isinstance(exc, InputError):
        return 422
    return 500


def to_service_error(exc: BaseException, request_id: str = "", *, retry_after_s: int = 1) -> ServiceError:
    """Any exception -> a :class:`ServiceError`; unexpected ones become a generic 500 (logged here)."""
    if isinstance(exc, ServiceError):
        err = exc
    elif isinstance(exc, StarletteHTTPException) and exc.status_code < 500:  # e.g. request.form() on bad multipart
        err = _from_http_exception(exc)
    elif isinstance(exc, SilicaError) and (status_for(exc) < 500 or exc.code in STATUS_BY_CODE):
        err = ServiceError(exc.code, str(exc), status=status_for(exc))
    else:
        log.error("request %s failed: %s: %s", request_id, type(exc).__name__, exc, exc_info=exc)
        err = ServiceError("internal_error", f"internal error; quote request id {request_id} when reporting it")
    if err.status in RETRYABLE and "Retry-After" not in err.headers:
        err.headers["Retry-After"] = str(retry_after_s)
    return err


def error_doc(code: str, message: str, request_id: Optional[str], *, status: Optional[int] = None) -> dict:
    """The error object every client sees (HTTP body, WebSocket message): ``retryable`` is true when the
    same request may succeed later unchanged (the 503 family), which a WebSocket has no status to say."""
    status = status or STATUS_BY_CODE.get(code, 500)
    return {"code": code, "message": message, "request_id": request_id, "retryable": status in RETRYABLE}


def error_body(code: str, message: str, request_id: str, *, status: Optional[int] = None) -> dict:
    return {"error": error_doc(code, message, request_id, status=status)}


def error_response(err: ServiceError, request_id: str) -> Response:
    headers = {**err.headers, "X-Request-ID": request_id}
    return Response(orjson.dumps(error_body(err.code, err.message, request_id, status=err.status)),
                    status_code=err.status, media_type="application/json", headers=headers)


def request_id_of(request) -> str:
    rid = getattr(request.state, "request_id", None)
    if not rid:
        rid = new_request_id(request.headers.get("x-request-id"))
        request.state.request_id = rid
    return rid


def _retry_after(request: Request) -> int:
    settings = getattr(request.app.state, "settings", None)
    return settings.retry_after_s if settings else 1


_HTTP_CODES = {400: "bad_request", 401: "unauthorized", 404: "not_found", 405: "method_not_allowed",
               406: "not_acceptable", 413: "too_large", 415: "unsupported_media_type", 422: "bad_parameter"}


def _from_http_exception(exc: StarletteHTTPException) -> ServiceError:
    """Starlette's own errors (routing, request.form() on bad multipart, ...) in the contract's codes."""
    message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    code = _HTTP_CODES.get(exc.status_code, "bad_request" if exc.status_code < 500 else "internal_error")
    if exc.status_code == 400 and "multipart" in message.lower():
        code = "bad_multipart"
    return ServiceError(code, message, status=exc.status_code, headers=getattr(exc, "headers", None))


def install_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError):
        return error_response(to_service_error(exc, retry_after_s=_retry_after(request)), request_id_of(request))

    @app.exception_handler(SilicaError)
    async def _silica_error(request: Request, exc: SilicaError):
        rid = request_id_of(request)
        return error_response(to_service_error(exc, rid, retry_after_s=_retry_after(request)), rid)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        parts = []
        for e in exc.errors():
            loc = ".".join(str(p) for p in e.get("loc", ()) if p not in ("query", "body", "path", "header"))
            parts.append(f"{loc}: {e.get('msg')}" if loc else str(e.get("msg")))
        return error_response(ServiceError("bad_parameter", "; ".join(parts) or "invalid parameters"),
                              request_id_of(request))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        return error_response(_from_http_exception(exc), request_id_of(request))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):  # last resort: the routes catch their own
        rid = request_id_of(request)
        return error_response(to_service_error(exc, rid), rid)
