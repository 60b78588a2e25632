"""Robot streaming over ``WS /v1/stream``.

``send()`` never blocks the robot's loop: it stamps the frame and hands it to a one-slot outbox; a
background task encodes it (in a worker thread) and writes it to the socket. If the link is slower
than the robot, an unsent frame is replaced by the newer one and reported as ``dropped`` (latest
frame wins, on the client too). Replies arrive as :class:`~silica_client.results.StreamEvent` s through an
async iterator or an ``on_event`` callback: ``result``, ``superseded``, ``expired``, ``error``,
``dropped`` and ``lost`` (sent, but the connection went down before the reply). The connection is
re-opened automatically with jittered exponential backoff and the session config is sent again.

By default (``uplink="auto"``) each frame travels in the leanest representation the link needs, chosen from what
the stream measures of its own sends and of the answers (:mod:`silica_client.uplink`): full frames, the depth as
lossless JPEG XL, the image at the model's size, edge fusion (a second session). Every event says its ``mode``;
``stats["modes"]`` counts the results of each, :attr:`AsyncStream.uplink` says what the stream measured.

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
import math
import queue
import random
import threading
import time
from collections import deque
from typing import Any, Callable, Optional

import numpy as np
import orjson
from PIL import Image

from silica_protocol import wire
from silica_protocol.errors import InputError
from silica_protocol.maths.geometry import Intrinsics
from silica_protocol.maths.units import units_to_metres
from silica_protocol.wire import codecs
from silica_protocol.wire.options import StreamConfig, describe
from silica_protocol.wire.outputs import ModelOutputs
from silica_protocol.wire.sizes import long_edge_to_send

from . import inputs as _in
from . import uplink as _up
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
#: auto uplink: edge fusion's session not tried again for this long after it failed
EDGE_RETRY_S = 30.0
#: auto uplink: every part of every rung is encoded (and its size kept) with one frame this often
MEASURE_EVERY_S = 6.0
#: auto uplink, edge fusion's probe of the link: a ping of about a lean depth's bytes (at most this many, and at
#: most this long at the measured uplink rate), its id
PROBE_BYTES, PROBE_MAX_S, PROBE_ID = 160_000, 0.3, "uplink-probe"
#: auto uplink: how often the kernel's acknowledgement count is read while bytes are unacknowledged
TICK_S = 0.005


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
    __slots__ = ("seq", "frame_id", "stamp", "image", "depth", "mode", "conn", "probe", "measure", "size",
                 "parts", "nbytes", "written", "acked", "end_offset", "epoch")

    def __init__(self, seq, frame_id, stamp, image, depth):
        self.seq, self.frame_id, self.stamp, self.image, self.depth = seq, frame_id, stamp, image, depth
        self.mode: Optional[str] = None    # the uplink rung it travels in
        self.conn: Optional[_Conn] = None  # the session it was sent on
        self.probe = self.measure = False  # edge fusion's link probe; every part's size measured with it
        self.size: Optional[tuple[int, int]] = None  # the image's own (H, W), when it went downsized
        self.parts: dict = {}              # bytes of each part sent (and measured)
        self.nbytes = 0
        self.written: Optional[float] = None  # monotonic s: handed to the socket
        self.acked: Optional[float] = None    # ... and acknowledged by the service's TCP (TcpMeter)
        self.end_offset: Optional[int] = None  # its last byte's offset in the socket's byte stream
        self.epoch = 0                         # the stream's rung changes when it was sent


class _Conn:
    """One WebSocket session of the stream: the main one, and (``uplink="auto"``) edge fusion's."""

    def __init__(self, name: str, config: dict):
        self.name, self.config = name, config
        self.ws = None
        self.session_id: Optional[str] = None
        self.server_config: Optional[dict] = None
        self.server_model: dict = {}
        self.connects = 0
        self.connected = asyncio.Event()
        self.task: Optional[asyncio.Task] = None
        self.meter: Optional[_up.TcpMeter] = None
        self.busy: Optional[_up.BusyPeriods] = None
        self.thr: Optional[_up.Throughput] = None  # what this session's socket measured of the uplink
        self.kick = asyncio.Event()  # bytes written: the meter watches their acknowledgement


class AsyncStream:
    """One streaming session (reconnecting). Create with ``AsyncSilicaClient.stream(...)``.

    Args:
        **options: the session config by its fields' names (docs/api.md; checked here as the service checks
            them, a bad value is ValueError naming its code; ``intrinsics`` in any four-number form):
{options}
        depth_units / depth_scale: units of depth arrays passed to :meth:`send` (PNG bytes: scale).
        uplink: ``"auto"`` (default): each frame travels in the leanest representation the link needs, chosen
            from the stream's own measurements (:mod:`silica_client.uplink`): full frames, then the depth as
            lossless JPEG XL, then the image at the model's size, then edge fusion; never anything lossy to
            the depth. ``"fixed"``: as the settings below say (the default when ``image_size`` or
            ``edge_fusion`` is given).
        depth_encoding: how depth arrays travel: ``"png16"`` (default), ``"u16.zst"`` (the cheapest to
            encode), ``"jxl16"`` (lossless JPEG XL, the fewest bytes; needs ``imagecodecs``) or ``"npy"``
            (float32 metres); with ``uplink="auto"`` this is the full frames' encoding.
        image_encoding: how arrays are sent: ``"jpeg"`` (default, what robots stream) or ``"png"``;
            ``jpeg_quality`` its quality (the uplink never changes either).
        image_size: ``"model"``: send the image downsized to the model's processing size (the service
            says it in the ready message), beside a depth no smaller than the service accepts (an eighth of
            it per side); outputs stay at the depth's size. None (default): as given.
        max_in_flight: at most this many frames sent but unanswered (default 2; with ``uplink="auto"``, not
            counting frames of an earlier rung still in their socket); a newer frame waits in the one-slot outbox
            (and replaces an older one there), so frames do not age in socket buffers. None: no bound (each frame
            is written as soon as the socket takes it).
        edge_fusion: the service returns the model's maps at its processing size only, and alignment,
            fusion and the point cloud run here, on the depth you pass to :meth:`send` (which then never
            crosses the link; the image goes downsized); see :mod:`silica_client.edge`.
        on_event: called with every :class:`StreamEvent` (then the async iterator gets nothing).
        reconnect: re-open the socket when it drops; ``max_backoff`` caps the wait between tries.
    """

    def __init__(self, base_url: str, *, depth_units: Optional[str] = None, depth_scale: Optional[float] = None,
                 uplink: Optional[str] = None, depth_encoding: str = "png16", image_encoding: str = "jpeg",
                 jpeg_quality: int = 90, image_size: Optional[str] = None, max_in_flight: Optional[int] = 2,
                 edge_fusion: bool = False, on_event: Optional[Callable[[StreamEvent], Any]] = None,
                 api_key: Optional[str] = None, reconnect: bool = True, max_backoff: float = 2.0,
                 connect_timeout: float = 10.0, extra_config: Optional[dict] = None, **options):
        _in.check_options(options, OPTIONS, "stream()")
        if options.get("intrinsics") is not None:
            options["intrinsics"] = _in.intrinsics_list(options["intrinsics"])
        if depth_encoding not in _in.DEPTH_ENCODINGS:
            raise ValueError(f"depth_encoding must be one of {', '.join(_in.DEPTH_ENCODINGS)}, not {depth_encoding!r}")
        if image_size not in (None, "model"):
            raise ValueError(f"image_size must be None or 'model', not {image_size!r}")
        if max_in_flight is not None and int(max_in_flight) < 1:
            raise ValueError("max_in_flight must be at least 1 (or None for no bound)")
        if uplink not in (None, "auto", "fixed"):
            raise ValueError(f"uplink must be 'auto' or 'fixed', not {uplink!r}")
        if uplink == "auto" and (edge_fusion or image_size is not None):
            raise ValueError("uplink='auto' chooses the image size and edge fusion itself: give image_size / "
                             "edge_fusion with uplink='fixed' (or leave uplink out)")
        self.uplink_setting = uplink or ("fixed" if edge_fusion or image_size is not None else "auto")
        self.auto = self.uplink_setting == "auto"
        self.url = ws_url(base_url)
        self.max_in_flight = None if max_in_flight is None else int(max_in_flight)
        self.edge_fusion = bool(edge_fusion)
        self._image_size = "model" if edge_fusion else image_size
        self._edge = None
        if edge_fusion or self.auto:  # kept here, on the robot (the service sees the downsized image only)
            local = {k: (options.pop if edge_fusion else options.get)(k, None) for k in EDGE_LOCAL}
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
            edge_config = StreamConfig.parse({k: v for k, v in config.items() if k not in EDGE_LOCAL}).to_message() \
                if self.auto else None
        except InputError as exc:
            raise ValueError(f"{exc} [{exc.code}]") from exc
        self.config.update(extra_config or {})
        self._depth_units, self._depth_encoding = depth_units, depth_encoding
        self._image_encoding, self._jpeg_quality = image_encoding, jpeg_quality
        self._on_event = on_event
        self._headers = {"Authorization": f"Bearer {api_key}", "X-API-Key": api_key} if api_key else {}
        self.reconnect, self.max_backoff, self.connect_timeout = reconnect, max_backoff, connect_timeout

        self._main = _Conn("main", self.config)
        self._edge_conn: Optional[_Conn] = None
        if edge_config is not None:
            edge_config.update(extra_config or {})
            self._edge_conn = _Conn("edge", edge_config)
        # auto: edge fusion is a rung unless the session asks for the maps at the model's size itself
        self._edge_ok = self.auto and self.config.get("resolution") != "model"
        self._edge_retry_at = -math.inf  # its /v1/info or session failed: not tried again before this
        self._edge_info: dict = {}
        self.estimator = _up.Estimator()
        self.policy = _up.Policy(self.estimator)
        self._last_measure = -math.inf
        self._epoch = 0  # the uplink's rung changes counted (the window counts the frames of the current one)
        self.stats: dict[str, Any] = {k: 0 for k in ("sent", "result", "superseded", "expired", "error", "dropped",
                                                     "lost")}
        self.stats.update(modes=dict.fromkeys(_up.MODES, 0), switches=0, probes=0)
        self._seq = itertools.count()
        self._outbox: deque[_Pending] = deque()
        self._inflight: dict[int, _Pending] = {}
        self._encoding: Optional[_Pending] = None  # taken from the outbox, not sent yet
        self._events: asyncio.Queue = asyncio.Queue()
        self._wake = asyncio.Event()
        self._closing = False
        self._task: Optional[asyncio.Task] = None
        self._loop: Optional[asyncio.AbstractEventLoop] = None
        self._fatal: Optional[BaseException] = None
        self._rng = random.Random()

    if __doc__:  # (python -OO drops docstrings)
        __doc__ = __doc__.format(options=describe(StreamConfig, OPTIONS, indent=12))

    # ------------------------------------------------------------------ the main session's facts

    session_id = property(lambda self: self._main.session_id)
    server_config = property(lambda self: self._main.server_config, doc="the config as the service took it")
    server_model = property(lambda self: self._main.server_model,
                            doc="the ready message's model facts (processing_resolution, map_resize, ...)")
    connects = property(lambda self: self._main.connects)
    _ws = property(lambda self: self._main.ws)
    _connected = property(lambda self: self._main.connected)

    @property
    def uplink(self) -> dict:
        """The adaptive uplink's state: ``setting`` (auto / fixed), ``mode`` (the rung it aims at), and what
        the stream has measured (:meth:`silica_client._up.Estimator.snapshot`: throughput each way in
        Mbit/s, the service's time per frame, each rung's cost in ms)."""
        return {"setting": self.uplink_setting, "mode": self.policy.mode if self.auto else self._fixed_mode(),
                **self.estimator.snapshot(), "edge_session": self._edge_conn is not None and
                self._edge_conn.connected.is_set()}

    @property
    def uplink_switches(self) -> list[dict]:
        """Every change of rung: wall time ``t``, ``from``, ``to``, ``why`` (leave / climb / unavailable) and
        the estimates it was made on."""
        return list(self.policy.switches)

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> "AsyncStream":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def _info(self) -> dict:
        import httpx

        base = self.url[:-len("/v1/stream")].replace("wss://", "https://", 1).replace("ws://", "http://", 1)
        async with httpx.AsyncClient(timeout=self.connect_timeout, headers=self._headers) as http:
            r = await http.get(base + "/v1/info")
        if r.status_code != 200:
            raise SilicaClientError(f"edge fusion needs {base}/v1/info: {r.status_code} {r.text[:200]}")
        return r.json()

    async def _edge_config(self, config: dict) -> None:
        """The edge-fusion session asks for the maps the model has, at its processing size."""
        self._edge_info = await self._info()
        available = self._edge_info.get("outputs") or {}
        maps = [o for o in ("glass_prob", "depth_map") if o in available]
        config.update(outputs=maps, formats={o: edge_formats()[o] for o in maps}, resolution="model")

    async def start(self, wait: bool = True) -> None:
        """Open the session; with ``wait`` return once the server said ``ready`` (raises if refused)."""
        self._loop = asyncio.get_running_loop()
        if self.edge_fusion:
            await self._edge_config(self.config)
        self._task = self._main.task = asyncio.create_task(self._run(self._main), name="silica-stream")
        if wait:
            waiter = asyncio.create_task(self._main.connected.wait())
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
        for conn in (self._main, self._edge_conn):
            if conn is not None and conn.ws is not None:
                await conn.ws.close()
        for conn in (self._main, self._edge_conn):
            if conn is not None and conn.task is not None:
                if conn.ws is None:  # still opening (or between reconnects): nothing to drain
                    conn.task.cancel()
                    await asyncio.wait([conn.task], timeout=5.0)
                    continue
                try:
                    await asyncio.wait_for(conn.task, 5.0)
                except (asyncio.TimeoutError, Exception):
                    conn.task.cancel()
        for p in list(self._outbox):
            self._emit("dropped", p)
        self._outbox.clear()
        for p in list(self._inflight.values()):
            self._emit("lost", p)
        self._inflight.clear()
        self._events.put_nowait(None)

    @property
    def connected(self) -> bool:
        return self._main.connected.is_set()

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

    # ------------------------------------------------------------------ events

    def _emit(self, kind: str, p: Optional[_Pending] = None, *, seq=None, frame_id=None, stamp=None,
              result: Optional[PredictResult] = None, error: Optional[dict] = None) -> None:
        mode = None
        if p is not None:
            seq, frame_id, stamp = p.seq, p.frame_id, p.stamp
            mode = p.mode if kind != "dropped" else None
        ev = StreamEvent(kind, seq, frame_id, stamp, time.time(), result, error, mode)
        self.stats[kind] = self.stats.get(kind, 0) + 1
        if kind == "result" and mode is not None:
            self.stats["modes"][mode] = self.stats["modes"].get(mode, 0) + 1
        if self._on_event is not None:
            try:
                self._on_event(ev)
            except Exception:  # a user's callback must not kill the stream
                log.exception("stream on_event callback raised")
        else:
            self._events.put_nowait(ev)

    # ------------------------------------------------------------------ which rung, which session

    def _fixed_mode(self) -> str:
        if self.edge_fusion:
            return "edge_fusion"
        if self._image_size == "model":
            return "model_image"
        return "lean_depth" if self._depth_encoding == "jxl16" else "full"

    def _lean_possible(self) -> bool:
        """Whether depth arrays have a lossless encoding leaner than the configured one."""
        if self._depth_encoding == "npy":
            return True  # JPEG XL / zstd of exact units, else zstd of the float32 metres
        return self._depth_encoding != "jxl16" and codecs.imagecodecs is not None

    def _possible(self) -> list[str]:
        """The rungs this stream can use now, for frames like the last one."""
        rungs = ["full"]
        has_res = bool(self.server_model.get("processing_resolution"))
        if self._last_depth is not None:
            if self._last_depth == "array" and self._lean_possible():
                rungs.append("lean_depth")
            if has_res:
                rungs.append("model_image")
        if has_res and self._edge_ok and time.monotonic() >= self._edge_retry_at:
            rungs.append("edge_fusion")
        return rungs

    _last_depth: Optional[str] = None  # "array", "bytes" or None: what the last frame's depth was

    def _route(self, p: _Pending) -> tuple[str, _Conn, bool]:
        """The rung and session for frame ``p`` (auto: the policy's rung where this frame can take it), and
        whether it is edge fusion's probe of the link (:mod:`silica_client.uplink`)."""
        if not self.auto:
            return self._fixed_mode(), self._main, False
        self._last_depth = None if p.depth is None else "bytes" if _is_file(p.depth) else "array"
        before = len(self.policy.switches)
        possible = self._possible()
        target = self.policy.decide(possible)
        switched = len(self.policy.switches) - before
        self.stats["switches"] += switched
        self._epoch += switched
        usable = set(possible)
        edge = self._edge_conn
        if not edge.connected.is_set() and "edge_fusion" in usable:
            if target == "edge_fusion" or self.policy.prepare_edge(possible):
                self._open_edge()
            usable.discard("edge_fusion")
        order = _up.MODES
        i = order.index(target)
        for m in order[i:] + tuple(reversed(order[:i])):  # the target, else the nearest leaner, else richer
            if m in usable:
                if m == "edge_fusion":
                    return m, edge, self.policy.want_probe()
                return m, self._main, False
        return "full", self._main, False

    def _open_edge(self) -> None:
        edge = self._edge_conn
        if edge.task is None or edge.task.done():
            edge.task = asyncio.create_task(self._run_edge(), name="silica-stream-edge")

    async def _run_edge(self) -> None:
        edge = self._edge_conn
        try:
            if not self._edge_info:
                await self._edge_config(edge.config)
            await self._run(edge)
        except Exception as exc:  # no edge fusion from this service for now: the other rungs go on
            if not self._closing:
                log.warning("auto uplink: no edge fusion session (%s); tried again in %g s", exc, EDGE_RETRY_S)
            self._edge_retry_at = time.monotonic() + EDGE_RETRY_S
        else:  # refused or gone without reconnecting (reconnect=False): not reopened with every frame either
            if not self._closing:
                self._edge_retry_at = time.monotonic() + EDGE_RETRY_S

    # ------------------------------------------------------------------ encoding

    def _encode(self, p: _Pending) -> bytes:
        if self.auto:
            return self._encode_auto(p)
        long_edge = self.server_model.get("processing_resolution") if self._image_size == "model" else None
        d = None if self.edge_fusion else p.depth  # edge fusion: the depth stays on the robot
        image = p.image
        if long_edge and d is not None:  # beside its depth: no more than the service's MAX_DOWNSIZE smaller
            image = _in.load_pixels(image)
            long_edge = long_edge_to_send(_hw(image), long_edge)
        img, _, _ = _in.encode_image(image, image_encoding=self._image_encoding, jpeg_quality=self._jpeg_quality,
                                     max_long_edge=long_edge or None)
        blobs = {"image": img}
        if _is_file(d):
            blobs["depth"], _, _ = _in.encode_depth(d)  # a file's bytes, untouched
        elif d is not None:
            blobs["depth"] = self._depth_blob(d, self._depth_encoding)
        p.parts = {"image_small" if long_edge else "image": len(img), "depth": len(blobs.get("depth", b""))}
        return wire.pack({"seq": p.seq, "frame_id": p.frame_id, "stamp": p.stamp}, blobs, magic=wire.FRAME_MAGIC)

    def _depth_blob(self, d, encoding: str) -> bytes:
        """A depth array, encoded as the stream's ``depth_encoding`` says."""
        metres = self._metres(d)
        if encoding == "npy":
            return _in.encode_depth(metres, depth_units="m", depth_encoding="npy")[0]
        units = codecs.depth_to_units(metres, float(self.config.get("depth_scale", 1000.0)))  # the session's scale
        return _in.encode_depth(units, depth_scale=1.0, depth_encoding=encoding)[0]

    def _lean_blob(self, d) -> bytes:
        """A depth array in fewer bytes than ``depth_encoding`` gives, and exactly the same values at the
        service: JPEG XL (else zstd) of the same integer units; for float metres, of units when they hold
        the metres exactly, else zstd of the float32 metres."""
        scale = float(self.config.get("depth_scale", 1000.0))
        metres = self._metres(d)
        units = codecs.depth_to_units(metres, scale)
        if self._depth_encoding == "npy":  # float32 metres, NaN invalid, as the npy path sends them
            m32 = metres.astype(np.float32)
            m32[~np.isfinite(m32) | (m32 <= 0)] = np.nan
            back = units_to_metres(units, scale)
            if not np.array_equal(back, m32, equal_nan=True):
                return codecs.encode_npy(m32, dtype="float32", compress=True, level=1)
        enc = "jxl16" if codecs.imagecodecs is not None else "u16.zst"
        return _in.encode_depth(units, depth_scale=1.0, depth_encoding=enc)[0]

    def _encode_auto(self, p: _Pending) -> bytes:
        mode, res = p.mode, self.server_model.get("processing_resolution")
        image = pixels = p.image  # a file's bytes go as they are in full frames; its pixels for the small image
        small = mode in ("model_image", "edge_fusion")
        if res and (small or p.measure):  # the image's own size (edge fusion enlarges the maps to it)
            pixels = _in.load_pixels(image)
            p.size = _hw(pixels)
        d = p.depth
        # the small image, beside a depth: no more than the service's MAX_DOWNSIZE smaller than it
        res_small = long_edge_to_send(p.size, res) if res and p.size and d is not None else res

        def img(long_edge):
            return _in.encode_image(image if long_edge is None else pixels, image_encoding=self._image_encoding,
                                    jpeg_quality=self._jpeg_quality, max_long_edge=long_edge)[0]

        blobs = {"image": img(res_small if small else None)}
        parts = {("image_small" if small else "image"): len(blobs["image"])}
        if d is not None and mode != "edge_fusion":
            if _is_file(d):
                blobs["depth"] = _in.encode_depth(d)[0]  # a file's bytes, untouched, in every rung
                parts["depth"] = parts["depth_lean"] = len(blobs["depth"])
            elif mode == "full":
                blobs["depth"] = self._depth_blob(d, self._depth_encoding)
                parts["depth"] = len(blobs["depth"])
            else:
                blobs["depth"] = self._lean_blob(d)
                parts["depth_lean"] = len(blobs["depth"])
        if p.measure:  # the parts this frame does not send, for the other rungs' sizes
            if "image" not in parts:
                parts["image"] = len(img(None))
            if "image_small" not in parts and res:
                parts["image_small"] = len(img(res_small))
            if d is not None and not _is_file(d):
                if "depth" not in parts:
                    parts["depth"] = len(self._depth_blob(d, self._depth_encoding))
                if "depth_lean" not in parts and self._lean_possible():
                    parts["depth_lean"] = len(self._lean_blob(d))
            if p.size is not None and res:
                h, w = p.size
                k = res / max(h, w)
                self.estimator.pixels = (h * w, int(h * k) * int(w * k))
        if d is None:
            parts.setdefault("depth", 0)
            parts.setdefault("depth_lean", 0)
        p.parts = parts
        return wire.pack({"seq": p.seq, "frame_id": p.frame_id, "stamp": p.stamp}, blobs, magic=wire.FRAME_MAGIC)

    def _probe_message(self) -> str:
        """Edge fusion's probe of the link: a ping padded to about a lean depth's bytes (the service answers a
        ping with a small pong and ignores its other fields), at most ``PROBE_MAX_S`` of the measured uplink,
        so that the socket's acknowledgements measure the link without delaying the frame it follows."""
        lean = self.estimator.parts.depth_lean.value or PROBE_BYTES
        rate = self.estimator.rate_up()
        n = int(max(_up.MIN_BYTES * 2, min(lean, PROBE_BYTES, rate * PROBE_MAX_S if rate else PROBE_BYTES)))
        return orjson.dumps({"type": "ping", "id": PROBE_ID, "pad": "0" * n}).decode()

    def _metres(self, d) -> np.ndarray:
        """A depth array given to :meth:`send` -> float metres (NaN / 0 invalid)."""
        if self._depth_scale is None:
            raise ValueError("depth arrays need depth_units ('m' / 'mm') or depth_scale on the stream")
        return np.asarray(d, dtype=np.float64) / self._depth_scale

    def _sensor_metres(self, d) -> Optional[np.ndarray]:
        """The depth of a frame, for edge fusion: arrays in the stream's units, or a file's / bytes' content."""
        if d is None:
            return None
        if _is_file(d):
            data, scale, _ = _in.encode_depth(d, depth_scale=self._depth_scale)
            if data.startswith(codecs.PNG_MAGIC):
                return codecs.decode_depth_png16(data, scale)
            if data.startswith(codecs.JXL_MAGICS):
                return codecs.decode_depth_jxl(data, scale)
            return codecs.decode_depth_npy(data, scale=scale)
        m = self._metres(d).astype(np.float32)
        m[~np.isfinite(m) | (m <= 0)] = np.nan
        return m

    def _edge_outputs(self, has_depth: bool) -> Optional[tuple]:
        """What an auto stream's edge-fused frame keeps: the outputs asked for, else those the service
        would have given the frame (its rules, with the model's facts)."""
        e = self._edge
        if e["outputs"] is not None or not self.auto:
            return e["outputs"]
        available = tuple((self._edge_info.get("outputs") or {}).keys()) or None
        kind = (self._edge_conn.server_model or self.server_model).get("depth_kind") or "disparity"
        try:
            model = ModelOutputs.of(has_mask=available is None or "mask" in available, depth_kind=kind)
            return StreamConfig.parse(self.config).outputs_for(has_depth, model)
        except (InputError, ValueError):
            return None

    def _fuse_here(self, p: _Pending, res: PredictResult) -> PredictResult:
        e = self._edge
        return fuse_locally(res, self._sensor_metres(p.depth), e["intrinsics"],
                            outputs=self._edge_outputs(p.depth is not None), fusion=e["fusion"], size=p.size)

    # ------------------------------------------------------------------ the sessions

    async def _run(self, conn: _Conn) -> None:
        import websockets
        from websockets.asyncio.client import connect

        main = conn is self._main
        attempt = 0
        while not self._closing:
            try:
                # no permessage-deflate: the frames are JPEG / PNG / zstd already
                async with connect(self.url, additional_headers=self._headers, max_size=64 << 20, compression=None,
                                   open_timeout=self.connect_timeout, ping_interval=10, ping_timeout=20) as ws:
                    try:
                        await ws.send(orjson.dumps(conn.config).decode())
                    except websockets.exceptions.ConnectionClosed:
                        pass  # refused before the config arrived (a wrong API key, not ready): the reason comes next
                    hello = orjson.loads(await asyncio.wait_for(ws.recv(), self.connect_timeout))
                    if hello.get("type") != "ready":
                        err = hello.get("error") or {"code": "unexpected", "message": str(hello)}
                        if _is_transient(err):  # warming up, restarting, full: try again
                            raise _Transient(err)
                        raise StreamConfigError(err)
                    conn.ws, conn.session_id, conn.server_config = ws, hello.get("session_id"), hello.get("config")
                    conn.server_model = hello.get("model") or {}
                    conn.connects += 1
                    attempt = 0
                    helpers = []
                    if self.auto:
                        conn.meter = _up.TcpMeter.of(ws)
                        if conn.meter is not None:
                            self.estimator.kernel = True
                            if conn.thr is None:
                                conn.thr = self.estimator.up if main else self.estimator.link()
                            conn.busy = _up.BusyPeriods(conn.thr)
                            helpers.append(asyncio.create_task(self._watch(conn)))
                    conn.connected.set()
                    self._wake.set()
                    if main:
                        helpers.append(asyncio.create_task(self._sender()))
                    try:
                        await self._receiver(ws)
                    finally:
                        for h in helpers:
                            h.cancel()
                        await asyncio.gather(*helpers, return_exceptions=True)
            except StreamConfigError as exc:
                if not main:
                    raise
                self._fatal = exc
                self._emit("error", error=exc.error)
                self._events.put_nowait(None)
                raise
            except (OSError, asyncio.TimeoutError, websockets.exceptions.WebSocketException, _Transient) as exc:
                if not self._closing:
                    log.info("stream connection to %s failed or dropped: %s", self.url, exc)
            finally:
                conn.connected.clear()
                conn.ws = conn.meter = conn.busy = None
                if main and self._encoding is not None:  # never sent: first in line for the next connection
                    self._outbox.appendleft(self._encoding)
                    self._encoding = None
                for p in [p for p in self._inflight.values() if p.conn is conn]:  # their replies died with it
                    self._inflight.pop(p.seq, None)
                    self._emit("lost", p)
                self._wake.set()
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
        """``max_in_flight`` frames sent and unanswered, not counting those of an earlier rung still in their
        socket (the service has not got them whole): frames still on their way in a rung the link no longer
        carries must not hold the new one's; once at the service they count again."""
        if self.max_in_flight is None:
            return False
        n = sum(1 for p in self._inflight.values()
                if p.epoch == self._epoch or p.acked is not None or p.conn.meter is None)
        return n >= self.max_in_flight

    def _next(self) -> Optional[tuple[str, _Conn, bool]]:
        """The rung and session of the frame first in the outbox (and whether it probes the link), when that
        session can take it now."""
        if not self._outbox:
            return None
        mode, conn, probe = self._route(self._outbox[0])
        return None if conn.ws is None or self._window_full() else (mode, conn, probe)

    async def _sender(self) -> None:
        import websockets

        while True:
            # a frame goes out only when its session's window has room: until then the newest one waits
            while (route := self._next()) is None:
                self._wake.clear()
                await self._wake.wait()
                if self._closing:
                    return
            mode, conn, probe = route
            p = self._encoding = self._outbox.popleft()
            p.mode, p.conn, p.probe, p.epoch = mode, conn, probe, self._epoch
            now = time.monotonic()
            if self.auto:
                p.measure = now - self._last_measure >= MEASURE_EVERY_S
                if p.measure:
                    self._last_measure = now
            try:
                msg = await asyncio.to_thread(self._encode, p)
            except asyncio.CancelledError:
                raise  # still self._encoding: the connection's teardown puts it back in the outbox
            except Exception as exc:
                self._encoding = None
                self._emit("error", p, error={"code": "client_encode_error", "message": str(exc)})
                continue
            self._encoding = None
            self.estimator.on_parts(p.parts)
            if conn.ws is None:  # its session went down while the frame was encoded: the next one takes it
                self._outbox.appendleft(p)
                continue
            self._inflight[p.seq] = p  # if the send fails, the connection teardown reports it as lost
            p.nbytes = len(msg)
            if conn.meter is not None:
                try:
                    acked, delivered, pending, _ = conn.meter.read()
                    p.end_offset = acked + pending + len(msg)
                    conn.busy.start(time.monotonic(), delivered)
                except OSError:
                    pass
            p.written = time.monotonic()
            conn.kick.set()  # the meter watches while the send waits for the socket (on a slow link, long)
            try:
                await conn.ws.send(msg)
                if p.probe:  # behind the frame: it goes on to the service at once, the padding after it
                    await conn.ws.send(self._probe_message())
                    self.policy.probed()
                    self.stats["probes"] += 1
            except websockets.exceptions.ConnectionClosed:
                if conn is self._main:
                    raise
                if self._inflight.pop(p.seq, None) is not None:  # edge fusion's session went down with it
                    self._emit("lost", p)
                continue
            self.stats["sent"] += 1

    async def _watch(self, conn: _Conn) -> None:
        """While bytes written on ``conn`` are unacknowledged: the kernel's count every few ms, for the
        throughput (busy periods) and each frame's acknowledgement time."""
        meter, busy = conn.meter, conn.busy
        while True:
            await conn.kick.wait()
            while True:
                now = time.monotonic()
                try:
                    acked, delivered, pending, min_rtt = meter.read()
                except OSError:
                    return
                for p in self._inflight.values():
                    if p.conn is conn and p.acked is None and p.end_offset is not None and acked >= p.end_offset:
                        p.acked = now
                busy.sample(now, delivered, pending, min_rtt)
                if not busy.busy:
                    conn.kick.clear()
                    break
                await asyncio.sleep(TICK_S)

    def _answered(self, p: _Pending, res: Optional[PredictResult], nbytes: int, received: float,
                  fusion_s: Optional[float] = None) -> None:
        if not self.auto or p.written is None or p.mode is None:
            return
        t = res.timings if res is not None else None
        total = t.total if t is not None else math.nan
        work = total - t.queue if t is not None and math.isfinite(t.queue) else total  # its own, not its wait
        self.estimator.on_answer(p.mode, up_bytes=p.nbytes, down_bytes=nbytes, written=p.written, acked=p.acked,
                                 received=received, service_s=work / 1000.0 if math.isfinite(work) else None,
                                 link_s=total / 1000.0 if math.isfinite(total) else None, fusion_s=fusion_s)

    async def _receiver(self, ws) -> None:
        async for msg in ws:
            received = time.monotonic()
            if isinstance(msg, (bytes, bytearray, memoryview)):
                header, blobs = wire.decode_result(bytes(msg), "binary")
                res = await asyncio.to_thread(PredictResult.from_document, header, blobs, fmt="binary",
                                              nbytes=len(msg))
                tags = _tags(header)
                p = self._inflight.pop(tags["seq"], None)
                self._wake.set()  # room in the window
                if p is not None:
                    fusion_s = None
                    if p.mode == "edge_fusion":
                        t0 = time.perf_counter()
                        try:
                            res = await asyncio.to_thread(self._fuse_here, p, res)
                        except Exception as exc:
                            self._emit("error", p, error={"code": "client_fusion_error", "message": str(exc)})
                            continue
                        fusion_s = time.perf_counter() - t0
                    self._answered(p, res, len(msg), received, fusion_s)
                    self._emit("result", p, result=res)
                else:
                    self._emit("result", **tags, result=res)
                continue
            doc = orjson.loads(msg)
            kind = doc.get("type")
            if kind == "pong" and doc.get("id") == PROBE_ID:
                continue  # the answer to edge fusion's probe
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


def _is_file(x) -> bool:
    """A path or bytes (sent as they are), not an array."""
    return isinstance(x, (str, bytes, bytearray, memoryview)) or hasattr(x, "__fspath__")


def _hw(pixels) -> tuple[int, int]:
    """A PIL image's or an array's ``(H, W)``."""
    return (pixels.size[1], pixels.size[0]) if isinstance(pixels, Image.Image) else tuple(np.asarray(pixels).shape[:2])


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
        st = dict(self._astream.stats)
        st["modes"] = dict(st.get("modes") or {})
        return st

    @property
    def uplink(self) -> dict:
        return self._astream.uplink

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
