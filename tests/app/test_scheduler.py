"""The batch scheduler as a unit: a fake model, a plain queue, no HTTP.

No test sleeps to let something happen: the fake model has a gate that holds a batch inside it, tests
wait on conditions (``until``) and every await is bounded (``settle``), so a loaded machine only makes
them slower."""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from app.scheduler import (
    BatchScheduler,
    Cancelled,
    DeadlineExceeded,
    QueueFull,
    SchedulerObserver,
    ShuttingDown,
    Superseded,
)

#: bounds every wait of these tests (a hang fails the test instead of blocking the suite)
BOUND_S = 10.0


class FakeModel:
    """Records batches; results are ``("out", item)``. ``hold=True`` closes the gate: a batch waits inside
    the model until ``gate.set()``; ``started`` counts the calls that reached the model."""

    def __init__(self, delay: float = 0.0, poison=None, fail_always: bool = False, hold: bool = False):
        self.delay = delay
        self.poison = poison
        self.fail_always = fail_always
        self.batches: list[list] = []
        self.threads: set[str] = set()
        self.started = 0
        self.finished = 0
        self.gate = threading.Event()
        if not hold:
            self.gate.set()

    def __call__(self, items):
        self.threads.add(threading.current_thread().name)
        self.started += 1
        try:
            if not self.gate.wait(BOUND_S):
                raise RuntimeError("the test never opened the gate")
            self.batches.append(list(items))
            if self.delay:
                time.sleep(self.delay)  # compute time, for the timings (not synchronisation)
            if self.fail_always or (self.poison is not None and self.poison in items):
                raise RuntimeError("boom")
            return [("out", it) for it in items]
        finally:
            self.finished += 1


class Recorder(SchedulerObserver):
    def __init__(self):
        self.drops: list[str] = []
        self.rejects: list[str] = []
        self.sizes: list[int] = []
        self.compute: list[float] = []
        self.starts: list[float] = []
        self.failures: list[int] = []

    def on_drop(self, reason):
        self.drops.append(reason)

    def on_reject(self, reason):
        self.rejects.append(reason)

    def on_start(self, queue_s):
        self.starts.append(queue_s)

    def on_batch(self, size, compute_s):
        self.sizes.append(size)
        self.compute.append(compute_s)

    def on_failure(self, size):
        self.failures.append(size)


async def make(model, **kw) -> BatchScheduler:
    kw.setdefault("max_batch_delay_s", 0.0)
    s = BatchScheduler(model, **kw)
    await s.start()
    return s


async def until(cond, what: str = "condition") -> None:
    """Wait (polling the loop) until ``cond()`` holds; fails after BOUND_S."""
    end = time.monotonic() + BOUND_S
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"{what}: not reached in {BOUND_S} s")
        await asyncio.sleep(0.001)


async def settle(job_or_future):
    """The job's result (or its exception), waiting at most BOUND_S; the job itself is never cancelled."""
    fut = getattr(job_or_future, "future", job_or_future)
    return await asyncio.wait_for(asyncio.shield(fut), BOUND_S)


async def in_model(model, n: int = 1) -> None:
    await until(lambda: model.started >= n, f"{n} batches in the model")


async def yield_loop(n: int = 5) -> None:
    """Let the loop run the callbacks and tasks that are ready (no time passes)."""
    for _ in range(n):
        await asyncio.sleep(0)


# ----------------------------------------------------------------------------------------------
# construction and state


async def test_a_fresh_scheduler_and_its_defaults():
    s = BatchScheduler(FakeModel())
    assert (s.max_batch_size, s.max_batch_delay_s, s.max_queue, s.isolate_failures) == (4, 0.005, 64, True)
    assert s.depth == 0 and s.running == 0 and s.accepting is True and s.full is False and s.batches == 0
    assert s.queued() == [] and s.queued("default") == []
    assert await s.wait_idle(0) is True
    await s.stop()


@pytest.mark.parametrize("kw", [{"max_batch_size": 0}, {"max_queue": 0}, {"max_batch_delay_s": -0.001}])
def test_bad_limits_are_refused(kw):
    with pytest.raises(ValueError, match=r"^max_batch_size >= 1, max_queue >= 1 and max_batch_delay_s >= 0 are "
                                         r"required$"):
        BatchScheduler(FakeModel(), **kw)


async def test_running_depth_and_queued_while_a_batch_is_in_the_model():
    model = FakeModel(hold=True)
    s = await make(model, max_batch_size=1, max_queue=2)
    first = s.submit("first", key="k")
    await in_model(model)
    second = s.submit("second", key="k", lane="robot")
    assert first.state == "running" and second.state == "queued" and second.lane == "robot"
    assert s.running == 1 and s.depth == 1 and s.batches == 1 and not s.full
    assert s.queued() == [second] and s.queued("robot") == [second] and s.queued("nobody") == []
    assert not await s.wait_idle(0.01)  # the model holds a batch
    third = s.submit("third", key="k")
    assert s.full and s.depth == 2 and third.lane == "default" and third.deadline == float("inf")
    model.gate.set()
    assert [await settle(j) for j in (first, second, third)] == [("out", "first"), ("out", "second"), ("out", "third")]
    assert await s.wait_idle(BOUND_S) and s.running == 0 and s.depth == 0 and s.batches == 3
    assert s._lanes == {}  # a lane is forgotten once it is empty
    await s.stop()


async def test_the_worker_is_a_named_task_that_stop_ends():
    s = await make(FakeModel())
    names = lambda: {t.get_name() for t in asyncio.all_tasks() if not t.done()}  # noqa: E731
    assert "silica-batch-worker" in names()
    await s.start()  # idempotent: still one worker
    assert sum(1 for t in asyncio.all_tasks() if t.get_name() == "silica-batch-worker" and not t.done()) == 1
    await s.stop()
    await yield_loop()
    assert "silica-batch-worker" not in names()


# ----------------------------------------------------------------------------------------------
# order, batches and keys


async def test_fifo_order_and_results():
    model = FakeModel()
    s = await make(model, max_batch_size=1)
    jobs = [s.submit(i, key="k") for i in range(5)]
    assert [await settle(j) for j in jobs] == [("out", i) for i in range(5)]
    assert model.batches == [[0], [1], [2], [3], [4]]
    assert all(j.state == "done" and j.batch_size == 1 for j in jobs)
    await s.stop()


async def test_model_runs_in_one_dedicated_thread():
    model = FakeModel()
    s = await make(model, max_batch_size=2)
    await asyncio.wait_for(asyncio.gather(*(s.submit(i, key="k").future for i in range(6))), BOUND_S)
    assert len(model.threads) == 1 and next(iter(model.threads)).startswith("silica-model")
    await s.stop()


async def test_a_given_executor_runs_the_model_and_outlives_the_scheduler():
    model = FakeModel()
    mine = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mine")
    s = await make(model, executor=mine)
    assert await settle(s.submit(1, key="k")) == ("out", 1)
    await s.stop()
    assert {t.split("_")[0] for t in model.threads} == {"mine"}
    assert mine.submit(lambda: 42).result(BOUND_S) == 42  # not shut down: the caller owns it
    mine.shutdown()
    own = await make(FakeModel())
    await own.stop()
    with pytest.raises(RuntimeError):  # the scheduler's own model thread is shut down with it
        own._executor.submit(lambda: 1)


async def test_batches_up_to_max():
    model = FakeModel()
    s = await make(model, max_batch_size=3, max_batch_delay_s=0.05)
    jobs = [s.submit(i, key="k") for i in range(7)]
    await asyncio.wait_for(asyncio.gather(*(j.future for j in jobs)), BOUND_S)
    assert model.batches == [[0, 1, 2], [3, 4, 5], [6]]
    assert [j.batch_size for j in jobs] == [3, 3, 3, 3, 3, 3, 1]
    await s.stop()


async def test_the_worker_waits_for_batch_mates_and_a_full_batch_goes_at_once():
    """The batch delay (30 s here) lets a mate that comes later join; a full batch does not wait for it."""
    model = FakeModel()
    s = await make(model, max_batch_size=4, max_batch_delay_s=30.0)
    jobs = [s.submit("a", key="k"), s.submit("b", key="k")]
    await yield_loop()  # the worker took the head and waits for mates
    assert model.started == 0 and s.depth == 2
    jobs += [s.submit("c", key="k"), s.submit("d", key="k")]
    await asyncio.wait_for(asyncio.gather(*(j.future for j in jobs)), BOUND_S)  # full: no 30 s wait
    assert model.batches == [["a", "b", "c", "d"]]
    await s.stop()


async def test_the_batch_delay_is_waited_then_the_batch_goes_alone():
    model = FakeModel()
    s = await make(model, max_batch_size=8, max_batch_delay_s=0.05)
    job = s.submit(1, key="k")
    assert await settle(job) == ("out", 1)
    waited = job.started - job.enqueued
    assert waited >= 0.05 * 0.9 and job.queue_s == pytest.approx(waited)  # waited for mates, then went
    assert model.batches == [[1]]
    await s.stop()


async def test_closing_sends_a_waiting_batch_at_once():
    model = FakeModel()
    s = await make(model, max_batch_size=4, max_batch_delay_s=30.0)
    job = s.submit("alone", key="k")
    await yield_loop()
    s.close()  # draining: nobody else is coming
    assert await settle(job) == ("out", "alone")
    await s.stop()


async def test_groups_by_key():
    model = FakeModel(hold=True)
    s = await make(model, max_batch_size=4)
    first = s.submit("x", key="A")
    await in_model(model)
    jobs = [s.submit(f"{k}{i}", key=k) for i, k in enumerate("ABABAB")]
    model.gate.set()
    await asyncio.wait_for(asyncio.gather(first.future, *(j.future for j in jobs)), BOUND_S)
    assert model.batches == [["x"], ["A0", "A2", "A4"], ["B1", "B3", "B5"]]
    await s.stop()


# ----------------------------------------------------------------------------------------------
# the bounded queue and deadlines


async def test_queue_full_rejects_at_once():
    model = FakeModel(hold=True)
    rec = Recorder()
    s = await make(model, max_batch_size=1, max_queue=2, observer=rec)
    running = s.submit(0, key="k")
    await in_model(model)
    s.submit(1, key="k")
    s.submit(2, key="k")
    with pytest.raises(QueueFull, match=r"^the queue is full \(2 frames waiting\); retry later$"):
        s.submit(3, key="k")
    assert rec.rejects == ["queue_full"] and s.depth == 2 and rec.drops == []
    model.gate.set()
    assert await settle(running) == ("out", 0)
    await s.stop()


async def test_deadline_expires_queued_job_without_computing_it():
    model = FakeModel(hold=True)
    rec = Recorder()
    s = await make(model, max_batch_size=1, observer=rec)
    first = s.submit("slow", key="k")
    await in_model(model)
    late = s.submit("late", key="k", timeout=0.05)
    assert late.deadline == pytest.approx(late.enqueued + 0.05)
    with pytest.raises(DeadlineExceeded, match=r"^the deadline passed while the frame was queued$"):
        await settle(late)
    assert model.finished == 0  # answered at its deadline, while the model was still busy
    assert late.state == "expired" and rec.drops == ["expired"] and late.finished >= late.deadline - 1e-3
    assert s.depth == 0 and s._lanes == {}  # its lane, empty now, is forgotten
    model.gate.set()
    await settle(first)
    assert await s.wait_idle(BOUND_S)
    assert model.batches == [["slow"]]  # the expired frame never reached the model


@pytest.mark.parametrize("kw", [{"timeout": -1}, {"timeout": 0}, {"deadline": 0.0}])
async def test_a_deadline_already_passed_is_refused_at_submit(kw):
    rec = Recorder()
    s = await make(FakeModel(), observer=rec)
    with pytest.raises(DeadlineExceeded, match=r"^the deadline passed before the frame was queued$"):
        s.submit("past", key="k", **kw)
    assert rec.drops == ["expired"] and s.depth == 0
    await s.stop()


async def test_a_late_timer_is_caught_when_the_batch_is_taken():
    """A job whose deadline passed is never computed even if its timer has not fired yet."""
    model = FakeModel(hold=True)
    s = await make(model, max_batch_size=1)
    busy = s.submit("busy", key="k")
    await in_model(model)
    late = s.submit("late", key="k", timeout=0.01)
    late._timer.cancel()  # as if the loop ran the timer late
    await asyncio.sleep(0.02)  # past its deadline (the outcome does not depend on how far past)
    assert late.state == "queued"
    model.gate.set()
    await settle(busy)
    with pytest.raises(DeadlineExceeded):
        await settle(late)
    assert late.state == "expired" and model.batches == [["busy"]]
    assert await settle(s.submit("next", key="k")) == ("out", "next")  # an empty take leaves the worker running
    await s.stop()


# ----------------------------------------------------------------------------------------------
# cancellation


async def test_cancel_and_waiter_cancellation_drop_queued_jobs():
    model = FakeModel(hold=True)
    rec = Recorder()
    s = await make(model, max_batch_size=1, observer=rec)
    first = s.submit("first", key="k")
    await in_model(model)
    a = s.submit("a", key="k")
    b = s.submit("b", key="k")
    assert s.cancel(a) is True and a.state == "cancelled" and isinstance(a.finished, float)
    with pytest.raises(Cancelled, match=r"^the request was cancelled$"):
        await settle(a)

    async def waiter():
        return await b.future

    t = asyncio.create_task(waiter())
    await yield_loop()
    t.cancel()  # e.g. the HTTP client disconnected
    with pytest.raises(asyncio.CancelledError):
        await t
    await until(lambda: b.state == "cancelled", "the waiter's job dropped")
    assert s.depth == 0 and s._lanes == {}
    model.gate.set()
    await settle(first)
    assert await s.wait_idle(BOUND_S)
    assert model.batches == [["first"]]
    assert rec.drops == ["cancelled", "cancelled"]
    assert s.cancel(first) is False and s.cancel(a) is False  # not queued any more
    await s.stop()


async def test_cancel_lane_drops_a_lanes_queued_jobs_and_forgets_it():
    model = FakeModel(hold=True)
    rec = Recorder()
    s = await make(model, max_batch_size=1, observer=rec)
    busy = s.submit("busy", key="k", lane="z")
    await in_model(model)
    jobs = [s.submit(i, key="k", lane="robot") for i in range(2)]
    other = s.submit("other", key="k", lane="x")
    assert s.cancel_lane("robot") == 2 and s.cancel_lane("nobody") == 0
    for j in jobs:
        assert j.state == "cancelled"
        with pytest.raises(Cancelled):
            await settle(j)
    assert rec.drops == ["cancelled", "cancelled"] and "robot" not in s._lanes and s.queued() == [other]
    # superseded: the lane keeps its (empty) place for the newer frame; a later close forgets it
    kept = s.submit("kept", key="k", lane="robot")
    assert s.cancel_lane("robot", "superseded") == 1 and "robot" in s._lanes and s._lanes["robot"] == []
    with pytest.raises(Superseded, match=r"^a newer frame of this stream arrived$"):
        await settle(kept)
    assert kept.state == "superseded" and rec.drops[-1] == "superseded"
    assert s.cancel_lane("robot") == 0 and "robot" not in s._lanes
    model.gate.set()
    await settle(busy)
    await settle(other)
    await s.stop()


async def test_cancelling_the_future_of_a_running_job_drops_only_its_result():
    model = FakeModel(hold=True)
    s = await make(model, max_batch_size=2)
    a, b = s.submit("a", key="k"), s.submit("b", key="k")
    await in_model(model)
    a.future.cancel()  # its waiter went away while it was computed
    model.gate.set()
    assert await settle(b) == ("out", "b")
    assert a.state == "done" and a.future.cancelled() and model.batches == [["a", "b"]]
    await s.stop()


# ----------------------------------------------------------------------------------------------
# latest wins and fairness


async def test_latest_wins_supersedes_queued_frame_of_same_lane():
    model = FakeModel(hold=True)
    rec = Recorder()
    s = await make(model, max_batch_size=4, observer=rec)
    busy = s.submit("busy", key="k", lane="other")
    await in_model(model)
    f1 = s.submit("f1", key="k", lane="robot", latest_wins=True)
    f2 = s.submit("f2", key="k", lane="robot", latest_wins=True)
    f3 = s.submit("f3", key="k", lane="robot", latest_wins=True)
    for f in (f1, f2):
        with pytest.raises(Superseded, match=r"^a newer frame of this stream arrived$"):
            await settle(f)
        assert f.state == "superseded"
    assert s.depth == 1 and rec.drops == ["superseded", "superseded"]
    model.gate.set()
    assert await settle(f3) == ("out", "f3")
    await settle(busy)
    assert model.batches == [["busy"], ["f3"]]
    await s.stop()


async def test_latest_wins_never_replaces_a_running_frame():
    model = FakeModel(hold=True)
    s = await make(model, max_batch_size=1)
    f1 = s.submit("f1", key="k", lane="robot", latest_wins=True)
    await in_model(model)
    f2 = s.submit("f2", key="k", lane="robot", latest_wins=True)
    model.gate.set()
    assert await settle(f1) == ("out", "f1")
    assert await settle(f2) == ("out", "f2")
    await s.stop()


async def test_latest_wins_is_accepted_when_queue_is_full():
    model = FakeModel(hold=True)
    s = await make(model, max_batch_size=1, max_queue=1)
    s.submit("busy", key="k", lane="x")
    await in_model(model)
    old = s.submit("old", key="k", lane="robot", latest_wins=True)
    new = s.submit("new", key="k", lane="robot", latest_wins=True)  # replaces, does not grow the queue
    with pytest.raises(Superseded):
        await settle(old)
    with pytest.raises(QueueFull):  # a frame of another lane does not replace anything
        s.submit("third", key="k", lane="y", latest_wins=True)
    model.gate.set()
    assert await settle(new) == ("out", "new")
    await s.stop()


async def test_fairness_round_robin_across_lanes():
    model = FakeModel(hold=True)
    s = await make(model, max_batch_size=2, max_queue=100)
    s.submit("busy", key="k", lane="z")
    await in_model(model)
    greedy = [s.submit(f"g{i}", key="k", lane="greedy") for i in range(6)]
    polite = [s.submit(f"p{i}", key="k", lane="polite") for i in range(2)]
    model.gate.set()
    await asyncio.wait_for(asyncio.gather(*(j.future for j in greedy + polite)), BOUND_S)
    # the polite lane gets a slot in each batch although the greedy one queued first and more
    assert model.batches[1:] == [["g0", "p0"], ["g1", "p1"], ["g2", "g3"], ["g4", "g5"]]
    await s.stop()


async def test_a_superseding_stream_keeps_its_turn():
    """A robot that re-sends faster than the model runs must not lose its place to slower streams."""
    model = FakeModel(hold=True)
    s = await make(model, max_batch_size=1)
    s.submit("busy", key="k", lane="z")
    await in_model(model)
    a1 = s.submit("a1", key="k", lane="A", latest_wins=True)
    b1 = s.submit("b1", key="k", lane="B", latest_wins=True)
    c1 = s.submit("c1", key="k", lane="C", latest_wins=True)
    a2 = s.submit("a2", key="k", lane="A", latest_wins=True)  # replaces a1 in place
    assert s.cancel_lane("A", "superseded") == 1  # what a new arrival does before it is decoded
    a3 = s.submit("a3", key="k", lane="A", latest_wins=True)
    model.gate.set()
    await asyncio.wait_for(asyncio.gather(b1.future, c1.future, a3.future), BOUND_S)
    for old in (a1, a2):
        with pytest.raises(Superseded):
            await settle(old)
    assert model.batches[1:] == [["a3"], ["b1"], ["c1"]]
    s.cancel_lane("A")  # a closed stream is forgotten
    assert "A" not in s._lanes
    await s.stop()


async def test_fairness_many_streams_none_starves():
    """More streams than batch slots, each always re-sending: every stream still gets computed."""
    model = FakeModel()
    s = await make(model, max_batch_size=2, max_queue=100)
    counts = {f"s{i}": 0 for i in range(5)}
    enough = asyncio.Event()

    async def stream(lane):
        while not enough.is_set():
            job = s.submit(lane, key="k", lane=lane, latest_wins=True)
            try:
                await job.future
                counts[lane] += 1
            except Superseded:
                pass
            if sum(counts.values()) >= 60:  # enough batches to judge, however slow the machine
                enough.set()

    await asyncio.wait_for(asyncio.gather(*(stream(lane) for lane in counts)), 4 * BOUND_S)
    assert min(counts.values()) >= 0.5 * max(counts.values()) and min(counts.values()) > 3, counts
    await s.stop()


async def test_a_batch_takes_its_key_from_every_lane_past_one_without_it():
    model = FakeModel(hold=True)
    s = await make(model, max_batch_size=2, max_queue=100)
    s.submit("busy", key="A", lane="z")
    await in_model(model)
    a1 = s.submit("a1", key="A", lane="first")
    b1 = s.submit("b1", key="B", lane="second")  # no A job in this lane: it is passed over, not the end
    c1 = s.submit("c1", key="A", lane="third")
    model.gate.set()
    await asyncio.wait_for(asyncio.gather(a1.future, b1.future, c1.future), BOUND_S)
    assert model.batches[1:] == [["a1", "c1"], ["b1"]]
    await s.stop()


async def test_rare_key_is_not_starved():
    model = FakeModel(hold=True)
    s = await make(model, max_batch_size=2, max_queue=100)
    s.submit("busy", key="A", lane="z")
    await in_model(model)
    commons = [s.submit(f"a{i}", key="A", lane="http") for i in range(6)]
    rare = s.submit("b", key="B", lane="robot")
    model.gate.set()
    await settle(rare)
    assert model.batches.index(["b"]) <= 2
    await asyncio.wait_for(asyncio.gather(*(j.future for j in commons)), BOUND_S)
    await s.stop()


# ----------------------------------------------------------------------------------------------
# failures


async def test_failure_isolation_only_the_culprit_fails(caplog):
    model = FakeModel(poison="bad", hold=True, delay=0.005)
    rec = Recorder()
    s = await make(model, max_batch_size=3, observer=rec)
    jobs = [s.submit(x, key="k") for x in ("ok1", "bad", "ok2")]
    model.gate.set()
    with caplog.at_level(logging.WARNING, logger="app.scheduler"):
        results = await asyncio.wait_for(asyncio.gather(*(j.future for j in jobs), return_exceptions=True), BOUND_S)
    assert results[0] == ("out", "ok1") and results[2] == ("out", "ok2")
    assert isinstance(results[1], RuntimeError) and str(results[1]) == "boom"
    assert model.batches == [["ok1", "bad", "ok2"], ["ok1"], ["bad"], ["ok2"]]  # each rerun alone
    assert [j.state for j in jobs] == ["done", "failed", "done"] and [j.batch_size for j in jobs] == [1, 1, 1]
    assert jobs[0].compute_s >= 0.005 and jobs[1].compute_s == 0.0
    assert rec.failures == [3, 1] and rec.sizes == [1, 1] and all(c >= 0.005 for c in rec.compute)
    assert all(name.startswith("silica-model") for name in model.threads)  # the reruns too
    msgs = [(r.levelno, r.getMessage(), r.exc_info is not None) for r in caplog.records]
    assert (logging.WARNING, "a batch of 3 failed (RuntimeError: boom); rerunning its frames one by one", False) in msgs
    assert (logging.ERROR, "a frame failed alone too: RuntimeError: boom", True) in msgs
    # the worker carries on
    assert await settle(s.submit("after", key="k")) == ("out", "after")
    await s.stop()


async def test_failure_without_isolation_fails_the_batch_and_worker_carries_on(caplog):
    model = FakeModel(poison="bad", hold=True)
    rec = Recorder()
    s = await make(model, max_batch_size=3, isolate_failures=False, observer=rec)
    jobs = [s.submit(x, key="k") for x in ("ok1", "bad", "ok2")]
    model.gate.set()
    with caplog.at_level(logging.ERROR, logger="app.scheduler"):
        results = await asyncio.wait_for(asyncio.gather(*(j.future for j in jobs), return_exceptions=True), BOUND_S)
    assert all(isinstance(r, RuntimeError) for r in results)
    assert [j.state for j in jobs] == ["failed"] * 3 and all(j.compute_s == 0.0 for j in jobs)
    assert all(isinstance(j.finished, float) and j.finished >= j.started for j in jobs)
    assert rec.failures == [3] and rec.sizes == [] and model.batches == [["ok1", "bad", "ok2"]]
    assert [(r.getMessage(), r.exc_info is not None) for r in caplog.records] == [
        ("a batch of 3 failed: RuntimeError: boom", True)]
    assert await settle(s.submit("after", key="k")) == ("out", "after")
    await s.stop()


async def test_a_failed_batch_of_two_is_rerun_frame_by_frame():
    model = FakeModel(poison="bad", hold=True)
    s = await make(model, max_batch_size=2)
    ok, bad = s.submit("ok", key="k"), s.submit("bad", key="k")
    model.gate.set()
    assert await settle(ok) == ("out", "ok")
    with pytest.raises(RuntimeError):
        await settle(bad)
    assert model.batches == [["ok", "bad"], ["ok"], ["bad"]]
    await s.stop()


async def test_a_single_frame_that_fails_is_not_rerun():
    model = FakeModel(fail_always=True)
    rec = Recorder()
    s = await make(model, max_batch_size=4, observer=rec)
    with pytest.raises(RuntimeError, match="^boom$"):
        await settle(s.submit("bad", key="k"))
    assert model.batches == [["bad"]] and rec.failures == [1]
    await s.stop()


async def test_wrong_result_count_is_a_failure():
    s = await make(lambda _items: [], max_batch_size=2, isolate_failures=False)
    with pytest.raises(RuntimeError, match=r"^run_batch returned 0 results for 1 items$"):
        await settle(s.submit(1, key="k"))
    await s.stop()


async def test_an_observer_that_raises_does_not_kill_the_worker(caplog):
    class Broken(SchedulerObserver):
        def on_start(self, queue_s):  # noqa: ARG002 (the observer protocol)
            raise ValueError("metrics are down")

    model = FakeModel()
    s = await make(model, max_batch_size=1, observer=Broken())
    with caplog.at_level(logging.ERROR, logger="app.scheduler"):
        s.submit("lost", key="k")
        await until(lambda: any(r.getMessage() == "batch worker error" for r in caplog.records), "the error logged")
    assert [r.exc_info[0] for r in caplog.records if r.getMessage() == "batch worker error"] == [ValueError]
    assert s.running == 0 and await s.wait_idle(BOUND_S)  # nothing left marked as running
    s.observer = SchedulerObserver()
    assert await settle(s.submit("next", key="k")) == ("out", "next")
    await s.stop()


# ----------------------------------------------------------------------------------------------
# drain and stop


async def test_drain_finishes_queued_work_then_refuses_new():
    model = FakeModel(delay=0.02)
    rec = Recorder()
    s = await make(model, max_batch_size=1, observer=rec)
    jobs = [s.submit(i, key="k") for i in range(4)]
    s.close()
    assert s.accepting is False
    with pytest.raises(ShuttingDown, match=r"^the service is shutting down and takes no new work$"):
        s.submit(99, key="k")
    assert rec.rejects == ["shutting_down"]
    assert await s.wait_idle(BOUND_S)
    assert [j.future.result() for j in jobs] == [("out", i) for i in range(4)]
    await s.stop()


async def test_stop_answers_whatever_is_left():
    model = FakeModel(hold=True)
    rec = Recorder()
    s = await make(model, max_batch_size=1, observer=rec)
    jobs = [s.submit(i, key="k") for i in range(3)]
    await in_model(model)
    assert not await s.wait_idle(0.05)  # the model holds a batch: never idle
    await asyncio.wait_for(s.stop(), BOUND_S)
    assert model.finished == 0  # stop did not wait for the model thread
    with pytest.raises(ShuttingDown, match=r"^the service shut down while this frame was computed$"):
        await settle(jobs[0])
    for j in jobs[1:]:
        with pytest.raises(ShuttingDown, match=r"^the service is shutting down$"):
            await settle(j)
        assert j.state == "shutting_down" and isinstance(j.finished, float)
    assert rec.drops == ["shutting_down", "shutting_down"] and s.accepting is False
    model.gate.set()


async def test_stop_twice_is_harmless():
    s = await make(FakeModel())
    assert await settle(s.submit(1, key="k")) == ("out", 1)
    await s.stop()
    await s.stop()  # e.g. a drain, then the lifespan's end
    assert s.accepting is False


async def test_stop_of_a_scheduler_that_never_started_answers_its_queue():
    s = BatchScheduler(FakeModel())
    job = s.submit("early", key="k")
    await s.stop()
    with pytest.raises(ShuttingDown):
        await settle(job)
    assert job.state == "shutting_down" and job.finished is None  # no loop time without a start


# ----------------------------------------------------------------------------------------------
# timings


async def test_timings_are_recorded():
    model = FakeModel(delay=0.03)
    rec = Recorder()
    s = await make(model, max_batch_size=2, observer=rec)
    t0 = time.perf_counter()
    a, b = s.submit(1, key="k"), s.submit(2, key="k")
    await asyncio.wait_for(asyncio.gather(a.future, b.future), BOUND_S)
    elapsed = time.perf_counter() - t0
    assert 0.03 <= a.compute_s <= elapsed and a.compute_s == b.compute_s and a.batch_size == 2
    assert rec.sizes == [2] and rec.compute == [a.compute_s] and len(rec.starts) == 2
    assert a.enqueued <= a.started <= a.finished and a.queue_s == a.started - a.enqueued
    assert 0 <= a.queue_s <= elapsed and rec.starts[0] == a.queue_s
    await s.stop()


async def test_queue_s_grows_while_queued():
    model = FakeModel(hold=True)
    s = await make(model, max_batch_size=1)
    s.submit("busy", key="k")
    await in_model(model)
    job = s.submit("waiting", key="k")
    q1 = job.queue_s
    await asyncio.sleep(0.01)  # time passes (what is measured), nothing is synchronised on it
    assert job.started is None and 0 <= q1 < job.queue_s
    model.gate.set()
    await settle(job)
    assert job.queue_s == job.started - job.enqueued
    await s.stop()
