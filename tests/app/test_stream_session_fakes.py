"""One stream session (app/session.py) against a scripted socket and a scripted service, so that the order
of events is the test's: a frame held in decoding, a reply held in the socket, a job the test answers.
What is checked is what the robot receives and what the session asks of the service (pixel tickets taken
and given back, lanes cancelled). The same session through the real app and model:
tests/app/test_stream_session.py and tests/app/test_ws_stream.py.

Nothing here sleeps to let something happen: the tests wait on the conditions they need (``until``)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

import orjson
import pytest
from service_helpers import make_settings, metric
from starlette.websockets import WebSocketState

from app.errors import ServiceError
from app.metrics import Metrics
from app.scheduler import Cancelled, DeadlineExceeded, Superseded
from app.session import StreamSession, parse_config
from silica_core.model.pipeline import ResourceExhaustedError
from silica_protocol import wire
from silica_protocol.errors import InputError, SilicaError
from silica_protocol.wire.options import StreamConfig

BOUND_S = 10.0


async def until(cond, what: str = "condition") -> None:
    end = time.monotonic() + BOUND_S
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"{what}: not reached in {BOUND_S} s")
        await asyncio.sleep(0.001)


class FakeSocket:
    """The session's WebSocket: ``push_*`` what the robot sends; ``sent`` what it got (JSON as dicts, results
    as ``("result", head)``). ``hold()`` keeps every send waiting until ``let_go()``; ``fail`` makes sends raise."""

    def __init__(self):
        self.inbox: asyncio.Queue = asyncio.Queue()
        self.sent: list = []
        self.attempts = 0
        self.fail = False
        self.closed_with = None
        self.application_state = WebSocketState.CONNECTED
        self._open = asyncio.Event()
        self._open.set()
        self.waiting_to_send = 0

    def push_frame(self, seq, image=b"img", **tags):
        head = {"seq": seq, "frame_id": f"f{seq}", "stamp": 1000.0 + seq, **tags}
        self.inbox.put_nowait({"type": "websocket.receive", "bytes": wire.pack(head, {"image": image},
                                                                               magic=wire.FRAME_MAGIC)})

    def push_disconnect(self):
        self.inbox.put_nowait({"type": "websocket.disconnect", "code": 1000})

    def hold(self):
        self._open.clear()

    def let_go(self):
        self._open.set()

    async def receive(self):
        msg = await self.inbox.get()
        if isinstance(msg, BaseException):
            raise msg
        return msg

    async def _send(self, item):
        self.attempts += 1
        self.waiting_to_send += 1
        try:
            await self._open.wait()
        finally:
            self.waiting_to_send -= 1
        if self.fail:
            raise ConnectionResetError("the robot went away")
        self.sent.append(item)

    async def send_text(self, text):
        await self._send(orjson.loads(text))

    async def send_bytes(self, data):
        await self._send(("result", orjson.loads(data)))

    async def close(self, code=1000, reason=None):
        self.closed_with = (code, reason)
        self.application_state = WebSocketState.DISCONNECTED

    def replies(self, seq):
        return [m for m in self.sent if (m[1]["seq"] if isinstance(m, tuple) else m.get("seq")) == seq]


class Job:
    def __init__(self, lane, image):
        self.lane, self.image = lane, image
        self.future = asyncio.get_running_loop().create_future()
        self.state = "queued"


class FakeService:
    """admit -> a ticket; decode (held per image with ``hold_decode``); submit -> a job the test answers with
    ``compute``; finish -> the result's head as bytes; done, cancel_lane recorded. ``raise_in[stage]``: what
    that stage raises (once)."""

    def __init__(self):
        self.tickets = 0
        self.admitted: list = []
        self.done_calls: list = []
        self.decoding: list = []
        self.jobs: list[Job] = []
        self.submitted: list = []
        self.finished: list = []
        self.cancels: list = []
        self.raise_in: dict = {}
        self._decode_gates: dict = {}

    def _raise(self, stage):
        exc = self.raise_in.pop(stage, None)
        if exc is not None:
            raise exc

    def hold_decode(self, image):
        self._decode_gates[image] = asyncio.Event()

    def let_decode(self, image):
        self._decode_gates.pop(image).set()

    async def admit(self, image, deadline, depth=None):  # noqa: ARG002 (the service's signature)
        self.admitted.append((image, deadline))
        self._raise("admit")
        self.tickets += 1
        return ("ticket", self.tickets)

    def done(self, ticket):
        self.done_calls.append(ticket)
        self._raise("done")

    async def decode(self, image, depth, options, deadline=None):  # noqa: ARG002 (the service's signature)
        self.decoding.append(image)
        gate = self._decode_gates.get(image)
        if gate is not None:
            await gate.wait()
        self._raise("decode")
        return ("decoded", image)

    def submit(self, decoded, *, lane, deadline, latest_wins=False):
        self.submitted.append((decoded, lane, deadline, latest_wins))
        self._raise("submit")
        job = Job(lane, decoded[1])
        self.jobs.append(job)
        return job

    def compute(self, image, result="raw", exc=None):
        job = next(j for j in self.jobs if j.image == image and j.state == "queued")
        job.state = "done"
        if exc is not None:
            job.future.set_exception(exc)
        else:
            job.future.set_result(result)

    async def finish(self, decoded, raw, job, *, kind, head, arrival):  # noqa: ARG002 (the service's signature)
        self.finished.append((decoded, raw, kind))
        self._raise("finish")
        return orjson.dumps(head)

    def cancel_lane(self, lane, reason="cancelled"):
        self.cancels.append((lane, reason))
        n = 0
        for job in self.jobs:
            if job.lane == lane and job.state == "queued":
                job.state = reason
                job.future.set_exception(Superseded("newer") if reason == "superseded" else Cancelled("closed"))
                n += 1
        return n


class FakeRuntime:
    def __init__(self, service):
        self.service, self.metrics, self.sessions = service, Metrics(), set()

    @contextlib.contextmanager
    def session(self, s):
        self.sessions.add(s)
        try:
            yield
        finally:
            self.leave(s)

    def leave(self, s):
        if s not in self.sessions:
            return False
        self.sessions.discard(s)
        return True

    def count(self, sample):
        return metric(self.metrics.render()[0].decode(), sample)


@contextlib.asynccontextmanager
async def session(timeout_s: float = 30.0):
    """A running session: (socket, service, runtime, session); on exit the robot disconnects."""
    ws, svc = FakeSocket(), FakeService()
    rt = FakeRuntime(svc)
    # the session's options with their deadline resolved, as parse_config leaves them (0 s: a deadline that is now)
    s = StreamSession(ws, rt, StreamConfig.parse({}).model_copy(update={"deadline_ms": timeout_s * 1000.0}))
    task = asyncio.create_task(s.run())
    await until(lambda: s._decoder is not None, "the session running")
    try:
        yield ws, svc, rt, s
    finally:
        ws.let_go()
        if not task.done():
            ws.push_disconnect()
        await asyncio.wait_for(task, BOUND_S)
        for job in svc.jobs:  # (a job nobody waited for: its exception is read here, not reported by asyncio)
            if job.future.done() and not job.future.cancelled():
                job.future.exception()


def tags(seq):
    return {"seq": seq, "frame_id": f"f{seq}", "stamp": 1000.0 + seq}


def status(kind, seq):
    return {"type": kind, "frame": tags(seq), **tags(seq)}


# ----------------------------------------------------------------------------------------------


def test_the_config_is_checked_against_every_output_when_the_model_is_not_named():
    settings = make_settings()
    opts = parse_config({"outputs": ["glass_prob", "depth_map", "points"], "intrinsics": [1, 1, 1, 1]}, settings)
    assert opts.outputs == ("glass_prob", "depth_map", "points")
    with pytest.raises(InputError, match="no glass head") as ei:
        parse_config({"outputs": ["mask"]}, settings, wire.ModelOutputs(("disparity", "depth_map"), ("disparity",)))
    assert ei.value.code == "output_unavailable"


async def test_a_result_gives_its_pixels_back_once_after_it_is_sent():
    async with session() as (ws, svc, rt, s):
        ws.push_frame(1, b"a")
        await until(lambda: len(svc.jobs) == 1, "frame 1 queued")
        assert svc.done_calls == []  # held while the model works on it
        assert svc.admitted[0][0] == b"a" and 29.0 < svc.admitted[0][1] - s._loop.time() <= 30.0
        svc.compute(b"a")
        await until(lambda: len(ws.sent) == 1, "the result sent")
        await until(lambda: not s._tasks, "the answering task ended and forgotten")
        assert ws.sent == [("result", {"type": "result", "frame": tags(1), **tags(1)})]
        assert svc.done_calls == [("ticket", 1)]
        assert svc.submitted == [(("decoded", b"a"), s.id, svc.admitted[0][1], True)]  # its lane, latest wins
        assert svc.finished == [(("decoded", b"a"), "raw", "binary")]
        assert rt.count('silica_stream_frames_total{outcome="result"}') == 1


@pytest.mark.parametrize("stage,exc,code", [
    ("decode", InputError("bad depth", code="bad_depth"), "bad_depth"),
    ("submit", ServiceError("queue_full", "the queue is full"), "queue_full"),
])
async def test_a_frame_refused_before_the_model_gives_its_pixels_back_at_once(stage, exc, code):
    async with session() as (ws, svc, rt, s):
        svc.raise_in[stage] = exc
        ws.push_frame(1)
        await until(lambda: len(ws.sent) == 1, "the refusal")
        assert ws.sent[0]["type"] == "error" and ws.sent[0]["error"]["code"] == code and ws.sent[0]["seq"] == 1
        assert svc.done_calls == [("ticket", 1)]
        ws.push_frame(2)  # the session goes on
        await until(lambda: len(svc.jobs) == 1)
        svc.compute(b"img")
        await until(lambda: len(ws.sent) == 2)
        assert ws.sent[1][0] == "result" and svc.done_calls == [("ticket", 1), ("ticket", 2)]


@pytest.mark.parametrize("stage", ["admit", "submit"])
async def test_a_deadline_passing_while_waiting_for_room_or_the_queue_is_expired(stage):
    async with session() as (ws, svc, rt, s):
        svc.raise_in[stage] = DeadlineExceeded("too late")
        ws.push_frame(3)
        await until(lambda: len(ws.sent) == 1)
        assert ws.sent == [status("expired", 3)]
        assert svc.done_calls == ([] if stage == "admit" else [("ticket", 1)])  # no ticket was taken: none back


async def test_a_failure_after_a_frame_was_answered_sends_it_no_second_reply(caplog):
    """Frame 1 is answered expired, then giving its pixels back fails: the failure is logged, the robot
    gets no second reply for that frame, and the session goes on."""
    async with session() as (ws, svc, rt, s):
        svc.raise_in["submit"] = DeadlineExceeded("too late")
        svc.raise_in["done"] = RuntimeError("pixel accounting broke")
        with caplog.at_level(logging.ERROR, logger="app.errors"):
            ws.push_frame(1)
            await until(lambda: svc.done_calls and not s._pending, "frame 1 settled")
        ws.push_frame(2)
        await until(lambda: len(svc.jobs) == 1)
        svc.compute(b"img")
        await until(lambda: len(ws.sent) == 2)
        assert ws.sent == [status("expired", 1), ("result", {"type": "result", "frame": tags(2), **tags(2)})]
        assert rt.count('silica_stream_frames_total{outcome="error"}') == 0
    assert [r.getMessage() for r in caplog.records] == [f"request {s.id} failed: RuntimeError: pixel accounting broke"]


async def test_overloaded_at_admission_is_the_services_own_error():
    async with session() as (ws, svc, rt, s):
        svc.raise_in["admit"] = ServiceError("overloaded", "too many image pixels in flight")
        ws.push_frame(4)
        await until(lambda: len(ws.sent) == 1)
        assert ws.sent == [{**status("error", 4), "error": {"code": "overloaded", "message":
                            "too many image pixels in flight", "request_id": s.id, "retryable": True}}]
        assert svc.done_calls == [] and svc.decoding == []


class FrozenClock:
    def __init__(self, t):
        self.t = t

    def time(self):
        return self.t


async def test_a_frame_whose_deadline_is_now_is_expired_not_started():
    async with session(timeout_s=0.0) as (ws, svc, rt, s):
        s._loop = FrozenClock(500.0)  # arrival and the decoder's check read the same instant
        ws.push_frame(5)
        await until(lambda: len(ws.sent) == 1)
        assert ws.sent == [status("expired", 5)] and svc.admitted == []
        assert rt.count('silica_expired_total') == 1 and rt.count('silica_stream_frames_total{outcome="expired"}') == 1


async def test_a_newer_arrival_supersedes_the_waiting_and_the_queued_frame_at_once():
    """Frame 1 queued for the model, frame 2 in decoding, frame 3 waiting: frame 4's arrival answers 3
    superseded and drops 1 from the lane before anything else is decoded."""
    async with session() as (ws, svc, rt, s):
        ws.push_frame(1, b"one")
        await until(lambda: len(svc.jobs) == 1, "frame 1 queued")
        svc.hold_decode(b"two")
        ws.push_frame(2, b"two")
        await until(lambda: b"two" in svc.decoding, "frame 2 decoding")
        assert svc.cancels == [(s.id, "superseded")] * 2 and ws.replies(1) == [status("superseded", 1)]
        ws.push_frame(3, b"three")
        ws.push_frame(4, b"four")
        await until(lambda: len(ws.replies(3)) == 1, "frame 3 superseded")
        assert ws.replies(3) == [status("superseded", 3)] and svc.decoding == [b"one", b"two"]
        assert svc.cancels == [(s.id, "superseded")] * 4
        assert rt.count("silica_superseded_total") == 1  # (frame 3; frame 1's drop is the scheduler's to count)
        svc.let_decode(b"two")
        await until(lambda: len(svc.jobs) == 3, "frames 2 and 4 queued")
        for image in (b"two", b"four"):
            with contextlib.suppress(StopIteration):
                svc.compute(image)
        await until(lambda: ws.replies(4), "frame 4 answered")
        assert ws.replies(4)[0][0] == "result"


async def _frame_3_overtakes_frame_2s_slow_reply(ws, svc, s) -> None:
    """Frame 3 supersedes the waiting frame 2 while the socket holds frame 2's reply; the decoder, done with
    frame 1 (then in the model), takes frame 3 meanwhile; then the socket lets the reply go."""
    svc.hold_decode(b"one")
    ws.push_frame(1, b"one")
    await until(lambda: svc.decoding == [b"one"], "frame 1 decoding")
    ws.push_frame(2, b"two")
    await until(lambda: s._waiting is not None, "frame 2 waiting")
    ws.hold()
    ws.push_frame(3, b"three")
    await until(lambda: ws.waiting_to_send == 1, "frame 2's superseded reply waiting for the socket")
    svc.let_decode(b"one")
    await until(lambda: b"three" in svc.decoding and len(svc.jobs) == 2, "frame 3 decoded by the decoder")
    svc.jobs[0].state = "running"  # frame 1 in the model
    ws.let_go()
    await until(lambda: ws.replies(2), "frame 2 answered")


async def test_the_decoder_goes_on_after_a_wake_up_that_finds_no_frame():
    """Frame 3's arrival supersedes frame 2 and waits to send that reply (a slow socket); meanwhile the
    decoder, done with frame 1, takes frame 3 itself. Its wake-up then finds nothing waiting; frame 4,
    later, is still decoded and answered."""
    async with session() as (ws, svc, rt, s):
        await _frame_3_overtakes_frame_2s_slow_reply(ws, svc, s)
        await until(lambda: s._waiting is None and not s._wake.is_set(), "the decoder idle again")
        ws.push_frame(4, b"four")
        await until(lambda: b"four" in svc.decoding and len(svc.jobs) == 3, "frame 4 decoded")
        svc.compute(b"four")
        await until(lambda: ws.replies(4), "frame 4 answered")
        assert ws.replies(4)[0][0] == "result" and ws.replies(2) == [status("superseded", 2)]


async def test_the_newest_frame_is_not_superseded_by_its_own_arrival_on_a_slow_socket():
    # app/session.py _on_frame once cancelled the lane after the superseded reply of the older waiting frame was
    # sent; while that send was slow the decoder took the new frame and queued it, and the cancel dropped it
    async with session() as (ws, svc, rt, s):
        await _frame_3_overtakes_frame_2s_slow_reply(ws, svc, s)
        svc.jobs[0].future.set_result("raw")
        with contextlib.suppress(StopIteration):
            svc.compute(b"three")
        await until(lambda: ws.replies(3), "frame 3 answered")
        assert ws.replies(3) == [("result", {"type": "result", "frame": tags(3), **tags(3)})]  # nothing newer came


@pytest.mark.parametrize("exc,code", [(ResourceExhaustedError("out of device memory"), "resource_exhausted"),
                                      (ServiceError("shutting_down", "the service is shutting down"), "shutting_down")])
async def test_a_job_that_fails_in_the_service_is_answered_with_its_own_error(exc, code):
    async with session() as (ws, svc, rt, s):
        ws.push_frame(6)
        await until(lambda: len(svc.jobs) == 1)
        svc.compute(b"img", exc=exc)
        await until(lambda: len(ws.sent) == 1)
        assert ws.sent[0]["error"]["code"] == code and ws.sent[0]["error"]["retryable"] is True
        await until(lambda: svc.done_calls == [("ticket", 1)])


async def test_a_failure_while_finishing_is_answered_with_its_error_and_logged(caplog):
    async with session() as (ws, svc, rt, s):
        svc.raise_in["finish"] = InputError("points need intrinsics", code="intrinsics_required")
        ws.push_frame(7)
        await until(lambda: len(svc.jobs) == 1)
        svc.compute(b"img")
        await until(lambda: len(ws.sent) == 1)
        assert ws.sent[0] == {**status("error", 7), "error": {"code": "intrinsics_required", "message":
                              "points need intrinsics", "request_id": s.id, "retryable": False}}
        svc.raise_in["finish"] = RuntimeError("encoder broke")
        ws.push_frame(8)
        with caplog.at_level(logging.ERROR, logger="app.errors"):
            await until(lambda: len(svc.jobs) == 2)
            svc.compute(b"img")
            await until(lambda: len(ws.sent) == 2)
        assert ws.sent[1]["error"]["code"] == "internal_error"
        assert [r.getMessage() for r in caplog.records] == [f"request {s.id} failed: RuntimeError: encoder broke"]
        await until(lambda: len(svc.done_calls) == 2)


async def test_an_unexpected_failure_before_the_model_is_an_internal_error_with_the_details_in_the_log(caplog):
    async with session() as (ws, svc, rt, s):
        svc.raise_in["decode"] = RuntimeError("decoder broke")
        with caplog.at_level(logging.ERROR, logger="app.errors"):
            ws.push_frame(9)
            await until(lambda: len(ws.sent) == 1)
        assert ws.sent[0]["error"]["code"] == "internal_error" and s.id in ws.sent[0]["error"]["message"]
        assert [r.getMessage() for r in caplog.records] == [f"request {s.id} failed: RuntimeError: decoder broke"]
        assert svc.done_calls == [("ticket", 1)]


async def test_a_job_cancelled_by_the_service_gets_no_reply_and_does_not_hold_the_drain():
    async with session() as (ws, svc, rt, s):
        ws.push_frame(10)
        await until(lambda: len(svc.jobs) == 1)
        svc.compute(b"img", exc=Cancelled("the request was cancelled"))
        await until(lambda: svc.done_calls == [("ticket", 1)], "its pixels back")
        s.begin_drain()
        await until(lambda: ws.closed_with is not None, "the drain closed the socket")
        assert ws.sent == [{"type": "error", "frame": dict.fromkeys(("seq", "frame_id", "stamp")),
                            **dict.fromkeys(("seq", "frame_id", "stamp")),
                            "error": {"code": "shutting_down", "message": "the service is shutting down",
                                      "request_id": s.id, "retryable": True}}]
        assert ws.closed_with == (1012, "service restart")


async def test_the_drain_polls_every_10_ms(monkeypatch):
    slept = []
    real = asyncio.sleep

    async def sleep(delay, *a, **kw):
        slept.append(delay)
        return await real(min(delay, 0.001), *a, **kw)

    async with session() as (ws, svc, rt, s):
        ws.push_frame(11)
        await until(lambda: len(svc.jobs) == 1)
        monkeypatch.setattr("app.session.asyncio.sleep", sleep)
        s.begin_drain()
        await until(lambda: slept.count(0.01) >= 2, "the drain waiting for the frame")
        svc.compute(b"img")
        await until(lambda: ws.closed_with is not None)
        monkeypatch.undo()
    assert max(slept) == 0.01


async def test_closing_stops_the_answering_tasks_and_gives_their_pixels_back_at_once():
    """The robot leaves while its frame is in the model: the ticket comes back at the close, no result is
    counted or sent later, and no task of the session is left."""
    async with session() as (ws, svc, rt, s):
        ws.push_frame(12)
        await until(lambda: len(svc.jobs) == 1)
        svc.jobs[0].state = "running"  # in the model: the lane's cancel does not reach it
        ws.push_disconnect()
        await until(lambda: svc.done_calls == [("ticket", 1)], "the ticket back at the close")
        await until(lambda: not rt.sessions)
        names = {t.get_name() for t in asyncio.all_tasks()}
        assert f"{s.id}-decode" not in names
        assert svc.jobs[0].future.cancelled()  # what tells the scheduler that nobody waits for it any more
        assert ws.sent == [] and rt.count('silica_stream_frames_total{outcome="result"}') == 0
        assert svc.done_calls == [("ticket", 1)]


async def test_closing_counts_the_waiting_and_the_queued_frames(caplog):
    with caplog.at_level(logging.INFO, logger="app.session"):
        async with session() as (ws, svc, rt, s):
            ws.push_frame(1, b"one")
            await until(lambda: len(svc.jobs) == 1, "frame 1 queued")
            svc.hold_decode(b"two")
            ws.push_frame(2, b"two")
            await until(lambda: b"two" in svc.decoding)
            ws.push_frame(3, b"three")
            await until(lambda: s._waiting is not None, "frame 3 waiting")
            svc.jobs.append(Job(s.id, b"other"))  # and one frame of this lane queued for the model
            ws.push_disconnect()
            await until(lambda: not rt.sessions)
            svc.let_decode(b"two")
    assert [r.getMessage() for r in caplog.records] == [f"{s.id} closed: 2 queued frames cancelled"]
    assert svc.cancels[-1] == (s.id, "cancelled") and rt.count("silica_cancelled_total") == 1


async def test_after_a_send_fails_the_session_sends_nothing_more():
    async with session() as (ws, svc, rt, s):
        ws.fail = True
        ws.push_frame(13, b"")  # refused (no image): the reply's send fails
        await until(lambda: ws.attempts == 1)
        ws.push_frame(14, b"")
        ws.inbox.put_nowait({"type": "websocket.receive", "text": '{"type": "ping"}'})
        await until(lambda: ws.inbox.empty() and s._waiting is None)
        await until(lambda: not s._pending)
        assert ws.attempts == 1 and ws.sent == []


async def test_after_a_result_fails_to_send_the_session_sends_nothing_more():
    async with session() as (ws, svc, rt, s):
        ws.push_frame(15)
        await until(lambda: len(svc.jobs) == 1)
        ws.fail = True
        svc.compute(b"img")
        await until(lambda: ws.attempts == 1 and svc.done_calls, "the result's send failed")
        ws.push_frame(16, b"")
        await until(lambda: ws.inbox.empty() and not s._pending)
        assert ws.attempts == 1


async def test_a_receive_error_ends_the_session_quietly_with_a_debug_line(caplog):
    with caplog.at_level(logging.DEBUG, logger="app.session"):
        async with session() as (ws, svc, rt, s):
            ws.inbox.put_nowait(RuntimeError('Cannot call "receive" once a disconnect message has been received.'))
            await until(lambda: not rt.sessions)
    assert [r.getMessage() for r in caplog.records if r.levelno == logging.DEBUG] == [
        f'{s.id}: Cannot call "receive" once a disconnect message has been received.']


async def test_a_disconnect_ends_the_session_without_another_receive():
    async with session() as (ws, svc, rt, s):
        ws.inbox.put_nowait({"type": "websocket.disconnect", "code": 1001})
        ws.inbox.put_nowait(RuntimeError("received after the disconnect"))
        await until(lambda: not rt.sessions)
        assert ws.inbox.qsize() == 1  # the disconnect was the last message read


def test_errors_outside_silica_are_not_silica_errors():  # (what the tests above rely on)
    assert not issubclass(RuntimeError, SilicaError) and issubclass(ResourceExhaustedError, SilicaError)


async def test_a_frame_whose_answering_task_is_cancelled_before_it_starts_gives_its_pixels_back():
    """The socket closes in the very turn of the event loop in which the frame was handed to the model: its
    answering task is cancelled before it ever runs (a coroutine that never starts never reaches its
    ``finally``). Its pixels used to stay taken for good (issue 26: ``silica_pixels_in_flight`` grew by a
    frame's worth every few dozen sessions that sent a frame and closed within 0.6 s)."""
    ws, svc = FakeSocket(), FakeService()
    submit = svc.submit

    def submit_then_close(*args, **kw):  # the disconnect is read before the new task's first step
        job = submit(*args, **kw)
        ws.push_disconnect()
        return job

    svc.submit = submit_then_close
    rt = FakeRuntime(svc)
    s = StreamSession(ws, rt, StreamConfig.parse({}).model_copy(update={"deadline_ms": 30_000.0}))
    ws.push_frame(1)
    await asyncio.wait_for(s.run(), BOUND_S)
    try:
        await until(lambda: len(svc.done_calls) == svc.tickets == 1, "the frame's pixels given back")
        assert svc.done_calls == [("ticket", 1)]
    finally:
        for job in svc.jobs:
            if job.future.done() and not job.future.cancelled():
                job.future.exception()
