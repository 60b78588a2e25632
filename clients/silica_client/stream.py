"""Robot streaming over ``WS /v1/stream``.

``send()`` never blocks the robot's loop: it stamps the frame and hands it to a one-slot outbox; a
background task encodes it (in a worker thread) and writes it to the socket. If the link is slower
than the robot, an unsent frame is replaced by the newer one and reported as ``dropped`` (latest
frame wins, on the client too). Replies arrive as :class:`~silica_client.results.StreamEvent` s through an
async iterator or an ``on_event`` callback: ``result``, ``superseded``, ``expired``, ``error``,
``dropped`` and ``lost`` (sent, but the connection went down before the reply). The connection is
re-opened automatically with jittered exponential backoff and the session config is sent again.

Async::

    async with AsyncSilicaClient(url).stream(outputs=["mask", "fused_depth"]) as s:
        s.send(rgb, depth_mm, stamp=capture_time)       # returns at once
        async for ev in s:
            if ev.ok: use(ev.result.fused_depth)

Sync (a background thread runs the event loop)::

    with SilicaClient(url).stream(outputs=["mask"], on_event=handle) as s:
        while robot.ok(): s.send(camera.read())
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import queue
import random
import threading
import time
from collections import deque
from typing import Any, Callable, Optional

import numpy as np
import orjson

from silica_protocol import wire
from silica_protocol.errors import InputError
from silica_protocol.maths.geometry import Intrinsics
from silica_protocol.wire import codecs
from silica_protocol.wire.options import StreamConfig, describe

from . import inputs as _in
from .edge import edge_formats, fuse_locally
from .errors import SilicaClientError
from .results import PredictResult, StreamEvent

log = logging.getLogger("silica.stream")

_STATUS_KINDS = ("superseded", "expired", "error")
#: the session config's options a stream passes as they are, by their own names (their declarations, bounds and
#: docs: :class:`~silica_protocol.wire.options.StreamConfig`); ``depth_scale`` the stream makes from ``depth_units``
OPTIONS = tuple(n for n in StreamConfig.model_fields if n not in ("type", "depth_scale"))
#: what edge fusion keeps on the robot instead of sending (the service then answers the maps only)
EDGE_LOCAL = ("outputs", "formats", "intrinsics", "fusion")
#: handshake refusals worth reconnecting for when the server does not say (servers before ``retryable``)
TRANSIENT_CODES = frozenset({"not_ready", "shutting_down", "too_many_streams"})


def _is_transient(err: dict) -> bool:
    """A refusal worth reconnecting for: the server's ``retryable`` flag, else the known codes; a bad
    config or API key is final."""
    flag = err.get("retryable")
    return bool(flag) if isinstance(flag, bool) else err.get("code") in TRANSIENT_CODES


class _Transient(Exception):
    """The service refused the session for now; reconnect with backoff."""


def _tags(doc: dict) -> dict:
    """A message's frame tags: under ``frame`` (the layout HTTP results share), else flat (older servers)."""
    f = doc.get("frame") if isinstance(doc.get("frame"), dict) else doc
    return {"seq": f.get("seq"), "frame_id": f.get("frame_id"), "stamp": f.get("stamp")}


class StreamConfigError(SilicaClientError):
    """The service refused the session config (it will not be retried)."""

    def __init__(self, error: dict):
        super().__init__(f"{error.get('code')}: {error.get('message')}")
        self.error = error


def ws_url(base_url: str) -> str:
    if base_url.startswith("https://"):
        return "wss://" + base_url[len("https://"):] + "/v1/stream"
    if base_url.startswith("http://"):
        return "ws://" + base_url[len("http://"):] + "/v1/stream"
    return base_url.rstrip("/") + ("" if base_url.endswith("/v1/stream") else "/v1/stream")


class _Pending:
    __slots__ = ("seq", "frame_id", "stamp", "image", "depth")

    def __init__(self, seq, frame_id, stamp, image, depth):
        self.seq, self.frame_id, self.stamp, self.image, self.depth = seq, frame_id, stamp, image, depth


class AsyncStream:
    """One streaming session (reconnecting). Create with ``AsyncSilicaClient.stream(...)``.

    Args:
        **options: the session config by its fields' names (docs/api.md; checked here as the service checks
            them, a bad value is ValueError naming its code; ``intrinsics`` in any four-number form):
{options}
        depth_units / depth_scale: units of depth arrays passed to :meth:`send` (PNG bytes: scale).
        depth_encoding: how depth arrays travel: ``"png16"`` (default), ``"u16.zst"`` (the cheapest to
            encode), ``"jxl16"`` (lossless JPEG XL, the fewest bytes; needs ``imagecodecs``) or ``"npy"``.
        image_encoding: how arrays are sent: ``"jpeg"`` (default, what robots stream) or ``"png"``;
            ``jpeg_quality`` its quality.
        image_size: ``"model"``: send the image downsized to the model's processing size (the service
            says it in the ready message); outputs stay at the depth's size. None (default): as given.
        max_in_flight: at most this many frames sent but unanswered (default 2); a newer frame waits in the
            one-slot outbox (and replaces an older one there), so frames do not age in socket buffers.
            None: no bound (each frame is written as soon as the socket takes it).
        edge_fusion: the service returns the model's maps at its processing size only, and alignment,
            fusion and the point cloud run here, on the depth you pass to :meth:`send` (which then never
            crosses the link; the image goes downsized); see :mod:`silica_client.edge`.
        on_event: called with every :class:`StreamEvent` (then the async iterator gets nothing).
        reconnect: re-open the socket when it drops; ``max_backoff`` caps the wait between tries.
    """

    def __init__(self, base_url: str, *, depth_units: Optional[str] = None, depth_scale: Optional[float] = None,
                 depth_encoding: str = "png16", image_encoding: str = "jpeg", jpeg_quality: int = 90,
                 image_size: Optional[str] = None, max_in_flight: Optional[int] = 2, edge_fusion: bool = False,
                 on_event: Optional[Callable[[StreamEvent], Any]] = None, api_key: Optional[str] = None,
                 reconnect: bool = True, max_backoff: float = 2.0, connect_timeout: float = 10.0,
                 extra_config: Optional[dict] = None, **options):
        _in.check_options(options, OPTIONS, "stream()")
        if options.get("intrinsics") is not None:
            options["intrinsics"] = _in.intrinsics_list(options["intrinsics"])
        if depth_encoding not in _in.DEPTH_ENCODINGS:
            raise ValueError(f"depth_encoding must be one of {', '.join(_in.DEPTH_ENCODINGS)}, not {depth_encoding!r}")
        if image_size not in (None, "model"):
            raise ValueError(f"image_size must be None or 'model', not {image_size!r}")
        if max_in_flight is not None and int(max_in_flight) < 1:
            raise ValueError("max_in_flight must be at least 1 (or None for no bound)")
        self.url = ws_url(base_url)
        self.max_in_flight = None if max_in_flight is None else int(max_in_flight)
        self.edge_fusion = bool(edge_fusion)
        self._image_size = "model" if edge_fusion else image_size
        self._edge = None
        if edge_fusion:  # kept here, on the robot (the service sees the downsized image only); the rest goes
            local = {k: options.pop(k, None) for k in EDGE_LOCAL}
            self._edge = {"intrinsics": Intrinsics(*local["intrinsics"]) if local["intrinsics"] else None,
                          "fusion": local["fusion"] or "replace",
                          "outputs": tuple(local["outputs"]) if local["outputs"] is not None else None}
        config: dict[str, Any] = dict(options)
        # units of depth *arrays* given to send(); PNG bytes are sent untouched, in the session's
        # depth_scale (depth_scale if given, else 1000 = mm), and arrays are written in that scale too
        self._depth_scale = _in.resolve_depth_scale(depth_units, depth_scale)
        if self._depth_scale is not None:
            config["depth_scale"] = 1000.0 if depth_units is not None else self._depth_scale
        try:  # the service's own declaration of the config (silica_protocol.wire.options): bad values fail here
            self.config: dict[str, Any] = StreamConfig.parse(config).to_message()
        except InputError as exc:
            raise ValueError(f"{exc} [{exc.code}]") from exc
        self.config.update(extra_config or {})
        self._depth_units, self._depth_encoding = depth_units, depth_encoding
        self._image_encoding, self._jpeg_quality = image_encoding, jpeg_quality
        self._on_event = on_event
        self._headers = {"Authorization": f"Bearer {api_key}", "X-API-Key": api_key} if api_key else {}
        self.reconnect, self.max_backoff, self.connect_timeout = reconnect, max_backoff, connect_timeout

        self.session_id: Optional[str] = None
        self.server_config: Optional[dict] = None
        self.server_model: dict = {}  # the ready message's model facts (processing_resolution, map_resize, ...)
        self.connects = 0
        self.stats = {k: 0 for k in ("sent", "result", "superseded", "expired", "error", "dropped", "lost")}
        self._seq = itertools.count()
        self._outbox: deque[_Pending] = deque()
        self._inflight: dict[int, _Pending] = {}
        self._encoding: Optional[_Pending] = None  # taken from the outbox, not sent yet
        self._events: asyncio.Queue = asyncio.Queue()
        self._wake = asyncio.Event()
        self._connected = asyncio.Event()
        self._closing = False
        self._ws = None
        self._task: Optional[asyncio.Task] = None
        self._loop: Optional[asyncio.AbstractEventLoop] = None
        self._fatal: Optional[BaseException] = None
        self._rng = random.Random()

    if __doc__:  # (python -OO drops docstrings)
        __doc__ = __doc__.format(options=describe(StreamConfig, OPTIONS, indent=12))

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> "AsyncStream":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def _edge_config(self) -> None:
        """The edge-fusion session asks for the maps the model has, at its processing size."""
        import httpx

        base = self.url[:-len("/v1/stream")].replace("wss://", "https://", 1).replace("ws://", "http://", 1)
        async with httpx.AsyncClient(timeout=self.connect_timeout, headers=self._headers) as http:
            r = await http.get(base + "/v1/info")
        if r.status_code != 200:
            raise SilicaClientError(f"edge fusion needs {base}/v1/info: {r.status_code} {r.text[:200]}")
        available = r.json().get("outputs") or {}
        maps = [o for o in ("glass_prob", "depth_map") if o in available]
        self.config.update(outputs=maps, formats={o: edge_formats()[o] for o in maps}, resolution="model")

    async def start(self, wait: bool = True) -> None:
        """Open the session; with ``wait`` return once the server said ``ready`` (raises if refused)."""
        self._loop = asyncio.get_running_loop()
        if self.edge_fusion:
            await self._edge_config()
        self._task = asyncio.create_task(self._run(), name="silica-stream")
        if wait:
            waiter = asyncio.create_task(self._connected.wait())
            done, _ = await asyncio.wait({waiter, self._task}, timeout=self.connect_timeout,
                                         return_when=asyncio.FIRST_COMPLETED)
            if self._task in done:
                waiter.cancel()
                self._task.result()  # raises the config error
            if waiter not in done:
                waiter.cancel()
                raise SilicaClientError(f"no stream session with {self.url} after {self.connect_timeout} s")

    async def close(self, drain: float = 0.0) -> None:
        """Stop; with ``drain`` seconds wait that long for replies to frames in flight first."""
        end = time.monotonic() + drain
        while drain and (self._inflight or self._outbox or self._encoding) and time.monotonic() < end and \
                self._fatal is None:
            await asyncio.sleep(0.01)
        self._closing = True
        self._wake.set()
        if self._ws is not None:
            await self._ws.close()
        if self._task is not None:
            try:
                await asyncio.wait_for(self._task, 5.0)
            except (asyncio.TimeoutError, Exception):
                self._task.cancel()
        for p in list(self._outbox):
            self._emit("dropped", p)
        self._outbox.clear()
        for p in list(self._inflight.values()):
            self._emit("lost", p)
        self._inflight.clear()
        self._events.put_nowait(None)

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    @property
    def in_flight(self) -> int:
        return len(self._inflight)

    # ------------------------------------------------------------------ the robot side

    def send(self, image, depth=None, *, frame_id: Optional[str] = None, seq: Optional[int] = None,
             stamp: Optional[float] = None) -> int:
        """Queue a frame and return its seq at once. ``stamp`` defaults to now (the capture time).

        Call from the event loop's thread (``Stream.send`` is the thread-safe form)."""
        if self._closing:
            raise SilicaClientError("stream is closed")
        if self._fatal is not None:
            raise self._fatal
        s = next(self._seq) if seq is None else int(seq)
        p = _Pending(s, frame_id if frame_id is not None else str(s), time.time() if stamp is None else float(stamp),
                     image, depth)
        while self._outbox:  # one slot: an unsent older frame is worthless now
            self._emit("dropped", self._outbox.popleft())
        self._outbox.append(p)
        self._wake.set()
        return s

    def __aiter__(self):
        return self

    async def __anext__(self) -> StreamEvent:
        ev = await self._events.get()
        if ev is None:
            self._events.put_nowait(None)
            raise StopAsyncIteration
        return ev

    async def next_event(self, timeout: Optional[float] = None) -> Optional[StreamEvent]:
        """The next event, or None on timeout / when the stream is closed."""
        try:
            ev = await asyncio.wait_for(self._events.get(), timeout)
        except asyncio.TimeoutError:
            return None
        if ev is None:
            self._events.put_nowait(None)
        return ev

    async def ping(self, timeout: float = 5.0) -> float:
        """Application-level ping; returns the round trip in seconds."""
        self._pong = asyncio.get_running_loop().create_future()
        t0 = time.perf_counter()
        await self._ws.send(orjson.dumps({"type": "ping"}).decode())
        await asyncio.wait_for(self._pong, timeout)
        return time.perf_counter() - t0

    # ------------------------------------------------------------------ internals

    def _emit(self, kind: str, p: Optional[_Pending] = None, *, seq=None, frame_id=None, stamp=None,
              result: Optional[PredictResult] = None, error: Optional[dict] = None) -> None:
        if p is not None:
            seq, frame_id, stamp = p.seq, p.frame_id, p.stamp
        ev = StreamEvent(kind, seq, frame_id, stamp, time.time(), result, error)
        self.stats[kind] = self.stats.get(kind, 0) + 1
        if self._on_event is not None:
            try:
                self._on_event(ev)
            except Exception:  # a user's callback must not kill the stream
                log.exception("stream on_event callback raised")
        else:
            self._events.put_nowait(ev)

    def _encode(self, p: _Pending) -> bytes:
        long_edge = self.server_model.get("processing_resolution") if self._image_size == "model" else None
        img, _, _ = _in.encode_image(p.image, image_encoding=self._image_encoding, jpeg_quality=self._jpeg_quality,
                                     max_long_edge=long_edge or None)
        blobs = {"image": img}
        d = None if self.edge_fusion else p.depth  # edge fusion: the depth stays on the robot
        if isinstance(d, (str, bytes, bytearray, memoryview)) or hasattr(d, "__fspath__"):
            blobs["depth"], _, _ = _in.encode_depth(d)  # a file's bytes, untouched
        elif d is not None:
            metres = self._metres(d)
            if self._depth_encoding == "npy":
                blobs["depth"], _, _ = _in.encode_depth(metres, depth_units="m", depth_encoding="npy")
            else:  # integer units in the session's depth_scale
                units = codecs.depth_to_units(metres, float(self.config.get("depth_scale", 1000.0)))
                blobs["depth"], _, _ = _in.encode_depth(units, depth_scale=1.0, depth_encoding=self._depth_encoding)
        return wire.pack({"seq": p.seq, "frame_id": p.frame_id, "stamp": p.stamp}, blobs, magic=wire.FRAME_MAGIC)

    def _metres(self, d) -> np.ndarray:
        """A depth array given to :meth:`send` -> float metres (NaN / 0 invalid)."""
        if self._depth_scale is None:
            raise ValueError("depth arrays need depth_units ('m' / 'mm') or depth_scale on the stream")
        return np.asarray(d, dtype=np.float64) / self._depth_scale

    def _sensor_metres(self, d) -> Optional[np.ndarray]:
        """The depth of a frame, for edge fusion: arrays in the stream's units, or a file's / bytes' content."""
        if d is None:
            return None
        if isinstance(d, (str, bytes, bytearray, memoryview)) or hasattr(d, "__fspath__"):
            data, scale, _ = _in.encode_depth(d, depth_scale=self._depth_scale)
            if data.startswith(codecs.PNG_MAGIC):
                return codecs.decode_depth_png16(data, scale)
            if data.startswith(codecs.JXL_MAGICS):
                return codecs.decode_depth_jxl(data, scale)
            return codecs.decode_depth_npy(data, scale=scale)
        m = self._metres(d).astype(np.float32)
        m[~np.isfinite(m) | (m <= 0)] = np.nan
        return m

    def _fuse_here(self, p: _Pending, res: PredictResult) -> PredictResult:
        e = self._edge
        return fuse_locally(res, self._sensor_metres(p.depth), e["intrinsics"], outputs=e["outputs"],
                            fusion=e["fusion"])

    async def _run(self) -> None:
        import websockets
        from websockets.asyncio.client import connect

        attempt = 0
        while not self._closing:
            try:
                # no permessage-deflate: the frames are JPEG / PNG / zstd already
                async with connect(self.url, additional_headers=self._headers, max_size=64 << 20, compression=None,
                                   open_timeout=self.connect_timeout, ping_interval=10, ping_timeout=20) as ws:
                    try:
                        await ws.send(orjson.dumps(self.config).decode())
                    except websockets.exceptions.ConnectionClosed:
                        pass  # refused before the config arrived (a wrong API key, not ready): the reason comes next
                    hello = orjson.loads(await asyncio.wait_for(ws.recv(), self.connect_timeout))
                    if hello.get("type") != "ready":
                        err = hello.get("error") or {"code": "unexpected", "message": str(hello)}
                        if _is_transient(err):  # warming up, restarting, full: try again
                            raise _Transient(err)
                        raise StreamConfigError(err)
                    self._ws, self.session_id, self.server_config = ws, hello.get("session_id"), hello.get("config")
                    self.server_model = hello.get("model") or {}
                    self.connects += 1
                    attempt = 0
                    self._connected.set()
                    sender = asyncio.create_task(self._sender(ws))
                    try:
                        await self._receiver(ws)
                    finally:
                        sender.cancel()
                        await asyncio.gather(sender, return_exceptions=True)
            except StreamConfigError as exc:
                self._fatal = exc
                self._emit("error", error=exc.error)
                self._events.put_nowait(None)
                raise
            except (OSError, asyncio.TimeoutError, websockets.exceptions.WebSocketException, _Transient) as exc:
                if not self._closing:
                    log.info("stream connection to %s failed or dropped: %s", self.url, exc)
            finally:
                self._connected.clear()
                self._ws = None
                if self._encoding is not None:  # never sent: first in line for the next connection (or dropped)
                    self._outbox.appendleft(self._encoding)
                    self._encoding = None
                for p in list(self._inflight.values()):  # their replies died with the socket
                    self._emit("lost", p)
                self._inflight.clear()
            if self._closing or not self.reconnect:
                break
            delay = min(self.max_backoff, 0.05 * 2 ** attempt) * self._rng.uniform(0.5, 1.0)
            attempt += 1
            try:
                await asyncio.wait_for(self._wait_closing(), delay)
            except asyncio.TimeoutError:
                pass

    async def _wait_closing(self) -> None:
        while not self._closing:
            self._wake.clear()
            await self._wake.wait()

    def _window_full(self) -> bool:
        return self.max_in_flight is not None and len(self._inflight) >= self.max_in_flight

    async def _sender(self, ws) -> None:
        while True:
            # a frame goes out only when the window has room: until then the newest one waits in the outbox
            while not self._outbox or self._window_full():
                self._wake.clear()
                await self._wake.wait()
                if self._closing:
                    return
            p = self._encoding = self._outbox.popleft()
            try:
                msg = await asyncio.to_thread(self._encode, p)
            except asyncio.CancelledError:
                raise  # still self._encoding: the connection's teardown puts it back in the outbox
            except Exception as exc:
                self._encoding = None
                self._emit("error", p, error={"code": "client_encode_error", "message": str(exc)})
                continue
            self._encoding = None
            self._inflight[p.seq] = p  # if the send fails, the connection teardown reports it as lost
            await ws.send(msg)
            self.stats["sent"] += 1

    async def _receiver(self, ws) -> None:
        async for msg in ws:
            if isinstance(msg, (bytes, bytearray, memoryview)):
                header, blobs = wire.decode_result(bytes(msg), "binary")
                res = await asyncio.to_thread(PredictResult.from_document, header, blobs, fmt="binary",
                                              nbytes=len(msg))
                tags = _tags(header)
                p = self._inflight.pop(tags["seq"], None)
                self._wake.set()  # room in the window
                if p is not None:
                    if self.edge_fusion:
                        try:
                            res = await asyncio.to_thread(self._fuse_here, p, res)
                        except Exception as exc:
                            self._emit("error", p, error={"code": "client_fusion_error", "message": str(exc)})
                            continue
                    self._emit("result", p, result=res)
                else:
                    self._emit("result", **tags, result=res)
                continue
            doc = orjson.loads(msg)
            kind = doc.get("type")
            if kind == "pong":
                fut = getattr(self, "_pong", None)
                if fut is not None and not fut.done():
                    fut.set_result(doc.get("t"))
            elif kind in _STATUS_KINDS:
                tags = _tags(doc)
                p = self._inflight.pop(tags["seq"], None)
                self._wake.set()  # room in the window
                if p is not None:
                    self._emit(kind, p, error=doc.get("error"))
                else:
                    self._emit(kind, **tags, error=doc.get("error"))
            else:
                log.debug("ignoring stream message %r", doc)


class Stream:
    """Thread-based wrapper of :class:`AsyncStream` for synchronous robot code.

    ``send()`` is thread-safe and returns at once; events go to ``on_event`` (called on the stream's
    thread) or to :meth:`events` / :meth:`get`."""

    def __init__(self, base_url: str, **kw):
        self._user_cb = kw.pop("on_event", None)
        self._q: "queue.Queue[Optional[StreamEvent]]" = queue.Queue()
        kw["on_event"] = self._user_cb or self._q.put
        self._kw, self._base_url = kw, base_url
        self._loop: Optional[asyncio.AbstractEventLoop] = None
        self._thread: Optional[threading.Thread] = None
        self._astream: Optional[AsyncStream] = None

    def __enter__(self) -> "Stream":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        started = threading.Event()
        self._loop = asyncio.new_event_loop()

        def run():
            asyncio.set_event_loop(self._loop)
            self._astream = AsyncStream(self._base_url, **self._kw)
            started.set()
            self._loop.run_forever()

        self._thread = threading.Thread(target=run, name="silica-stream", daemon=True)
        self._thread.start()
        started.wait()
        fut = asyncio.run_coroutine_threadsafe(self._astream.start(), self._loop)
        try:
            fut.result(self._astream.connect_timeout + 5)
        except BaseException:
            asyncio.run_coroutine_threadsafe(self._astream.close(), self._loop).result(10)
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5)
            self._loop = None
            raise

    @property
    def stream(self) -> AsyncStream:
        return self._astream

    @property
    def stats(self) -> dict:
        return dict(self._astream.stats)

    @property
    def session_id(self) -> Optional[str]:
        return self._astream.session_id

    def send(self, image, depth=None, *, frame_id=None, seq=None, stamp=None) -> None:
        """Hand a frame to the stream's thread; never blocks (``stamp`` defaults to now)."""
        stamp = time.time() if stamp is None else stamp
        self._loop.call_soon_threadsafe(self._send_safely, image, depth, frame_id, seq, stamp)

    def _send_safely(self, image, depth, frame_id, seq, stamp):
        try:
            self._astream.send(image, depth, frame_id=frame_id, seq=seq, stamp=stamp)
        except Exception as exc:
            log.warning("stream send failed: %s", exc)

    def get(self, timeout: Optional[float] = None) -> Optional[StreamEvent]:
        """The next event (None after ``timeout`` seconds or once closed); only without ``on_event``."""
        try:
            return self._q.get(timeout=timeout)
        except queue.Empty:
            return None

    def events(self, timeout: Optional[float] = None):
        """Iterate events until none arrives for ``timeout`` seconds or the stream is closed."""
        while (ev := self.get(timeout)) is not None:
            yield ev

    def close(self, drain: float = 0.0) -> None:
        if self._loop is None:
            return
        fut = asyncio.run_coroutine_threadsafe(self._astream.close(drain), self._loop)
        try:
            fut.result(drain + 10)
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5)
            self._loop = None
            if self._user_cb is None:
                self._q.put(None)
