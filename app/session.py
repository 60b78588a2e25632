"""``WS /v1/stream``: one robot session. Protocol in docs/api.md and docs/service.md.

Per session, frames move through three places, and only the first two are "waiting":

1. ``_waiting``: received, not yet decoding (one slot; a newer frame supersedes it at arrival);
2. the scheduler's lane of this session (``latest_wins``: a newer decoded frame supersedes it; a
   newer *arrival* supersedes it too, so the GPU never computes a frame that is already stale);
3. decoding / computing / finishing: never superseded, always answered.

Every frame gets exactly one reply: a ``result`` (binary ``SLC1``) or a JSON status
(``superseded``, ``expired`` or ``error``). Closing the socket cancels the queued frames.
"""

from __future__ import annotations

import asyncio
import logging
import time
import uuid
from dataclasses import dataclass
from typing import Any, Optional

import orjson
from starlette.websockets import WebSocket, WebSocketDisconnect, WebSocketState

from silica_protocol import wire
from silica_protocol.errors import CodecError, InputError, SilicaError
from silica_protocol.wire.options import FrameMeta, StreamConfig

from .errors import ServiceError, error_doc, to_service_error
from .scheduler import Cancelled, DeadlineExceeded, Job, Superseded

log = logging.getLogger("app.session")

#: WebSocket close codes
CLOSE_NORMAL, CLOSE_POLICY, CLOSE_RESTART, CLOSE_TRY_LATER = 1000, 1008, 1012, 1013


def parse_config(msg: Any, settings, model: wire.ModelOutputs = wire.ANY_MODEL) -> StreamConfig:
    """The session's first message (:class:`silica_protocol.wire.options.StreamConfig`, JSON numbers only), its deadline resolved
    and its rules checked against ``model`` (raises InputError ``bad_config``, ``output_unavailable``, ...)."""
    options = StreamConfig.parse(msg, json=True).with_deadline(settings.stream_deadline_ms, settings.max_timeout_ms)
    options.check(model)
    return options


@dataclass(eq=False)
class Frame:
    meta: dict  # seq, frame_id, stamp: validated (FrameMeta), echoed as sent
    image: bytes
    depth: Optional[bytes]
    arrival: float
    deadline: float
    job: Optional[Job] = None
    answered: bool = False


_NO_FRAME = {"seq": None, "frame_id": None, "stamp": None}


def _tagged(kind: str, meta: dict) -> dict:
    """A stream message's head: the frame's tags under ``frame`` (the HTTP layout) and, for v1 clients,
    flat as well (deprecated: read ``frame``)."""
    return {"type": kind, "frame": dict(meta), **meta}


def _frame_meta(header: dict) -> dict:
    """The frame's seq / frame_id / stamp, validated as HTTP's are (:class:`FrameMeta`): only values that
    survive the echo (int64, finite, short strings) are accepted."""
    m = FrameMeta.parse({k: header.get(k) for k in FrameMeta.model_fields}, json=True)  # JSON numbers only
    return {"seq": m.seq, "frame_id": m.frame_id, "stamp": m.stamp}


class StreamSession:
    def __init__(self, ws: WebSocket, runtime, options: StreamConfig):
        self.ws = ws
        self.runtime = runtime
        self.service = runtime.service
        self.metrics = runtime.metrics
        self.options = options
        self.id = "ws-" + uuid.uuid4().hex[:16]
        self._loop = asyncio.get_running_loop()
        self._send_lock = asyncio.Lock()
        self._waiting: Optional[Frame] = None
        self._wake = asyncio.Event()
        self._pending: set[Frame] = set()  # received and not yet answered
        self._tasks: set[asyncio.Task] = set()
        self._draining = False
        self._closed = False
        self._decoder: Optional[asyncio.Task] = None

    # --- sending

    async def _send_text(self, doc: dict) -> None:
        if self._closed:
            return
        async with self._send_lock:
            try:
                await self.ws.send_text(orjson.dumps(doc).decode())
            except Exception:  # the socket went away: the receive loop notices
                self._closed = True

    async def _send_bytes(self, data: bytes) -> None:
        if self._closed:
            return
        async with self._send_lock:
            try:
                await self.ws.send_bytes(data)
            except Exception:
                self._closed = True

    def _settle(self, frame: Frame) -> bool:
        """Mark a frame answered; False when it already was (one reply per frame)."""
        if frame.answered:
            return False
        frame.answered = True
        self._pending.discard(frame)
        return True

    async def _status(self, frame: Frame, kind: str, err: Optional[ServiceError] = None) -> None:
        if not self._settle(frame):
            return
        self.metrics.stream_frames.labels(kind).inc()
        doc = _tagged(kind, frame.meta)
        if err is not None:
            doc["error"] = error_doc(err.code, err.message, self.id, status=err.status)
        await self._send_text(doc)

    async def _error(self, frame: Frame, exc: BaseException) -> None:
        await self._status(frame, "error", to_service_error(exc, self.id))

    def _spawn(self, coro) -> asyncio.Task:
        task = asyncio.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    # --- the session

    async def run(self) -> None:
        with self.runtime.session(self):  # counted as open (draining waits for it) until it ends
            self._decoder = asyncio.create_task(self._decode_loop(), name=f"{self.id}-decode")
            try:
                while True:
                    msg = await self.ws.receive()
                    if msg["type"] == "websocket.disconnect":
                        break
                    if msg.get("bytes") is not None:
                        await self._on_frame(msg["bytes"])
                    elif msg.get("text") is not None:
                        await self._on_text(msg["text"])
            except WebSocketDisconnect:
                pass
            except RuntimeError as exc:  # receive after close
                log.debug("%s: %s", self.id, exc)
            finally:
                self._closed = True
                await self.abort()

    async def _on_text(self, text: str) -> None:
        """A ping, or a message that is not a frame at all: ``bad_frame`` with null frame tags (docs/api.md)."""
        try:
            msg = orjson.loads(text)
        except orjson.JSONDecodeError:
            await self._not_a_frame("a text message must be JSON: {'type': 'ping'}; frames are binary SLF1 messages")
            return
        kind = msg.get("type") if isinstance(msg, dict) else None
        if kind == "ping":
            await self._send_text({"type": "pong", "t": time.time(), **({"id": msg["id"]} if "id" in msg else {})})
        else:
            await self._not_a_frame(f"unknown message type {str(kind)[:64]!r}; send binary SLF1 frames or "
                                    "{'type': 'ping'}")

    async def _not_a_frame(self, message: str) -> None:
        await self._send_text({**_tagged("error", _NO_FRAME), "error": error_doc("bad_frame", message, self.id)})

    async def _on_frame(self, data: bytes) -> None:
        arrival = self._loop.time()
        try:
            header, blobs = wire.unpack(data, magic=wire.FRAME_MAGIC)
            meta = _frame_meta(header)
        except CodecError as exc:
            await self._send_text({**_tagged("error", _NO_FRAME), "error": error_doc(exc.code, str(exc), self.id)})
            return
        except InputError as exc:  # a seq / frame_id / stamp that cannot be echoed: nothing to tag the error with
            await self._send_text({**_tagged("error", _NO_FRAME), "error": error_doc("bad_frame", str(exc), self.id)})
            return
        frame = Frame(meta, blobs.get("image", b""), blobs.get("depth"), arrival,
                      arrival + self.options.timeout_s)
        self._pending.add(frame)
        if self._draining:
            await self._status(frame, "error", ServiceError("shutting_down", "the service is shutting down"))
            return
        if not frame.image:
            await self._status(frame, "error", ServiceError("bad_frame", "the frame has no 'image' blob"))
            return
        # latest wins: anything of this stream still waiting is stale now. The lane is cancelled before the
        # superseded reply is sent: while a slow socket takes that reply, the decoder may take this frame and
        # queue it, and a cancel after the send would drop the newest frame itself.
        older, self._waiting = self._waiting, frame
        self.service.cancel_lane(self.id, "superseded")
        self._wake.set()
        if older is not None:
            self.metrics.on_drop("superseded")
            await self._status(older, "superseded")

    async def _decode_loop(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            frame, self._waiting = self._waiting, None
            if frame is None:
                continue
            try:
                await self._process(frame)
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # never leave a frame unanswered
                await self._error(frame, exc)

    async def _process(self, frame: Frame) -> None:
        if self._loop.time() >= frame.deadline:
            self.metrics.on_drop("expired")
            await self._status(frame, "expired")
            return
        try:  # room for its pixels (SILICA_MAX_PIXELS_IN_FLIGHT: its outputs' size), held until its answer is encoded
            ticket = await self.service.admit(frame.image, frame.deadline, depth=frame.depth)
        except DeadlineExceeded:
            await self._status(frame, "expired")
            return
        except SilicaError as exc:  # overloaded
            await self._error(frame, exc)
            return
        handed_over = False
        try:
            try:
                decoded = await self.service.decode(frame.image, frame.depth, self.options, deadline=frame.deadline)
            except DeadlineExceeded:  # it waited for a CPU worker past its deadline: never decoded
                self.metrics.on_drop("expired")
                await self._status(frame, "expired")
                return
            except SilicaError as exc:
                await self._error(frame, exc)
                return
            try:
                job = self.service.submit(decoded, lane=self.id, deadline=frame.deadline, latest_wins=True)
            except DeadlineExceeded:
                await self._status(frame, "expired")
                return
            except SilicaError as exc:  # queue full, shutting down
                await self._error(frame, exc)
                return
            frame.job = job
            # the pixels come back when the answering task ends, however it ends: a task cancelled before its
            # first step never runs a ``finally`` of its own (a socket closed in this very turn of the loop)
            self._spawn(self._answer(frame, decoded, job)).add_done_callback(lambda _: self._give_back(ticket))
            handed_over = True
        finally:
            if not handed_over:
                self.service.done(ticket)

    def _give_back(self, ticket) -> None:
        try:
            self.service.done(ticket)
        except Exception as exc:  # (a callback's exception would only reach asyncio's log)
            to_service_error(exc, self.id)

    async def _answer(self, frame: Frame, decoded, job: Job) -> None:
        try:
            raw = await job.future
        except Superseded:
            await self._status(frame, "superseded")
            return
        except DeadlineExceeded:
            await self._status(frame, "expired")
            return
        except Cancelled:
            self._settle(frame)
            return
        except Exception as exc:  # ShuttingDown, a failed batch, ...: the frame gets its error
            await self._error(frame, exc)
            return
        try:
            head = _tagged("result", frame.meta)
            body = await self.service.finish(decoded, raw, job, kind="binary", head=head, arrival=frame.arrival)
        except Exception as exc:
            await self._error(frame, exc)
            return
        if self._settle(frame):
            self.metrics.stream_frames.labels("result").inc()
            await self._send_bytes(body)

    # --- drain / abort

    def begin_drain(self) -> None:
        """Take no new frames; answer the pending ones, then close with 1012 (service restart)."""
        if not self._draining:
            self._draining = True
            self._spawn(self._drain())

    async def _drain(self) -> None:
        while self._pending and not self._closed:
            await asyncio.sleep(0.01)
        await self._send_text({**_tagged("error", _NO_FRAME),
                               "error": error_doc("shutting_down", "the service is shutting down", self.id)})
        await self.close(CLOSE_RESTART, "service restart")
        await self.abort()  # do not wait for the client's side of the closing handshake

    async def close(self, code: int = CLOSE_NORMAL, reason: str = "") -> None:
        if self.ws.application_state != WebSocketState.DISCONNECTED:
            try:
                async with self._send_lock:
                    await self.ws.close(code, reason)
            except Exception:
                pass
        self._closed = True

    async def abort(self) -> None:
        """The socket is gone: drop queued frames (cancelled), stop the tasks, leave the runtime."""
        if not self.runtime.leave(self):
            return
        n = self.service.cancel_lane(self.id, "cancelled")
        if self._waiting is not None:
            self._settle(self._waiting)
            self.metrics.on_drop("cancelled")
            self._waiting = None
            n += 1
        if n:
            log.info("%s closed: %d queued frames cancelled", self.id, n)
        if self._decoder is not None:
            self._decoder.cancel()
        me = asyncio.current_task()
        for task in list(self._tasks):
            if task is not me:
                task.cancel()
        self._pending.clear()
