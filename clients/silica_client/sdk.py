"""``SilicaClient`` (sync) and ``AsyncSilicaClient`` (async) over httpx.

Both keep one connection pool (HTTP keep-alive, connection reuse), ask for the binary response format
(``application/x-silica``) unless ``response_format="json"``, retry 503 per :class:`RetryPolicy`
(the server's ``Retry-After`` plus jittered backoff, a bounded number of times, never past the call's
``timeout``) and never retry a 4xx.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import Any, Callable, Optional, Union

import httpx
import orjson

from silica_protocol import wire
from silica_protocol.errors import InputError
from silica_protocol.wire.options import PredictFields, describe

from . import inputs as _in
from .errors import ConnectionFailed, SilicaClientError, error_for
from .results import PredictResult
from .retry import RetryPolicy, parse_retry_after
from .stream import AsyncStream, Stream

DEFAULT_URL = "http://127.0.0.1:8000"
#: response_format -> Accept header (the protocol's media types). Binary (SLC1) is the default: raw blobs, no base64.
RESPONSE_MEDIA_TYPES = wire.MEDIA_TYPES
#: the request's options a call passes as they are, by their own names (their declarations, bounds and docs:
#: :class:`~silica_protocol.wire.options.PredictFields`); the SDK makes the others itself: ``intrinsics``
#: (any four-number form), ``depth_scale`` (from ``depth_units``) and ``timeout_ms`` (from ``timeout``)
OPTIONS = tuple(n for n in PredictFields.model_fields if n not in ("intrinsics", "depth_scale", "timeout_ms"))
#: Extra seconds given to the HTTP read beyond the request's own deadline (compute + transfer).
READ_MARGIN_S = 30.0


#: the connection went before a complete answer arrived (read / write failures, a truncated body)
_DROPPED = (httpx.ReadError, httpx.WriteError, httpx.RemoteProtocolError)

@dataclass
class PreparedRequest:
    """A predict request as it goes on the wire (built once, re-sent unchanged on retries)."""

    files: dict
    data: dict
    headers: dict
    deadline: Optional[float]  # time.monotonic() by which the call must be done, or None
    response_format: str


def build_predict_request(
    image, depth=None, intrinsics=None, *, timeout: Optional[float] = None, depth_units: Optional[str] = None,
    depth_scale: Optional[float] = None, depth_encoding: str = "png16", image_encoding: str = "png",
    response_format: str = "binary", **options,
) -> PreparedRequest:
    """Validate and encode the caller's arguments into multipart fields (no I/O besides reading files).
    ``options``: any of :data:`OPTIONS`, as the service declares them."""
    _in.check_options(options, OPTIONS, "predict()")
    if response_format not in RESPONSE_MEDIA_TYPES:
        raise ValueError(f"response_format must be one of {', '.join(RESPONSE_MEDIA_TYPES)}, not {response_format!r}")
    img, media, ext = _in.encode_image(image, image_encoding=image_encoding)
    files: dict[str, Any] = {"image": (f"image.{ext}", img, media)}
    fields: dict[str, Any] = dict(options)
    if depth is not None:
        dbytes, scale, dext = _in.encode_depth(depth, depth_units=depth_units, depth_scale=depth_scale,
                                               depth_encoding=depth_encoding)
        files["depth"] = (f"depth.{dext}", dbytes, "image/png" if dext == "png" else "application/octet-stream")
        fields["depth_scale"] = float(scale)
    elif depth_units is not None or depth_scale is not None:
        raise ValueError("depth_units / depth_scale given without depth")
    if intrinsics is not None:
        fields["intrinsics"] = _in.format_intrinsics(intrinsics)
    deadline = None
    if timeout is not None:
        if not timeout > 0:
            raise ValueError(f"timeout must be positive seconds, got {timeout}")
        fields["timeout_ms"] = max(1, int(timeout * 1000))
        deadline = time.monotonic() + timeout
    try:  # the service's own field declarations: a bad value fails here, before any I/O
        data = PredictFields.parse(fields).to_fields()
    except InputError as exc:
        raise ValueError(f"{exc} [{exc.code}]") from exc
    return PreparedRequest(files, data, {"Accept": RESPONSE_MEDIA_TYPES[response_format]}, deadline, response_format)


def _error_from_response(resp: httpx.Response, attempts: int):
    code, message, rid = f"http_{resp.status_code}", resp.reason_phrase or "", resp.headers.get("x-request-id")
    retryable = None
    try:
        doc = orjson.loads(resp.content)
        err = doc.get("error") if isinstance(doc, dict) else None
        if isinstance(err, dict):
            code = err.get("code") or code
            message = err.get("message") or message
            rid = err.get("request_id") or rid
            retryable = err.get("retryable") if isinstance(err.get("retryable"), bool) else None
        elif isinstance(doc, dict) and "detail" in doc:  # a framework-level error (e.g. 404 route)
            message = str(doc["detail"])
    except Exception:
        message = resp.text[:200] or message
    return error_for(resp.status_code, code, message, rid, parse_retry_after(resp.headers.get("retry-after")), attempts,
                     retryable)


def parse_response(resp: httpx.Response, *, attempts: int, round_trip_ms: float) -> PredictResult:
    if resp.status_code != 200:
        raise _error_from_response(resp, attempts)
    ctype = resp.headers.get("content-type", "").split(";")[0].strip()
    kw = {"attempts": attempts, "round_trip_ms": round_trip_ms}
    if ctype == wire.MEDIA_TYPES["binary"] or resp.content[:4] == wire.RESULT_MAGIC:
        return PredictResult.from_binary(resp.content, **kw)
    if "msgpack" in ctype:
        return PredictResult.from_msgpack(resp.content, **kw)
    return PredictResult.from_json(resp.content, **kw)


class _Base:
    def __init__(self, base_url: str = DEFAULT_URL, *, api_key: Optional[str] = None,
                 retry: Union[RetryPolicy, int, None] = None, timeout: Optional[float] = 60.0,
                 response_format: str = "binary", max_connections: int = 16, headers: Optional[dict] = None,
                 sleep: Optional[Callable[[float], Any]] = None):
        """
        Args:
            base_url: the service, e.g. ``http://127.0.0.1:8000``.
            api_key: sent as ``Authorization: Bearer <key>`` (and ``X-API-Key``) when set.
            retry: a :class:`RetryPolicy`, or an int = ``max_retries`` (0 disables retries).
            timeout: default per-call budget in seconds (the server deadline and the HTTP timeout);
                ``None`` = no deadline.
            response_format: ``"binary"`` (default), ``"json"`` or ``"msgpack"``.
            sleep: how retries wait (``time.sleep`` / ``asyncio.sleep`` by default); for embedding.
        """
        if isinstance(retry, int):
            retry = RetryPolicy(max_retries=retry)
        self.base_url = base_url.rstrip("/")
        self.retry = retry or RetryPolicy()
        self.timeout = timeout
        self.response_format = response_format
        self.api_key = api_key
        self._headers = {"User-Agent": "silica-sdk/0.1"}
        if api_key:
            self._headers["Authorization"] = f"Bearer {api_key}"
            self._headers["X-API-Key"] = api_key
        self._headers.update(headers or {})
        self._limits = httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections,
                                    keepalive_expiry=30.0)
        self._sleep = sleep

    def _url(self, path: str) -> str:
        return self.base_url + path

    def _build(self, image, depth, intrinsics, kw) -> PreparedRequest:
        kw.setdefault("response_format", self.response_format)
        if "timeout" not in kw:
            kw["timeout"] = self.timeout
        req = build_predict_request(image, depth, intrinsics, **kw)
        req.headers = {**self._headers, **req.headers}
        return req

    @staticmethod
    def _http_timeout(req: PreparedRequest) -> httpx.Timeout:
        if req.deadline is None:
            return httpx.Timeout(10.0, read=None)
        left = max(0.001, req.deadline - time.monotonic())
        return httpx.Timeout(10.0, read=left + READ_MARGIN_S)

    def _next_delay(self, req: PreparedRequest, attempt: int, retry_after: Optional[float]) -> Optional[float]:
        """Seconds to wait before the next try, or None to give up (out of retries or out of time)."""
        if attempt >= self.retry.max_retries:
            return None
        delay = self.retry.delay(attempt, retry_after)
        if req.deadline is not None and time.monotonic() + delay >= req.deadline:
            return None
        return delay

    def _after_try(self, req: PreparedRequest, attempt: int, resp: Optional[httpx.Response],
                   exc: Optional[Exception]) -> Optional[float]:
        """The retry rule, shared by both clients: after try ``attempt`` (0-based) gave ``resp`` or raised
        ``exc``, the seconds to wait before the next try, or None when ``resp`` is the answer. Raises
        :class:`ConnectionFailed` when the server cannot be reached (and retrying is over) or timed out."""
        if exc is not None:
            if isinstance(exc, httpx.ConnectError):
                delay = self._next_delay(req, attempt, None) if self.retry.retry_connect_errors else None
                if delay is None:
                    raise ConnectionFailed(f"cannot reach {self.base_url}: {exc}") from exc
                return delay
            if isinstance(exc, _DROPPED):  # the connection went mid-answer (a replica killed behind a proxy):
                delay = self._next_delay(req, attempt, None) if self.retry.retry_connect_errors else None
                if delay is None:  # predict is idempotent, so another try is safe
                    raise ConnectionFailed(f"{self.base_url} dropped the connection before answering: {exc}") from exc
                return delay
            raise ConnectionFailed(f"{self.base_url} did not answer in time: {exc}") from exc
        if resp.status_code != 503 or not self.retry.should_retry(resp.status_code, attempt):
            return None
        return self._next_delay(req, attempt, parse_retry_after(resp.headers.get("retry-after")))

    @staticmethod
    def _remaining_timeout_ms(req: PreparedRequest) -> None:
        if req.deadline is not None:  # a retry gets only what is left of the caller's budget
            req.data["timeout_ms"] = str(max(1, int((req.deadline - time.monotonic()) * 1000)))


class SilicaClient(_Base):
    """Synchronous client. Thread-safe; use as a context manager or call :meth:`close`.

    >>> with SilicaClient("http://127.0.0.1:8000") as c:          # doctest: +SKIP
    ...     r = c.predict("photo.jpg")
    ...     r.mask.shape, r.timings.compute
    """

    def __init__(self, base_url: str = DEFAULT_URL, *, transport: Optional[httpx.BaseTransport] = None,
                 http_client: Optional[httpx.Client] = None, **kw):
        """``transport`` / ``http_client``: use a given httpx transport or whole client (e.g. starlette's
        ``TestClient(app)``, which is an ``httpx.Client``); a given client is not closed by :meth:`close`."""
        super().__init__(base_url, **kw)
        self._owns_http = http_client is None
        self._http = http_client or httpx.Client(base_url=self.base_url, limits=self._limits, transport=transport,
                                                 timeout=httpx.Timeout(10.0, read=None))
        self._sleep = self._sleep or time.sleep

    def __enter__(self) -> "SilicaClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._owns_http:
            self._http.close()

    def predict(self, image, depth=None, intrinsics=None, **kw) -> PredictResult:
        """One frame -> :class:`PredictResult`.

        Args:
            image: path, bytes (JPEG/PNG/WebP), PIL image or numpy array.
            depth: registered sensor depth: path/bytes of a 16-bit PNG or ``.npy``, or an array with
                ``depth_units="m"|"mm"`` (or ``depth_scale`` units per metre).
            intrinsics: ``(fx, fy, cx, cy)`` in pixels of the image as sent (needed for ``points``).
            timeout: seconds; the server deadline (never computed if still queued past it) and the
                budget retries must fit in.
            response_format: ``"binary"`` (default), ``"json"`` or ``"msgpack"``.
            **options: the request's options by their names (lists and dicts where the form takes comma
                lists), checked here as the service checks them (a bad value is ValueError naming its code):
{options}
        Raises:
            BadRequestError (4xx), AuthError (401), ServiceUnavailable (503 after the retries),
            DeadlineExceeded (504), APIError (other), ConnectionFailed.
        """
        req = self._build(image, depth, intrinsics, kw)
        return self._send(req)

    if predict.__doc__:  # (python -OO drops docstrings)
        predict.__doc__ = predict.__doc__.format(options=describe(PredictFields, OPTIONS, indent=16))

    def _send(self, req: PreparedRequest) -> PredictResult:
        attempt = 0
        while True:
            t0 = time.perf_counter()
            resp = exc = None
            try:
                resp = self._http.post(self._url("/v1/predict"), files=req.files, data=req.data, headers=req.headers,
                                       timeout=self._http_timeout(req))
            except (httpx.ConnectError, httpx.TimeoutException, *_DROPPED) as e:
                exc = e
            rt = (time.perf_counter() - t0) * 1000.0
            delay = self._after_try(req, attempt, resp, exc)
            if delay is None:
                return parse_response(resp, attempts=attempt + 1, round_trip_ms=rt)
            self._sleep(delay)
            attempt += 1
            self._remaining_timeout_ms(req)

    def get(self, path: str) -> httpx.Response:
        """A plain GET on the service (``/v1/info``, ``/readyz``, ...)."""
        return self._http.get(self._url(path), headers=self._headers)

    def info(self) -> dict:
        resp = self._http.get(self._url("/v1/info"), headers=self._headers)
        if resp.status_code != 200:
            raise _error_from_response(resp, 1)
        return resp.json()

    def ready(self) -> bool:
        try:
            return self._http.get(self._url("/readyz"), headers=self._headers).status_code == 200
        except httpx.HTTPError:
            return False

    def wait_ready(self, timeout: float = 60.0, interval: float = 0.2, *, process=None) -> None:
        """Block until ``/readyz`` is 200. ``process``: the ``subprocess.Popen`` serving it, if you
        started one; its exit ends the wait at once (with its return code) instead of at the timeout."""
        end = time.monotonic() + timeout
        while not self.ready():
            if process is not None and process.poll() is not None:
                raise SilicaClientError(f"the server process exited with {process.returncode} before "
                                        f"{self.base_url} was ready")
            if time.monotonic() > end:
                raise SilicaClientError(f"{self.base_url} not ready after {timeout} s")
            time.sleep(interval)

    def stream(self, **kw):
        """A robot streaming session run on a background thread; see :class:`silica_client.stream.Stream`."""
        kw.setdefault("api_key", self.api_key)
        return Stream(self.base_url, **kw)


class AsyncSilicaClient(_Base):
    """Asynchronous client; ``async with AsyncSilicaClient(url) as c: r = await c.predict(...)``."""

    def __init__(self, base_url: str = DEFAULT_URL, *, transport: Optional[httpx.AsyncBaseTransport] = None,
                 http_client: Optional[httpx.AsyncClient] = None, **kw):
        super().__init__(base_url, **kw)
        self._owns_http = http_client is None
        self._http = http_client or httpx.AsyncClient(base_url=self.base_url, limits=self._limits,
                                                      transport=transport, timeout=httpx.Timeout(10.0, read=None))
        self._sleep = self._sleep or asyncio.sleep

    async def __aenter__(self) -> "AsyncSilicaClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        if self._owns_http:
            await self._http.aclose()

    async def predict(self, image, depth=None, intrinsics=None, **kw) -> PredictResult:
        """As :meth:`SilicaClient.predict`; image encoding runs in a worker thread."""
        req = await asyncio.to_thread(self._build, image, depth, intrinsics, kw)
        return await self._send(req)

    async def post_once(self, req: PreparedRequest) -> httpx.Response:
        """One attempt, no retries, no parsing (what the load tool measures)."""
        return await self._http.post(self._url("/v1/predict"), files=req.files, data=req.data, headers=req.headers,
                                     timeout=self._http_timeout(req))

    async def _send(self, req: PreparedRequest) -> PredictResult:
        attempt = 0
        while True:
            t0 = time.perf_counter()
            resp = exc = None
            try:
                resp = await self.post_once(req)
            except (httpx.ConnectError, httpx.TimeoutException, *_DROPPED) as e:
                exc = e
            rt = (time.perf_counter() - t0) * 1000.0
            delay = self._after_try(req, attempt, resp, exc)
            if delay is None:
                return await asyncio.to_thread(parse_response, resp, attempts=attempt + 1, round_trip_ms=rt)
            await self._sleep(delay)
            attempt += 1
            self._remaining_timeout_ms(req)

    async def info(self) -> dict:
        resp = await self._http.get(self._url("/v1/info"), headers=self._headers)
        if resp.status_code != 200:
            raise _error_from_response(resp, 1)
        return resp.json()

    async def ready(self) -> bool:
        try:
            return (await self._http.get(self._url("/readyz"), headers=self._headers)).status_code == 200
        except httpx.HTTPError:
            return False

    def stream(self, **kw):
        """``async with client.stream(outputs=[...]) as s: s.send(frame); async for ev in s: ...``"""
        kw.setdefault("api_key", self.api_key)
        return AsyncStream(self.base_url, **kw)
