"""The edge of every HTTP request (pure ASGI, no body buffering): request id, body size limit, metrics."""

from __future__ import annotations

import time
from typing import Callable

from silica_protocol.errors import TooLargeError

from ..errors import ServiceError, error_response, new_request_id
from ..metrics import Metrics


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
                hdrs = list(message.get("headers", []))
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
            self.metrics.requests.labels(template, scope.get("method", ""), str(status["code"])).inc()
            self.metrics.request_seconds.labels(template).observe(time.perf_counter() - t0)
