"""The edge of every HTTP request (pure ASGI, no body buffering): request id, body size limit, metrics, relative
redirects (:class:`EdgeMiddleware`); ``HEAD`` wherever ``GET`` is (:class:`HeadMiddleware`); CORS refusals
in the JSON error format (:class:`JsonCORSMiddleware`)."""

from __future__ import annotations

import time
from typing import Callable
from urllib.parse import urlsplit

from fastapi.middleware.cors import CORSMiddleware

from silica_protocol.errors import TooLargeError

from ..errors import ServiceError, error_response, new_request_id
from ..metrics import Metrics

#: the ``method`` label of the request metrics: these, else ``other`` (h11 takes any token as a method: each would
#: be a new series)
METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS", "TRACE", "CONNECT"})


def _relative(location: str, host: str) -> str:
    """A redirect to this service, as a path: Starlette builds absolute ones from the ``Host`` header, which the
    client chooses (``Host: evil.example`` made ``Location: http://evil.example/v1/info``)."""
    parts = urlsplit(location)
    if parts.scheme in ("http", "https") and parts.netloc and parts.netloc.lower() == host.lower():
        return (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
    return location


class EdgeMiddleware:
    """Gives each request an ``X-Request-ID``, refuses bodies over ``max_body`` with 413 (from
    ``Content-Length`` at once, or while streaming), counts requests by route template and status, and while
    the service drains (``draining()``) answers with ``Connection: close``, so a proxy does not keep the
    connection for another request the replica would not be there to read. Not where the request's body was
    not read to its end (a POST refused at the door): closing then would reset the connection under the
    client's upload, before it reads the answer; that connection stays as it is."""

    def __init__(self, app, *, metrics: Metrics, max_body: int, draining: Callable[[], bool] = lambda: False):
        self.app = app
        self.metrics = metrics
        self.max_body = max_body
        self.draining = draining

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        rid = new_request_id(headers.get("x-request-id"))
        scope.setdefault("state", {})["request_id"] = rid
        rid_header = (b"x-request-id", rid.encode("latin-1"))
        status = {"code": 500}
        t0 = time.perf_counter()
        # read to its end (or none to read): only then may a draining answer close the connection
        body_read = {"done": "transfer-encoding" not in headers and headers.get("content-length", "0") == "0"}

        async def send_with_id(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                hdrs = [(k, _relative(v.decode("latin-1"), headers.get("host", "")).encode("latin-1"))
                        if k.lower() == b"location" else (k, v) for k, v in message.get("headers", [])]
                if not any(k.lower() == b"x-request-id" for k, _ in hdrs):
                    hdrs.append(rid_header)
                if self.draining() and body_read["done"] and not any(k.lower() == b"connection" for k, _ in hdrs):
                    hdrs.append((b"connection", b"close"))
                message = {**message, "headers": hdrs}
            await send(message)

        try:
            length = headers.get("content-length")
            if length is not None:
                try:
                    too_big = int(length) > self.max_body
                except ValueError:
                    await error_response(ServiceError("bad_request", "Content-Length is not a number"),
                                         rid)(scope, receive, send_with_id)
                    return
                if too_big:
                    err = ServiceError("too_large", f"request body of {length} bytes exceeds the limit of "
                                                    f"{self.max_body} bytes", headers={"Connection": "close"})
                    await error_response(err, rid)(scope, receive, send_with_id)
                    return
            received = 0
            limit = self.max_body

            async def limited_receive():
                nonlocal received
                message = await receive()
                if message["type"] == "http.request":
                    received += len(message.get("body", b""))
                    if received > limit:
                        raise TooLargeError(f"request body exceeds the limit of {limit} bytes")
                    body_read["done"] = body_read["done"] or not message.get("more_body", False)
                return message

            await self.app(scope, limited_receive, send_with_id)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            method = scope.get("method", "")
            self.metrics.requests.labels(template, method if method in METHODS else "other", str(status["code"])).inc()
            self.metrics.request_seconds.labels(template).observe(time.perf_counter() - t0)


class HeadMiddleware:
    """``HEAD`` is answered wherever ``GET`` is (RFC 9110 section 9.3.2; FastAPI's GET routes refuse it with
    405): the app sees a ``GET`` and the body is dropped, its headers (``Content-Length`` included) kept. A
    path without ``GET`` answers ``HEAD`` as it answers ``GET`` (405 on ``/v1/predict``), without a body."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope.get("method") != "HEAD":
            await self.app(scope, receive, send)
            return

        async def headers_only(message):
            if message["type"] == "http.response.body":
                message = {**message, "body": b""}
            await send(message)

        await self.app({**scope, "method": "GET"}, receive, headers_only)


class JsonCORSMiddleware(CORSMiddleware):
    """Starlette's CORS, with its refusal of a preflight (an origin, method or header not allowed) as the JSON
    error document (400 ``cors_refused``) instead of plain text."""

    def preflight_response(self, request_headers):
        resp = super().preflight_response(request_headers)
        if resp.status_code < 400:
            return resp
        err = ServiceError("cors_refused", f"CORS preflight refused: {resp.body.decode('utf-8', 'replace')}",
                           status=resp.status_code)
        out = error_response(err, new_request_id(request_headers.get("x-request-id")))
        for k, v in resp.headers.items():
            if k.lower() not in ("content-type", "content-length"):
                out.headers[k] = v
        return out
