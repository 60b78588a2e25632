"""The scheduler's policy for a device that runs asynchronously (issue 29): batches in flight, the next batch
formed late, the adaptive delay, the queue bounded by model time; and its invariants under the simulated
device of bench/simdevice.py. The invariants of tests/app/test_scheduler.py hold with one batch in flight
(the default); here they are checked with two.

As there, no test sleeps to let something happen except where time is what is tested (the delay, the
moment the next batch is formed), and those leave margins of several times the effect."""

from __future__ import annotations

import asyncio
import importlib.util
import random
import sys
import threading
import time
from pathlib import Path

import pytest
from test_scheduler import BOUND_S, FakeModel, in_model, make, settle

from app.scheduler import DeadlineExceeded, QueueFull, SchedulerError, ShuttingDown, StepTimes, Superseded

REPO = Path(__file__).resolve().parents[2]


class Device(FakeModel):
    """A FakeModel that counts how many calls are inside it at once."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.inside = self.most_inside = 0
        self._lock = threading.Lock()

    def __call__(self, items):
        with self._lock:
            self.inside += 1
            self.most_inside = max(self.most_inside, self.inside)
        try:
            return super().__call__(items)
        finally:
            with self._lock:
                self.inside -= 1


@pytest.mark.parametrize("in_flight", [1, 2, 3])
async def test_at_most_max_in_flight_batches_are_in_the_model(in_flight):
    model = Device(hold=True)
    s = await make(model, max_batch_size=1, max_in_flight=in_flight)
    jobs = [s.submit(i, key="k") for i in range(5)]
    await in_model(model, in_flight)
    await asyncio.sleep(0.05)  # nothing more goes in while they run
    assert model.started == in_flight and s.running == in_flight and s.depth == 5 - in_flight
    model.gate.set()
    assert [await settle(j) for j in jobs] == [("out", i) for i in range(5)]
    assert model.most_inside == in_flight and len(model.threads) == in_flight
    await s.stop()


async def test_stop_answers_the_frames_of_every_batch_in_the_model():
    model = Device(hold=True)
    s = await make(model, max_batch_size=2, max_in_flight=2)
    jobs = [s.submit(i, key="k") for i in range(5)]
    await in_model(model, 2)
    await s.stop()
    for j in jobs:
        with pytest.raises(ShuttingDown):
            await settle(j)
    model.gate.set()


async def test_latest_wins_never_replaces_a_frame_in_either_batch():
    model = Device(hold=True)
    s = await make(model, max_batch_size=1, max_in_flight=2)
    a = s.submit("a", key="k", lane="cam", latest_wins=True)
    await in_model(model, 1)
    b = s.submit("b", key="k", lane="cam", latest_wins=True)
    await in_model(model, 2)
    c = s.submit("c", key="k", lane="cam", latest_wins=True)
    d = s.submit("d", key="k", lane="cam", latest_wins=True)  # supersedes c, queued
    model.gate.set()
    assert await settle(a) == ("out", "a") and await settle(b) == ("out", "b") and await settle(d) == ("out", "d")
    with pytest.raises(Superseded):
        await settle(c)
    await s.stop()


async def test_a_failing_batch_leaves_the_other_batch_in_flight_alone():
    model = Device(poison="bad", hold=True)
    s = await make(model, max_batch_size=2, max_in_flight=2)
    jobs = [s.submit(x, key="k") for x in ("a", "bad", "c", "d")]
    await in_model(model, 2)
    model.gate.set()
    assert await settle(jobs[0]) == ("out", "a")
    with pytest.raises(RuntimeError, match="boom"):
        await settle(jobs[1])
    assert [await settle(j) for j in jobs[2:]] == [("out", "c"), ("out", "d")]
    await s.stop()


async def test_deadlines_and_cancellation_still_hold_for_queued_frames():
    model = Device(hold=True)
    s = await make(model, max_batch_size=1, max_in_flight=2)
    running = [s.submit(i, key="k") for i in range(2)]
    await in_model(model, 2)
    late = s.submit("late", key="k", timeout=0.05)
    gone = s.submit("gone", key="k")
    gone.future.cancel()
    with pytest.raises(DeadlineExceeded):
        await settle(late)
    model.gate.set()
    assert [await settle(j) for j in running] == [("out", 0), ("out", 1)]
    assert await s.wait_idle(BOUND_S)
    assert sorted(model.batches) == [[0], [1]]  # neither queued frame was computed
    await s.stop()


async def test_the_next_batch_is_formed_late_and_takes_the_frames_that_arrive_while_one_runs():
    model = Device(delay=0.4)
    s = await make(model, max_batch_size=4, max_in_flight=2)
    await settle(s.submit("warm", key="k"))  # the scheduler learns how long a batch takes
    assert s.step_times.estimate("k", 1) == pytest.approx(0.4, abs=0.3)
    x = s.submit("x", key="k")  # the model is idle: it goes at once
    await in_model(model, 2)
    later = []
    for name in ("y", "z", "w"):  # each would go alone at once if the next batch were formed greedily
        await asyncio.sleep(0.04)
        later.append(s.submit(name, key="k"))
    assert await settle(x) == ("out", "x")
    assert [await settle(j) for j in later] == [("out", n) for n in ("y", "z", "w")]
    assert model.batches[1:] == [["x"], ["y", "z", "w"]]
    await s.stop()


async def test_without_an_estimate_the_next_batch_is_handed_over_at_once():
    model = Device(hold=True)
    s = await make(model, max_batch_size=4, max_in_flight=2)
    s.submit("x", key="k")
    await in_model(model, 1)
    s.submit("y", key="k")  # nothing measured yet: better too early than a device left waiting
    await in_model(model, 2)
    model.gate.set()
    assert await s.wait_idle(BOUND_S)
    assert sorted(model.batches) == [["x"], ["y"]]  # two batches of one (the threads race to record them)
    await s.stop()


async def test_the_adaptive_delay_lets_a_lone_frame_go_at_once():
    delay = 0.2
    s = await make(Device(), max_batch_size=4, max_batch_delay_s=delay, adaptive_delay=True)
    waits = []
    for i in range(6):  # frames a quarter of a second apart: no batch mate ever comes within the delay
        job = s.submit(i, key="k")
        await settle(job)
        waits.append(job.queue_s)
        await asyncio.sleep(0.25)
    assert waits[0] >= delay * 0.9  # a shape never seen waits for mates
    assert waits[-1] < delay / 2  # once its frames come alone, a lone frame goes at once
    await s.stop()


async def test_the_fixed_delay_makes_a_lone_frame_wait_it():
    delay = 0.15
    s = await make(Device(), max_batch_size=4, max_batch_delay_s=delay)
    job = s.submit("alone", key="k")
    await settle(job)
    assert job.queue_s >= delay * 0.9
    await s.stop()


async def test_the_adaptive_delay_still_batches_a_burst_and_a_new_shape_waits_for_mates():
    model = Device()
    s = await make(model, max_batch_size=4, max_batch_delay_s=0.3, adaptive_delay=True)
    jobs = [s.submit(i, key="new") for i in range(3)]  # a shape never seen: its first frame waits for mates
    assert [await settle(j) for j in jobs] == [("out", i) for i in range(3)]
    assert model.batches == [[0, 1, 2]]
    await s.stop()


def test_step_times_average_and_estimate_unseen_sizes():
    t = StepTimes()
    assert t.estimate("k", 1) is None
    t.record("k", 2, 0.10)
    assert t.estimate("k", 2) == 0.10 and t.estimate("k", 4) == pytest.approx(0.20)  # proportional from one size
    t.record("k", 4, 0.16)
    assert t.estimate("k", 3) == pytest.approx(0.13)  # between two sizes
    assert t.estimate("k", 8) == pytest.approx(0.28)  # beyond: the last segment's slope
    assert t.estimate("k", 1) == pytest.approx(0.07)
    t.record("k", 2, 0.20)  # the second of a size replaces the first (on a GPU: the kernels' set-up call)
    assert t.estimate("k", 2) == pytest.approx(0.20)
    t.record("k", 2, 0.10)  # then an average
    assert t.estimate("k", 2) == pytest.approx(0.20 - StepTimes.WEIGHT * 0.10)
    assert t.estimate("other", 2) is None


def test_a_shapes_slow_first_call_does_not_stay_in_its_estimate():
    t = StepTimes()
    t.record("k", 4, 2.0)  # the first call of the shape: kernels set up, several times the usual time
    for _ in range(3):
        t.record("k", 4, 0.2)
    assert t.estimate("k", 4) == pytest.approx(0.2)


class SerialDevice(FakeModel):
    """A device that runs one call at a time (a second call waits for the first, as a GPU stream does)."""

    def __init__(self, step_s: float):
        super().__init__()
        self.step_s, self._device = step_s, threading.Lock()

    def __call__(self, items):
        with self._device:
            time.sleep(self.step_s)
            return super().__call__(items)


async def test_with_batches_in_flight_the_wait_for_the_device_is_queue_time_not_compute():
    """A batch handed over while another holds the device waits behind it: that is queue time. Timed from the
    hand-over, its compute read twice the device's step at saturation and its queue time too little."""
    step = 0.1
    s = await make(SerialDevice(step), max_batch_size=2, max_queue=64, max_in_flight=2)
    jobs = [s.submit(i, key="k") for i in range(8)]
    await asyncio.gather(*(j.future for j in jobs))
    firsts = jobs[::2]  # one job of each batch of 2, in order
    assert [j.compute_s for j in firsts] == pytest.approx([step] * 4, abs=0.04)
    assert [j.queue_s for j in firsts] == pytest.approx([0.0, step, 2 * step, 3 * step], abs=0.04)
    await s.stop()


async def test_stop_in_the_turn_batches_are_handed_over_leaves_the_scheduler_idle():
    """stop() scheduled in the same turn of the loop as the hand-over of two batches cancels their tasks before
    their first step, so their own cleanup never ran: `running` stayed up and wait_idle() never returned."""
    model = FakeModel(hold=True)
    s = await make(model, max_batch_size=1, max_queue=64, max_in_flight=2)
    await asyncio.sleep(0)
    jobs = [s.submit(i, key="k") for i in range(2)]
    stopper = asyncio.create_task(s.stop())
    await asyncio.sleep(0.05)
    model.gate.set()
    await stopper
    assert all(isinstance(j.future.exception(), ShuttingDown) for j in jobs)
    assert s.running == 0 and await s.wait_idle(0.5)


async def test_the_queue_can_be_bounded_by_model_time():
    model = Device(delay=0.1)
    s = await make(model, max_batch_size=2, max_queue=64, max_queue_s=0.25)
    assert s.queued_model_s() == 0.0
    for i in range(8):  # nothing measured yet: only the count bounds the queue
        s.submit(i, key="fresh")
    assert s.depth >= 6
    assert await s.wait_idle(BOUND_S)
    per_batch = s.step_times.estimate("fresh", 2)
    assert per_batch == pytest.approx(0.1, abs=0.1)
    model.gate.clear()
    held = s.submit("held", key="fresh")
    await in_model(model, model.started + 1)  # one batch inside the model: not counted as queued
    jobs, refused = [], None
    for i in range(20):
        try:
            jobs.append(s.submit(i, key="fresh"))
        except QueueFull as exc:
            refused = exc
            break
    assert refused is not None and "busy for over 250 ms" in str(refused)
    queued = s.queued_model_s()
    assert queued >= 0.25 and len(jobs) == s.depth < 20
    assert s.full
    model.gate.set()
    assert await settle(held) == ("out", "held")
    for j in jobs:
        await settle(j)
    assert not s.full
    await s.stop()


# ----------------------------------------------------------------------------------------------
# under the simulated device


def _simdevice():
    spec = importlib.util.spec_from_file_location("simdevice_bench", REPO / "bench" / "simdevice.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


SIZES = {"small": (64, 64), "large": (128, 128)}


async def _random_workload(in_flight: int, seed: int):
    sim = _simdevice()

    class Curve(sim.Curve):
        name = "test"

        def seconds(self, batch, size):
            return (0.004 if size == SIZES["small"] else 0.008) + 0.002 * batch

    dev = sim.SimDevice(Curve())
    inside, most = [0], [0]
    lock = threading.Lock()

    def run_batch(items):
        with lock:
            inside[0] += 1
            most[0] = max(most[0], inside[0])
        try:
            keys = {k for k, _ in items}
            assert len(keys) == 1, keys
            dev.run(len(items), SIZES[keys.pop()])
            return [("out", it) for it in items]
        finally:
            with lock:
                inside[0] -= 1

    s = await make(run_batch, max_batch_size=4, max_batch_delay_s=0.002, max_in_flight=in_flight,
                   adaptive_delay=True, max_queue=32)
    rng = random.Random(seed)
    jobs, refused = [], 0
    for i in range(300):
        key = "small" if rng.random() < 0.7 else "large"
        lane = f"lane{rng.randrange(6)}"
        try:
            job = s.submit((key, i), key=key, lane=lane, latest_wins=rng.random() < 0.2,
                           timeout=rng.choice([0.02, 0.5, 5.0]))
        except QueueFull:
            refused += 1
            continue
        jobs.append(job)
        if rng.random() < 0.05:
            s.cancel(job)
        if rng.random() < 0.3:
            await asyncio.sleep(rng.random() * 0.004)
    outcomes = []
    for job in jobs:
        try:
            outcomes.append(("done", await settle(job)))
        except SchedulerError as exc:
            outcomes.append((exc.code, None))
    assert await s.wait_idle(BOUND_S)
    await s.stop()
    return s, dev, jobs, outcomes, most[0], refused


@pytest.mark.parametrize("in_flight", [1, 2])
async def test_the_invariants_hold_under_the_simulated_device(in_flight):
    s, dev, jobs, outcomes, most, refused = await _random_workload(in_flight, seed=in_flight)
    assert most <= in_flight
    steps = dev.steps
    for a, b in zip(steps, steps[1:]):  # one step at a time, each for exactly its curve's time
        assert b.start >= a.end
    for st in steps:
        assert st.end - st.start == pytest.approx((0.004 if st.size == SIZES["small"] else 0.008) + 0.002 * st.batch)
        assert 1 <= st.batch <= 4
    done = [j for j, (kind, _) in zip(jobs, outcomes) if kind == "done"]
    for j, (kind, value) in zip(jobs, outcomes):
        if kind == "done":
            assert value == ("out", j.item) and j.state == "done"
        else:  # never computed
            assert kind in ("superseded", "deadline_exceeded", "cancelled") and j.started is None
    assert sum(st.batch for st in steps) == len(done)  # every computed frame was answered, once
    kinds = {kind for kind, _ in outcomes}
    assert len(done) >= 30 and {"done", "superseded"} <= kinds, (len(done), kinds, refused)
    if in_flight == 1:  # the next batch is handed over only after the one before has come back
        assert all(b.start > a.end for a, b in zip(steps, steps[1:]))
    else:  # handed over while one runs: at saturation the next step starts the moment the previous ends
        assert sum(b.start == a.end for a, b in zip(steps, steps[1:])) >= 5


async def test_two_batches_in_flight_keep_the_simulated_device_busy_where_one_leaves_it_waiting():
    """The host's part of a step (here 15 ms of staging in the model's thread before a 30 ms step) leaves the
    device idle between steps with one batch in flight; with two, the next is staged while one runs."""
    sim = _simdevice()

    class Curve(sim.Curve):
        name = "test"

        def seconds(self, batch, size):  # noqa: ARG002
            return 0.030

    busy = {}
    for in_flight in (1, 2):
        dev = sim.SimDevice(Curve())

        def run_batch(items, dev=dev):
            time.sleep(0.015)  # staging the batch (GIL free, like a copy)
            dev.run(len(items), "k")
            return items

        s = await make(run_batch, max_batch_size=1, max_in_flight=in_flight)
        jobs = [s.submit(i, key="k") for i in range(16)]
        for j in jobs:
            await settle(j)
        await s.stop()
        st = dev.stats(dev.steps[0].start, dev.steps[-1].end)
        busy[in_flight] = st["device_busy"]
    assert busy[1] < 0.8 and busy[2] > busy[1]
    assert busy[2] > 0.9


@pytest.mark.parametrize("adaptive", [False, True])
async def test_a_lone_frame_under_the_simulated_device_waits_no_longer_than_the_delay(adaptive):
    """A lone frame (nothing else queued or in the model) is handed to the device after at most the batch delay,
    with two batches in flight too: the wait is read off the device's own record of the hand-over
    (``entered``) against the submit time, not timed around the call. The slack (half the delay) is for a loaded
    machine's late timer; the aim of bench/simgpu.py (delay + 1 ms) is measured there, not here."""
    sim = _simdevice()

    class Curve(sim.Curve):
        name = "test"

        def seconds(self, batch, size):  # noqa: ARG002
            return 0.005 * batch

    dev = sim.SimDevice(Curve())
    delay = 0.1

    def run_batch(items):
        dev.run(len(items), "k", entered=time.monotonic())
        return items

    s = await make(run_batch, max_batch_size=4, max_batch_delay_s=delay, max_in_flight=2, adaptive_delay=adaptive)
    waits = []
    for i in range(5):
        t = time.monotonic()
        assert await settle(s.submit(i, key="k")) == i
        waits.append(dev.steps[-1].entered - t)
        await asyncio.sleep(delay * 1.5)  # no mate within the delay
    await s.stop()
    assert [st.batch for st in dev.steps] == [1] * 5
    assert max(waits) <= delay * 1.5, waits
    if adaptive:  # a new shape waits for mates once; then its frames are known to come alone
        assert waits[-1] < delay / 2, waits
    else:
        assert min(waits) >= delay * 0.9, waits
