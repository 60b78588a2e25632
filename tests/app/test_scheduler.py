"""The batch scheduler as a unit: a fake model, a plain queue, no HTTP."""

from __future__ import annotations

import asyncio
import threading
import time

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


class FakeModel:
    """Records batches; results are ``("out", item)``; optional per-call delay and poison item."""

    def __init__(self, delay: float = 0.0, poison=None, fail_always: bool = False):
        self.delay = delay
        self.poison = poison
        self.fail_always = fail_always
        self.batches: list[list] = []
        self.threads: set[str] = set()
        self.gate = threading.Event()
        self.gate.set()

    def __call__(self, items):
        self.threads.add(threading.current_thread().name)
        self.gate.wait(5)
        self.batches.append(list(items))
        if self.delay:
            time.sleep(self.delay)
        if self.fail_always or (self.poison is not None and self.poison in items):
            raise RuntimeError("boom")
        return [("out", it) for it in items]


class Recorder(SchedulerObserver):
    def __init__(self):
        self.drops: list[str] = []
        self.rejects: list[str] = []
        self.sizes: list[int] = []
        self.failures = 0

    def on_drop(self, reason):
        self.drops.append(reason)

    def on_reject(self, reason):
        self.rejects.append(reason)

    def on_batch(self, size, compute_s):  # noqa: ARG002 (the observer protocol)
        self.sizes.append(size)

    def on_failure(self, size):  # noqa: ARG002 (the observer protocol)
        self.failures += 1


async def make(model, **kw) -> BatchScheduler:
    kw.setdefault("max_batch_delay_s", 0.0)
    s = BatchScheduler(model, **kw)
    await s.start()
    return s


async def test_fifo_order_and_results():
    model = FakeModel()
    s = await make(model, max_batch_size=1)
    jobs = [s.submit(i, key="k") for i in range(5)]
    assert [await j.future for j in jobs] == [("out", i) for i in range(5)]
    assert model.batches == [[0], [1], [2], [3], [4]]
    assert all(j.state == "done" and j.batch_size == 1 for j in jobs)
    await s.stop()


async def test_model_runs_in_one_dedicated_thread():
    model = FakeModel()
    s = await make(model, max_batch_size=2)
    await asyncio.gather(*(s.submit(i, key="k").future for i in range(6)))
    assert len(model.threads) == 1 and next(iter(model.threads)).startswith("silica-model")
    await s.stop()


async def test_batches_up_to_max_and_waits_for_mates():
    model = FakeModel()
    s = await make(model, max_batch_size=3, max_batch_delay_s=0.05)
    jobs = [s.submit(i, key="k") for i in range(7)]
    await asyncio.gather(*(j.future for j in jobs))
    assert model.batches == [[0, 1, 2], [3, 4, 5], [6]]
    # the delay lets a late mate join the batch
    a = s.submit("a", key="k")
    await asyncio.sleep(0.01)
    b = s.submit("b", key="k")
    await asyncio.gather(a.future, b.future)
    assert model.batches[-1] == ["a", "b"]
    await s.stop()


async def test_batch_delay_is_bounded():
    model = FakeModel()
    s = await make(model, max_batch_size=8, max_batch_delay_s=0.05)
    t0 = time.perf_counter()
    await s.submit(1, key="k").future
    assert time.perf_counter() - t0 < 0.5
    await s.stop()


async def test_groups_by_key():
    model = FakeModel()
    model.gate.clear()  # hold the worker so everything queues up first
    s = await make(model, max_batch_size=4)
    first = s.submit("x", key="A")
    await asyncio.sleep(0.02)
    jobs = [s.submit(f"{k}{i}", key=k) for i, k in enumerate("ABABAB")]
    model.gate.set()
    await asyncio.gather(first.future, *(j.future for j in jobs))
    assert model.batches == [["x"], ["A0", "A2", "A4"], ["B1", "B3", "B5"]]
    await s.stop()


async def test_queue_full_rejects_at_once():
    model = FakeModel()
    model.gate.clear()
    rec = Recorder()
    s = await make(model, max_batch_size=1, max_queue=2, observer=rec)
    running = s.submit(0, key="k")
    await asyncio.sleep(0.02)  # 0 is in the model now
    s.submit(1, key="k")
    s.submit(2, key="k")
    with pytest.raises(QueueFull):
        s.submit(3, key="k")
    assert rec.rejects == ["queue_full"] and s.depth == 2
    model.gate.set()
    assert await running.future == ("out", 0)
    await s.stop()


async def test_deadline_expires_queued_job_without_computing_it():
    model = FakeModel()
    model.gate.clear()
    rec = Recorder()
    s = await make(model, max_batch_size=1, observer=rec)
    first = s.submit("slow", key="k")
    await asyncio.sleep(0.02)
    late = s.submit("late", key="k", timeout=0.05)
    t0 = time.perf_counter()
    with pytest.raises(DeadlineExceeded):
        await late.future
    assert time.perf_counter() - t0 < 0.5  # answered at its deadline, not when the model frees up
    assert late.state == "expired" and "expired" in rec.drops
    model.gate.set()
    await first.future
    await asyncio.sleep(0.05)
    assert ["late"] not in model.batches
    with pytest.raises(DeadlineExceeded):
        s.submit("past", key="k", timeout=-1)
    await s.stop()


async def test_cancel_and_waiter_cancellation_drop_queued_jobs():
    model = FakeModel()
    model.gate.clear()
    rec = Recorder()
    s = await make(model, max_batch_size=1, observer=rec)
    first = s.submit("first", key="k")
    await asyncio.sleep(0.02)
    a = s.submit("a", key="k")
    b = s.submit("b", key="k")
    assert s.cancel(a)
    with pytest.raises(Cancelled):
        await a.future

    async def waiter():
        return await b.future

    t = asyncio.create_task(waiter())
    await asyncio.sleep(0.01)
    t.cancel()  # e.g. the HTTP client disconnected
    await asyncio.sleep(0.01)
    assert b.state == "cancelled" and s.depth == 0
    model.gate.set()
    await first.future
    await asyncio.sleep(0.05)
    assert model.batches == [["first"]]
    assert rec.drops.count("cancelled") == 2
    assert not s.cancel(first)  # not queued any more
    await s.stop()


async def test_latest_wins_supersedes_queued_frame_of_same_lane():
    model = FakeModel()
    model.gate.clear()
    rec = Recorder()
    s = await make(model, max_batch_size=4, observer=rec)
    busy = s.submit("busy", key="k", lane="other")
    await asyncio.sleep(0.02)
    f1 = s.submit("f1", key="k", lane="robot", latest_wins=True)
    f2 = s.submit("f2", key="k", lane="robot", latest_wins=True)
    f3 = s.submit("f3", key="k", lane="robot", latest_wins=True)
    for f in (f1, f2):
        with pytest.raises(Superseded):
            await f.future
    assert s.depth == 1 and rec.drops.count("superseded") == 2
    model.gate.set()
    assert await f3.future == ("out", "f3")
    await busy.future
    assert model.batches == [["busy"], ["f3"]]
    await s.stop()


async def test_latest_wins_never_replaces_a_running_frame():
    model = FakeModel()
    model.gate.clear()
    s = await make(model, max_batch_size=1)
    f1 = s.submit("f1", key="k", lane="robot", latest_wins=True)
    await asyncio.sleep(0.02)  # f1 is in the model
    f2 = s.submit("f2", key="k", lane="robot", latest_wins=True)
    model.gate.set()
    assert await f1.future == ("out", "f1")
    assert await f2.future == ("out", "f2")
    await s.stop()


async def test_latest_wins_is_accepted_when_queue_is_full():
    model = FakeModel()
    model.gate.clear()
    s = await make(model, max_batch_size=1, max_queue=1)
    s.submit("busy", key="k", lane="x")
    await asyncio.sleep(0.02)
    old = s.submit("old", key="k", lane="robot", latest_wins=True)
    new = s.submit("new", key="k", lane="robot", latest_wins=True)  # replaces, does not grow the queue
    with pytest.raises(Superseded):
        await old.future
    model.gate.set()
    assert await new.future == ("out", "new")
    await s.stop()


async def test_fairness_round_robin_across_lanes():
    model = FakeModel()
    model.gate.clear()
    s = await make(model, max_batch_size=2, max_queue=100)
    s.submit("busy", key="k", lane="z")
    await asyncio.sleep(0.02)
    greedy = [s.submit(f"g{i}", key="k", lane="greedy") for i in range(6)]
    polite = [s.submit(f"p{i}", key="k", lane="polite") for i in range(2)]
    model.gate.set()
    await asyncio.gather(*(j.future for j in greedy + polite))
    # the polite lane gets a slot in each batch although the greedy one queued first and more
    assert model.batches[1:4] == [["g0", "p0"], ["g1", "p1"], ["g2", "g3"]]
    await s.stop()


async def test_a_superseding_stream_keeps_its_turn():
    """A robot that re-sends faster than the model runs must not lose its place to slower streams."""
    model = FakeModel()
    model.gate.clear()
    s = await make(model, max_batch_size=1)
    s.submit("busy", key="k", lane="z")
    await asyncio.sleep(0.02)
    a1 = s.submit("a1", key="k", lane="A", latest_wins=True)
    b1 = s.submit("b1", key="k", lane="B", latest_wins=True)
    c1 = s.submit("c1", key="k", lane="C", latest_wins=True)
    a2 = s.submit("a2", key="k", lane="A", latest_wins=True)  # replaces a1 in place
    assert s.cancel_lane("A", "superseded") == 1  # what a new arrival does before it is decoded
    a3 = s.submit("a3", key="k", lane="A", latest_wins=True)
    model.gate.set()
    await asyncio.gather(b1.future, c1.future, a3.future)
    for old in (a1, a2):
        with pytest.raises(Superseded):
            await old.future
    assert model.batches[1:] == [["a3"], ["b1"], ["c1"]]
    s.cancel_lane("A")  # a closed stream is forgotten
    assert "A" not in s._lanes
    await s.stop()


async def test_fairness_many_streams_none_starves():
    """More streams than batch slots, each always re-sending: every stream still gets computed."""
    model = FakeModel(delay=0.005)
    s = await make(model, max_batch_size=2, max_queue=100)
    counts = {f"s{i}": 0 for i in range(5)}
    stop = asyncio.Event()

    async def stream(lane):
        while not stop.is_set():
            job = s.submit(lane, key="k", lane=lane, latest_wins=True)
            try:
                await job.future
                counts[lane] += 1
            except Superseded:
                pass

    tasks = [asyncio.create_task(stream(lane)) for lane in counts]
    await asyncio.sleep(0.6)
    stop.set()
    await asyncio.gather(*tasks)
    assert min(counts.values()) >= 0.5 * max(counts.values()) and min(counts.values()) > 3, counts
    await s.stop()


async def test_rare_key_is_not_starved():
    model = FakeModel()
    model.gate.clear()
    s = await make(model, max_batch_size=2, max_queue=100)
    s.submit("busy", key="A", lane="z")
    await asyncio.sleep(0.02)
    commons = [s.submit(f"a{i}", key="A", lane="http") for i in range(6)]
    rare = s.submit("b", key="B", lane="robot")
    model.gate.set()
    await rare.future
    assert model.batches.index(["b"]) <= 2
    await asyncio.gather(*(j.future for j in commons))
    await s.stop()


async def test_failure_isolation_only_the_culprit_fails():
    model = FakeModel(poison="bad")
    rec = Recorder()
    model.gate.clear()
    s = await make(model, max_batch_size=3, observer=rec)
    jobs = [s.submit(x, key="k") for x in ("ok1", "bad", "ok2")]
    model.gate.set()
    results = await asyncio.gather(*(j.future for j in jobs), return_exceptions=True)
    assert results[0] == ("out", "ok1") and results[2] == ("out", "ok2")
    assert isinstance(results[1], RuntimeError)
    # the worker carries on
    assert await s.submit("after", key="k").future == ("out", "after")
    assert rec.failures >= 2
    await s.stop()


async def test_failure_without_isolation_fails_the_batch_and_worker_carries_on():
    model = FakeModel(poison="bad")
    model.gate.clear()
    s = await make(model, max_batch_size=3, isolate_failures=False)
    jobs = [s.submit(x, key="k") for x in ("ok1", "bad", "ok2")]
    model.gate.set()
    results = await asyncio.gather(*(j.future for j in jobs), return_exceptions=True)
    assert all(isinstance(r, RuntimeError) for r in results)
    assert await s.submit("after", key="k").future == ("out", "after")
    await s.stop()


async def test_wrong_result_count_is_a_failure():
    s = await make(lambda _items: [], max_batch_size=2, isolate_failures=False)
    with pytest.raises(RuntimeError, match="results"):
        await s.submit(1, key="k").future
    await s.stop()


async def test_drain_finishes_queued_work_then_refuses_new():
    model = FakeModel(delay=0.02)
    s = await make(model, max_batch_size=1)
    jobs = [s.submit(i, key="k") for i in range(4)]
    s.close()
    with pytest.raises(ShuttingDown):
        s.submit(99, key="k")
    assert await s.wait_idle(5)
    assert [j.future.result() for j in jobs] == [("out", i) for i in range(4)]
    await s.stop()


async def test_stop_answers_whatever_is_left():
    model = FakeModel()
    model.gate.clear()
    s = await make(model, max_batch_size=1)
    jobs = [s.submit(i, key="k") for i in range(3)]
    await asyncio.sleep(0.02)
    assert not await s.wait_idle(0.05)
    await s.stop()
    model.gate.set()
    for j in jobs:
        with pytest.raises(ShuttingDown):
            await j.future


async def test_timings_are_recorded():
    model = FakeModel(delay=0.03)
    s = await make(model, max_batch_size=2)
    a, b = s.submit(1, key="k"), s.submit(2, key="k")
    await asyncio.gather(a.future, b.future)
    assert a.compute_s >= 0.03 and a.batch_size == 2 and a.queue_s >= 0
    await s.stop()
