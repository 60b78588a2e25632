"""The connection layer under the app: uvicorn's HTTP/1.1 protocols (httptools or h11) with the limits and
answers that uvicorn has no option for, and the uvicorn config that ``silica serve`` and the tests share.

What each connection gets, whichever parser reads it (``SILICA_HTTP_PARSER``):

- **A half-close is not a disconnect.** A client that sends a complete request and then shuts down its
  sending side (``shutdown(SHUT_WR)``, ``nc -N``) gets its answer; the connection is closed once every
  request it sent is answered. uvicorn closes the socket on EOF, and the request was dropped as 499. A
  half-close in the middle of a request (its head or its body) can never be completed: 400 ``bad_request``.
  A client that closed its socket altogether sends the same FIN: a ``100 Continue`` tells them apart (a
  closed socket answers it with a reset), so a vanished client's queued frame is still dropped.
- **Header timeout** (``SILICA_HEADER_TIMEOUT_S``): a new connection must deliver its first request head
  within it, and a kept-alive one each next head within it of its first byte (a silent new connection is
  closed; a partial head is answered 408 ``request_timeout``); trickling the head byte by byte does not
  extend it. Between requests, ``SILICA_KEEPALIVE_TIMEOUT_S`` (uvicorn's keep-alive timer) applies.
- **Body timeout** (``SILICA_BODY_TIMEOUT_S``): the whole body must arrive within it of the head's end (a
  ``Content-Length`` larger than what is sent, or a trickle): 408 ``request_timeout``, then the
  connection is closed.
- **Header size** (``SILICA_MAX_HEADER_BYTES``): a request head (request line and headers) larger than it
  is answered 431 ``headers_too_large`` and the connection is closed, before the parser buffers more.
- **Connection cap** (``SILICA_MAX_CONNECTIONS``, HTTP and WebSocket together): a connection beyond it is
  answered 503 ``too_many_connections`` (+ ``Retry-After``) at once and closed, so file descriptors stay
  bounded.
- **Malformed framing** (what the parser refuses) is answered 400 ``bad_request`` in the JSON error
  format, not uvicorn's plain text, after the answers to the requests the client sent before it. httptools
  parses a whole read at once: a valid request pipelined before a malformed one in one write was still
  waiting for its answer when the parser refused the second, and the 400 and its end of the stream went
  out first (the first answer was lost, its write logged a traceback). h11 parses one request at a time
  and never did this; now the 400 waits for the earlier answers with either parser.

Every such answer is the service's JSON error document with ``Connection: close``; they are written
here, before (or instead of) the app, so they carry a fresh request id and are counted in
``silica_connection_errors_total{reason}`` (:class:`app.metrics.ConnectionMetrics`), not in
``silica_requests_total``.
"""

from __future__ import annotations

import asyncio
import http
import logging
import re
import socket
from dataclasses import dataclass
from typing import Any, Callable, Optional

import orjson

from ..errors import error_body, new_request_id
from ..metrics import ConnectionMetrics
from .auth import redact_keys_in_logs

log = logging.getLogger("app.http.connection")

_HEAD_END = re.compile(rb"\r?\n\r?\n")
#: longest a refused connection is read (and dropped) after its answer, before it is closed
LINGER_S = 2.0
#: after a half-close with an answer pending: when to look whether the client is gone (then every last one)
PROBE_AFTER_S = (0.02, 0.1, 0.3, 1.0)
#: the same for a connection refused by the cap (it has sent little or nothing yet): its fd is freed sooner
CAP_LINGER_S = 0.5


@dataclass(frozen=True)
class Limits:
    """What :class:`GuardMixin` enforces; from :class:`app.settings.Settings` (see :func:`limits_from`)."""

    header_timeout_s: float = 10.0
    body_timeout_s: float = 60.0
    max_header_bytes: int = 32 * 1024
    max_connections: int = 1000
    retry_after_s: int = 1
    #: called with a reason (``header_timeout``, ``body_timeout``, ``headers_too_large``,
    #: ``too_many_connections``, ``bad_framing``, ``half_closed_mid_request``) for each answer written here
    on_error: Optional[Callable[[str], None]] = None
    #: called with uvicorn's set of open connections when one opens
    on_open: Optional[Callable[[set], None]] = None


def limits_from(settings, metrics: Optional[ConnectionMetrics] = None) -> Limits:
    return Limits(header_timeout_s=settings.header_timeout_s, body_timeout_s=settings.body_timeout_s,
                  max_header_bytes=settings.max_header_bytes, max_connections=settings.max_connections,
                  retry_after_s=settings.retry_after_s, on_error=metrics.on_error if metrics else None,
                  on_open=metrics.bind if metrics else None)


def error_bytes(status: int, code: str, message: str, *, retry_after_s: Optional[int] = None) -> bytes:
    """A complete HTTP/1.1 response carrying the JSON error document, with ``Connection: close``."""
    body = orjson.dumps(error_body(code, message, new_request_id(), status=status))
    phrase = http.HTTPStatus(status).phrase
    head = [f"HTTP/1.1 {status} {phrase}", "content-type: application/json", f"content-length: {len(body)}",
            "connection: close"]
    if retry_after_s is not None:
        head.append(f"retry-after: {retry_after_s}")
    return ("\r\n".join(head) + "\r\n\r\n").encode("latin-1") + body


class GuardMixin:
    """Mixed in before uvicorn's ``HttpToolsProtocol`` or ``H11Protocol`` (:func:`protocol_class`). It only
    uses what both have: ``transport``, ``connections``, ``cycle`` (a ``RequestResponseCycle`` with
    ``more_body``, ``response_started``, ``response_complete``, ``disconnected``, ``message_event``), and the
    hooks ``connection_made``, ``data_received``, ``eof_received``, ``connection_lost``,
    ``on_response_complete``, ``handle_websocket_upgrade`` and ``send_400_response``."""

    limits: Limits = Limits()

    # uvicorn's protocols keep the latest request's cycle in ``self.cycle``; an assignment is seen here, so that
    # the requests still waiting for their answers are known (httptools queues pipelined ones in its own way)
    @property
    def cycle(self):
        return self.__dict__.get("_cycle")

    @cycle.setter
    def cycle(self, value) -> None:
        self.__dict__["_cycle"] = value
        cycles = self.__dict__.setdefault("_cycles", [])
        cycles[:] = [c for c in cycles if not c.response_complete]
        if value is not None:
            cycles.append(value)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._deferred_400: Optional[str] = None  # a malformed request's 400, written once the earlier are answered
        self._head_len = 0  # bytes of the current, incomplete request head
        self._tail = b""  # its last bytes (a head end split between two reads)
        self._head_timer: Optional[asyncio.TimerHandle] = None
        self._body_timer: Optional[asyncio.TimerHandle] = None
        self._seen_cycle = None
        self._peer_eof = False
        self._done = False  # answered / closed here, or upgraded: nothing more to watch
        self._lingering = False  # answered here: what still comes is read and dropped until close
        self._linger_timer: Optional[asyncio.TimerHandle] = None
        self._probe_timer: Optional[asyncio.TimerHandle] = None
        self._probes = iter(())

    # --- timers

    def _arm_head_timer(self) -> None:
        if self._head_timer is None:
            self._head_timer = self.loop.call_later(self.limits.header_timeout_s, self._on_head_timeout)

    def _cancel(self, name: str) -> None:
        timer = getattr(self, name)
        if timer is not None:
            timer.cancel()
            setattr(self, name, None)

    def _stop_watching(self) -> None:
        self._done = True
        self._cancel("_head_timer")
        self._cancel("_body_timer")

    def _refuse(self, status: int, code: str, message: str, reason: str, *, retry_after: bool = False,
                linger_s: float = LINGER_S) -> None:
        """Answer with the JSON error (unless the app already started an answer) and close."""
        self._stop_watching()
        cycle = self.cycle
        # an answer of the app is being written: no second one (a finished one was the previous request's)
        answered = cycle is not None and cycle.response_started and not cycle.response_complete
        if cycle is not None and not cycle.response_complete:
            cycle.disconnected = True  # the app's receive() says http.disconnect, its send() is a no-op
            cycle.message_event.set()
        if not self.transport.is_closing():
            if not answered:
                self.transport.write(error_bytes(status, code, message,
                                                 retry_after_s=self.limits.retry_after_s if retry_after else None))
            self._linger(linger_s)
        if self.limits.on_error is not None:
            self.limits.on_error(reason)
        log.debug("connection %s: %s %s (%s)", getattr(self, "client", None), status, code, reason)

    def _linger(self, seconds: float) -> None:
        """Close after an answer the client may still be sending into: send FIN, read and drop what comes for
        at most ``seconds`` (:data:`LINGER_S`; until the client's EOF), then close. Closing a socket with unread data
        makes the kernel reset the connection, and a reset can destroy the answer before the client reads it
        (what nginx's lingering close avoids)."""
        self._lingering = True
        self.flow.resume_reading()
        try:
            if self.transport.can_write_eof():
                self.transport.write_eof()
        except (OSError, RuntimeError):  # already shut down
            pass
        self._linger_timer = self.loop.call_later(seconds, self._close_now)

    def _close_now(self) -> None:
        self._linger_timer = None
        if not self.transport.is_closing():
            self.transport.close()

    def _on_head_timeout(self) -> None:
        self._head_timer = None
        if self._done or self.transport.is_closing():
            return
        if self._head_len == 0 and not self._tail:  # nothing sent at all: just close
            self._stop_watching()
            self.transport.close()
            if self.limits.on_error is not None:
                self.limits.on_error("idle_timeout")
            return
        self._refuse(408, "request_timeout", f"the request head did not arrive within "
                                             f"{self.limits.header_timeout_s:g} s", "header_timeout")

    def _on_body_timeout(self) -> None:
        self._body_timer = None
        cycle = self.cycle
        if self._done or cycle is None or not cycle.more_body or self.transport.is_closing():
            return
        if cycle.response_started:  # answered early (e.g. 401) and the rest of the body still trickles: close
            self._stop_watching()
            self._linger(LINGER_S)
            if self.limits.on_error is not None:
                self.limits.on_error("body_timeout")
            return
        self._refuse(408, "request_timeout", f"the request body did not arrive within "
                                             f"{self.limits.body_timeout_s:g} s of its head", "body_timeout")

    # --- protocol hooks

    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if self.limits.on_open is not None:
            self.limits.on_open(self.connections)
        if len(self.connections) > self.limits.max_connections:
            self._refuse(503, "too_many_connections", f"{self.limits.max_connections} connections are open "
                                                      "already; retry later", "too_many_connections", retry_after=True,
                         linger_s=CAP_LINGER_S)
            return
        self._arm_head_timer()  # the first request's head must arrive in time (a silent client is closed)

    def _reading_body(self) -> bool:
        cycle = self.cycle
        return cycle is not None and cycle is self._seen_cycle and cycle.more_body

    def data_received(self, data: bytes) -> None:
        if self._lingering or self._deferred_400 is not None:  # nothing after a malformed request is read
            return
        if self._done:
            super().data_received(data)
            return
        if not self._reading_body():  # these bytes are (the start of) a request head
            if self._head_len == 0 and not self._tail:
                self._arm_head_timer()  # a kept-alive connection's next request
            window = self._tail + data
            m = _HEAD_END.search(window)
            size = self._head_len + (len(data) if m is None else m.end() - len(self._tail))
            if size > self.limits.max_header_bytes:
                self._refuse(431, "headers_too_large", f"the request head exceeds {self.limits.max_header_bytes} "
                                                       "bytes (request line and headers)", "headers_too_large")
                return
            if m is None:
                self._head_len += len(data)
                self._tail = window[-3:]
        super().data_received(data)
        self._after_parse()

    def _after_parse(self) -> None:
        if self._done:
            return
        cycle = self.cycle
        if cycle is not None and cycle is not self._seen_cycle:  # the parser finished a new request head
            self._seen_cycle = cycle
            self._head_len, self._tail = 0, b""
            self._cancel("_head_timer")
            self._cancel("_body_timer")
            if cycle.more_body:
                self._body_timer = self.loop.call_later(self.limits.body_timeout_s, self._on_body_timeout)
        if cycle is not None and not cycle.more_body:
            self._cancel("_body_timer")

    def eof_received(self) -> Optional[bool]:
        """The client shut down its sending side. Keep ours open while a complete request awaits its
        answer; refuse a request it can no longer complete; otherwise close as uvicorn does."""
        cycle = self.cycle
        if self._lingering:
            self._close_now()
            return None
        if self._deferred_400 is not None:
            self._peer_eof = True
            return True  # half-open: the earlier answers, then the 400, then the close
        if self._done:
            return None
        if self._head_len or self._tail:
            self._refuse(400, "bad_request", "the client closed its side in the middle of a request head",
                         "half_closed_mid_request")
            return None
        if cycle is not None and cycle.more_body and not cycle.response_complete:
            self._refuse(400, "bad_request", "the client closed its side before the request body was complete",
                         "half_closed_mid_request")
            return None
        if cycle is not None and not cycle.response_complete:
            self._peer_eof = True
            self._stop_watching()
            self._probe_peer(cycle)
            return True  # half-open: the answer is written, then the connection closed (on_response_complete)
        return None

    def _probe_peer(self, cycle) -> None:
        """A FIN says the client will send nothing more; it does not say whether it still reads (a
        half-close) or is gone (it closed its socket). Data sent to a closed socket is answered with a reset,
        so send a ``100 Continue`` (an HTTP/1.1 client must accept an unexpected 1xx before the answer) and
        look for that reset: then the client is gone, and its request is given up as on a disconnect (its
        queued frame is dropped, 499), else the answer follows when it is ready."""
        if cycle.response_started or cycle.scope.get("http_version") not in ("1.1", None):
            return  # a 1xx must not go to an HTTP/1.0 client
        cycle.waiting_for_100_continue = False
        self.transport.write(b"HTTP/1.1 100 Continue\r\n\r\n")
        self._probes = iter(PROBE_AFTER_S)
        self._next_probe(cycle)

    def _next_probe(self, cycle) -> None:
        delay = next(self._probes, PROBE_AFTER_S[-1])
        self._probe_timer = self.loop.call_later(delay, self._check_peer, cycle)

    def _check_peer(self, cycle) -> None:
        self._probe_timer = None
        if self.transport.is_closing() or cycle.response_complete or cycle.disconnected:
            return
        sock = self.transport.get_extra_info("socket")
        try:
            err = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) if sock is not None else 0
        except OSError:
            err = 0
        if err:  # reset: the client closed its socket, nobody reads the answer
            self.transport.close()  # uvicorn marks the request disconnected: the app gives it up
            if self.limits.on_error is not None:
                self.limits.on_error("client_gone")
            return
        self._next_probe(cycle)

    def _unanswered(self) -> list:
        """The requests received whole and not yet answered, in order (not the one being parsed)."""
        latest = self.cycle
        parsing = latest if latest is not None and latest.more_body and not latest.response_complete else None
        return [c for c in self.__dict__.get("_cycles", ()) if c is not parsing and not c.response_complete
                and not c.disconnected]

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if self._deferred_400 is not None:
            if not self._unanswered():
                msg, self._deferred_400 = self._deferred_400, None
                self._refuse(400, "bad_request", f"malformed HTTP request: {msg}", "bad_framing")
            return
        if self._peer_eof and (self.cycle is None or self.cycle.response_complete) and not self.transport.is_closing():
            self.transport.close()  # the client can send nothing more: every request it sent is answered

    def connection_lost(self, exc) -> None:
        self._stop_watching()
        self._cancel("_linger_timer")
        self._cancel("_probe_timer")
        super().connection_lost(exc)

    def handle_websocket_upgrade(self, *args: Any) -> None:
        self._stop_watching()  # the WebSocket protocol takes the connection over (its own ping timeouts)
        super().handle_websocket_upgrade(*args)

    def send_400_response(self, msg: str) -> None:
        """What the parser refuses (malformed request line, headers, chunked framing): the JSON error, once
        every request received before the malformed one is answered (see the module)."""
        if self._unanswered():
            latest = self.cycle
            if latest is not None and latest.more_body and not latest.response_complete:  # malformed in its body:
                latest.disconnected = True  # never answered (and never started, when httptools had queued it)
                pipeline = getattr(self, "pipeline", None)
                if pipeline is not None:
                    for item in [i for i in pipeline if i[0] is latest]:
                        pipeline.remove(item)
            self._deferred_400 = msg
            self._cancel("_head_timer")
            self._cancel("_body_timer")
            return
        self._refuse(400, "bad_request", f"malformed HTTP request: {msg}", "bad_framing")


def protocol_class(parser: str, limits: Limits) -> type:
    """uvicorn's protocol for ``parser`` (``auto`` = httptools when installed, else h11) with
    :class:`GuardMixin` and ``limits``."""
    if parser == "auto":
        try:
            import httptools  # noqa: F401

            parser = "httptools"
        except ImportError:  # pragma: no cover
            parser = "h11"
    if parser == "httptools":
        from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol as base
    elif parser == "h11":
        from uvicorn.protocols.http.h11_impl import H11Protocol as base
    else:
        raise ValueError(f"unknown HTTP parser {parser!r}: auto, httptools or h11")
    return type(f"Silica{base.__name__}", (GuardMixin, base), {"limits": limits})


def uvicorn_config(app, settings, **overrides):
    """The ``uvicorn.Config`` of ``silica serve`` (and of the loopback test server): WebSocket limits, the
    keep-alive timeout and the guarded HTTP protocol from ``settings``; ``overrides`` win."""
    import uvicorn

    metrics = getattr(getattr(app, "state", None), "connection_metrics", None)
    kw = dict(
        host=settings.host, port=settings.port, log_level=settings.log_level.lower(),
        access_log=settings.access_log, lifespan="on", ws_max_size=settings.max_upload_bytes,
        ws_ping_interval=settings.ws_ping_interval_s, ws_ping_timeout=settings.ws_ping_timeout_s,
        ws_per_message_deflate=settings.ws_deflate,
        server_header=False, proxy_headers=True, forwarded_allow_ips=settings.forwarded_allow_ips,
        timeout_keep_alive=settings.keepalive_timeout_s,
        http=protocol_class(settings.http_parser, limits_from(settings, metrics)),
        # h11 refuses an oversized head itself (400) only past this; GuardMixin answers 431 before
        h11_max_incomplete_event_size=settings.max_header_bytes + 4096,
    )
    kw.update(overrides)
    config = uvicorn.Config(app, **kw)  # (configures uvicorn's loggers: the filter goes on after)
    redact_keys_in_logs()
    return config
