"""A dynamic batch scheduler in plain asyncio: one worker owns the model.

What it guarantees (each has a unit test in ``tests/app/test_scheduler.py``):

- **Bounded queue.** :meth:`BatchScheduler.submit` raises :class:`QueueFull` at once when
  ``max_queue`` jobs are waiting, or (``max_queue_s``) when the queued jobs are estimated
  (:class:`StepTimes`) to take the model that long: a bound on the wait in seconds, whatever a frame's
  size or the device's speed; nothing is queued that the caller did not hear about.
- **Batches.** The worker takes up to ``max_batch_size`` jobs whose ``key`` (the processed tensor
  shape, ``PreparedImage.batch_key``) matches, waiting at most ``max_batch_delay_s`` after the oldest
  one arrived for batch mates. The model's ``run_batch(items) -> results`` runs in a dedicated
  thread, so the event loop never blocks on it.
- **Batches in flight.** At most ``max_in_flight`` batches are in the model at once (one thread each):
  with 1 the next batch is formed when the model is done; with 2 it is formed and handed over while
  the first runs, so a device that runs its steps asynchronously (a GPU) never waits on the host
  staging a batch, copying one back or the event loop between them (``bench/simgpu.py``).
- **The next batch, formed late.** While a batch is in the model, the next one is formed when a full
  batch of its key is waiting, or when the running one is due to end within :data:`FORM_AHEAD` of its
  time (from :class:`StepTimes`, learned from the batches run so far), so it takes every frame that
  arrives while the device is busy instead of leaving them for the batch after it.
- **Adaptive delay.** With ``adaptive_delay``, the head of a batch waits for mates only while its key's
  arrivals say one is due: at least half of its recent arrivals came within ``max_batch_delay_s`` of the
  one before. A lone frame goes at once; frames that arrive together (a burst, several streams) still
  wait for each other.
- **Lanes and fairness.** Every job belongs to a lane (a stream session's id, or ``"http:<client>"``: one
  lane per API key or address, ``"http"`` for all with ``SILICA_HTTP_FAIRNESS=shared``). Batch slots
  are dealt round-robin, one job per lane per pass, and lanes that got a slot move to the back, so
  no lane can starve another, and a rarely seen key still heads a batch on its lane's turn.
- **Latest wins.** ``submit(..., latest_wins=True)`` replaces the lane's queued job, which is
  answered :class:`Superseded`. A job already in the model is never replaced.
- **Deadlines.** A job still queued at its deadline is answered :class:`DeadlineExceeded` by a
  timer and is never computed.
- **Cancellation.** :meth:`cancel`, :meth:`cancel_lane`, or cancelling the job's future (the
  awaiting task was cancelled, e.g. its client went away) drops a queued job.
- **Failure isolation.** An exception in ``run_batch`` fails only that batch's jobs (with
  ``isolate_failures``, each is first rerun alone, so only the culprit fails); the worker carries on.
- **Drain.** :meth:`close` stops new work (:class:`ShuttingDown`); :meth:`wait_idle` waits until the
  queue is empty and no batch is running; :meth:`stop` answers what is left and ends the worker.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import OrderedDict
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, Hashable, Optional, Sequence

from silica_protocol.errors import SilicaError

log = logging.getLogger("app.scheduler")


# ----------------------------------------------------------------------------------------------
# outcomes other than a result


class SchedulerError(SilicaError):
    """Why a job got no result."""

    code = "scheduler_error"


class QueueFull(SchedulerError):
    code = "queue_full"


class ShuttingDown(SchedulerError):
    code = "shutting_down"


class DeadlineExceeded(SchedulerError):
    code = "deadline_exceeded"


class Cancelled(SchedulerError):
    code = "cancelled"


class Superseded(SchedulerError):
    code = "superseded"


class SchedulerObserver:
    """Hooks for metrics; every method is a no-op here."""

    def on_batch(self, size: int, compute_s: float) -> None: ...

    def on_start(self, queue_s: float) -> None: ...

    def on_drop(self, reason: str) -> None: ...  # expired / cancelled / superseded / shutting_down

    def on_reject(self, reason: str) -> None: ...  # queue_full / shutting_down

    def on_failure(self, size: int) -> None: ...


@dataclass(eq=False)
class Job:
    """One item waiting for (or in) the model. Await :attr:`future` for the model's result."""

    item: Any
    key: Hashable
    lane: Hashable
    deadline: float  # loop.time() units
    future: asyncio.Future
    enqueued: float  # loop.time()
    state: str = "queued"  # queued | running | done | failed | expired | cancelled | superseded | shutting_down
    started: Optional[float] = None
    finished: Optional[float] = None
    batch_size: int = 0
    compute_s: float = 0.0
    _timer: Optional[asyncio.TimerHandle] = field(default=None, repr=False)

    @property
    def queue_s(self) -> float:
        """Seconds from submit to the start of its batch (or to now, while queued)."""
        end = self.started if self.started is not None else asyncio.get_running_loop().time()
        return max(0.0, end - self.enqueued)


@dataclass
class _Arrivals:
    """One key's arrivals, for the adaptive delay: the last one's time and the share of recent ones that came
    within the batch delay of the one before (an exponential average)."""

    last: float
    soon: float = 1.0  # a new key's head waits for mates until its arrivals say none is due


class StepTimes:
    """How long the model takes per key and batch size: an exponential average of each batch's service time
    (from the later of its hand-over and the previous batch's end, to its end), and estimates for sizes not
    seen yet (linear between the nearest seen sizes, proportional from a single one)."""

    WEIGHT = 0.3

    def __init__(self) -> None:
        self._t: dict[Hashable, dict[int, float]] = {}
        self._n: dict[tuple[Hashable, int], int] = {}

    def record(self, key: Hashable, size: int, seconds: float) -> None:
        """A batch's time. The first of each key and size is taken as it is and the second replaces it: on a
        GPU the first call of a shape sets its kernels up and is several times slower than the rest."""
        by = self._t.setdefault(key, {})
        if len(self._t) > ARRIVALS_KEYS:
            gone = next(iter(self._t))
            self._t.pop(gone)
            self._n = {k: v for k, v in self._n.items() if k[0] != gone}
        n = self._n[key, size] = self._n.get((key, size), 0) + 1
        old = by.get(size)
        by[size] = seconds if old is None or n == 2 else old + self.WEIGHT * (seconds - old)

    def estimate(self, key: Hashable, size: int) -> Optional[float]:
        by = self._t.get(key)
        if not by:
            return None
        if size in by:
            return by[size]
        sizes = sorted(by)
        if len(sizes) == 1:
            return by[sizes[0]] * size / sizes[0]
        lo = max((n for n in sizes if n < size), default=None)
        hi = min((n for n in sizes if n > size), default=None)
        if lo is None:
            lo, hi = sizes[0], sizes[1]
        elif hi is None:
            lo, hi = sizes[-2], sizes[-1]
        slope = (by[hi] - by[lo]) / (hi - lo)
        return max(by[lo] * size / lo if slope <= 0 else by[lo] + slope * (size - lo), 0.0)


@dataclass(eq=False)
class _InFlight:
    """A batch handed to the model: when, and when it is expected to end (None: no estimate yet)."""

    key: Hashable
    size: int
    handed: float
    expected_end: Optional[float]


#: with a batch in the model, the next one is formed when the running one is due to end within this share of
#: its time (and at least the batch delay ahead): enough for the host to stage it before the device is free
FORM_AHEAD = 0.25

#: weight of the newest arrival in :attr:`_Arrivals.soon`; keys remembered (the least recent forgotten)
ARRIVALS_WEIGHT, ARRIVALS_KEYS = 0.2, 64


def _timed_call(fn: Callable[[list], Sequence], items: list) -> tuple[Sequence, float]:
    t0 = time.perf_counter()
    out = fn(items)
    return out, time.perf_counter() - t0


class BatchScheduler:
    """See the module docstring. Create inside a running event loop, then ``await start()``."""

    def __init__(
        self,
        run_batch: Callable[[list], Sequence],
        *,
        max_batch_size: int = 4,
        max_batch_delay_s: float = 0.005,
        max_queue: int = 64,
        isolate_failures: bool = True,
        observer: Optional[SchedulerObserver] = None,
        executor: Optional[Executor] = None,
        max_in_flight: int = 1,
        adaptive_delay: bool = False,
        max_queue_s: float = 0.0,
    ):
        if max_batch_size < 1 or max_queue < 1 or max_batch_delay_s < 0:
            raise ValueError("max_batch_size >= 1, max_queue >= 1 and max_batch_delay_s >= 0 are required")
        if max_in_flight < 1 or max_queue_s < 0:
            raise ValueError("max_in_flight >= 1 and max_queue_s >= 0 are required")
        self.run_batch = run_batch
        self.max_batch_size = max_batch_size
        self.max_batch_delay_s = max_batch_delay_s
        self.max_queue = max_queue
        self.max_in_flight = max_in_flight
        self.max_queue_s = max_queue_s
        self.adaptive_delay = adaptive_delay
        self.isolate_failures = isolate_failures
        self.observer = observer or SchedulerObserver()
        self._own_executor = executor is None
        self._executor = executor or ThreadPoolExecutor(max_workers=max_in_flight, thread_name_prefix="silica-model")
        self._lanes: dict[Hashable, list[Job]] = {}  # insertion order = round-robin order
        self._depth = 0
        self._running: list[Job] = []  # the jobs of every batch in the model
        self._batches: set[asyncio.Task] = set()  # batches in the model (max_in_flight > 1: each its task)
        self._arrivals: OrderedDict[Hashable, _Arrivals] = OrderedDict()
        self.step_times = StepTimes()
        self._flight: list[_InFlight] = []  # batches in the model, in the order they were handed over
        self._last_end = float("-inf")
        self._accepting = True
        self._wakeup = asyncio.Event()
        self._idle = asyncio.Event()
        self._idle.set()
        self._worker: Optional[asyncio.Task] = None
        self._loop: Optional[asyncio.AbstractEventLoop] = None
        self.batches = 0  # batches run, for tests and info

    # ------------------------------------------------------------------------------------------
    # state

    @property
    def depth(self) -> int:
        """Jobs waiting (not yet in the model)."""
        return self._depth

    @property
    def running(self) -> int:
        return len(self._running)

    @property
    def accepting(self) -> bool:
        return self._accepting

    @property
    def full(self) -> bool:
        """No room for another job: ``max_queue`` of them wait, or (``max_queue_s``) their work would take the
        model that long."""
        return self._depth >= self.max_queue or self._full_by_time()

    def _full_by_time(self) -> bool:
        if not self.max_queue_s:
            return False
        queued = self.queued_model_s()
        return queued is not None and queued >= self.max_queue_s

    def queued_model_s(self) -> Optional[float]:
        """Estimated seconds of model time the queued jobs take (in batches of ``max_batch_size`` per key); None
        while a queued key has no estimate yet."""
        counts: dict[Hashable, int] = {}
        for queue in self._lanes.values():
            for job in queue:
                counts[job.key] = counts.get(job.key, 0) + 1
        total = 0.0
        for key, n in counts.items():
            full, rest = divmod(n, self.max_batch_size)
            for size, times in ((self.max_batch_size, full), (rest, 1 if rest else 0)):
                if times:
                    est = self.step_times.estimate(key, size)
                    if est is None:
                        return None
                    total += times * est
        return total

    def queued(self, lane: Hashable | None = None) -> list[Job]:
        if lane is not None:
            return list(self._lanes.get(lane, ()))
        return [j for jobs in self._lanes.values() for j in jobs]

    # ------------------------------------------------------------------------------------------
    # life cycle

    async def start(self) -> None:
        if self._worker is None:
            self._loop = asyncio.get_running_loop()
            self._worker = asyncio.create_task(self._run(), name="silica-batch-worker")

    def close(self) -> None:
        """Stop accepting work; queued and running jobs still complete."""
        self._accepting = False
        self._wakeup.set()

    async def wait_idle(self, timeout: float | None = None) -> bool:
        """Wait until nothing is queued or running; False on timeout."""
        try:
            async with asyncio.timeout(timeout):
                while self._depth or self._running:
                    self._idle.clear()
                    await self._idle.wait()
        except TimeoutError:
            return False
        return True

    async def stop(self) -> None:
        """Answer every queued job :class:`ShuttingDown` and end the worker (a running batch's
        thread finishes on its own; its jobs are answered ShuttingDown too)."""
        self.close()
        for job in self.queued():
            self._drop(job, "shutting_down", ShuttingDown("the service is shutting down"))
        for job in list(self._running):
            if not job.future.done():
                job.future.set_exception(ShuttingDown("the service shut down while this frame was computed"))
        tasks = [t for t in (self._worker, *self._batches) if t is not None]
        for task in tasks:
            task.cancel()
        for task in tasks:
            try:
                await task
            except (asyncio.CancelledError, Exception):
                pass
        self._worker = None
        self._batches.clear()
        self._running.clear()  # a batch task cancelled before its first step never ran its own cleanup
        self._flight.clear()
        self._check_idle()
        if self._own_executor:
            self._executor.shutdown(wait=False, cancel_futures=True)

    # ------------------------------------------------------------------------------------------
    # submit / cancel

    def submit(self, item: Any, *, key: Hashable, lane: Hashable = "default", deadline: float | None = None,
               timeout: float | None = None, latest_wins: bool = False) -> Job:
        """Queue ``item``; ``deadline`` is absolute (``loop.time()``), ``timeout`` relative seconds.

        Raises :class:`ShuttingDown`, :class:`QueueFull` or :class:`DeadlineExceeded` at once.
        """
        loop = asyncio.get_running_loop()
        now = loop.time()
        if not self._accepting:
            self.observer.on_reject("shutting_down")
            raise ShuttingDown("the service is shutting down and takes no new work")
        if deadline is None:
            deadline = now + timeout if timeout is not None else float("inf")
        if deadline <= now:
            self.observer.on_drop("expired")
            raise DeadlineExceeded("the deadline passed before the frame was queued")
        queue = self._lanes.get(lane)
        replaced = queue[-1] if (latest_wins and queue) else None
        if replaced is None and self._depth >= self.max_queue:
            self.observer.on_reject("queue_full")
            raise QueueFull(f"the queue is full ({self.max_queue} frames waiting); retry later")
        if replaced is None and self._full_by_time():
            self.observer.on_reject("queue_full")
            raise QueueFull(f"the queue is full (its frames would keep the model busy for over "
                            f"{self.max_queue_s * 1e3:.0f} ms); retry later")
        job = Job(item, key, lane, deadline, loop.create_future(), now)
        if self.adaptive_delay:
            self._arrived(key, now)
        if replaced is not None:  # the lane keeps its place in the round-robin order
            self._drop(replaced, "superseded", Superseded("a newer frame of this stream arrived"), keep_lane=True)
        self._lanes.setdefault(lane, []).append(job)
        self._depth += 1
        self._idle.clear()
        if deadline != float("inf"):
            job._timer = loop.call_at(deadline, self._expire, job)
        job.future.add_done_callback(lambda _f, j=job: self._on_future_done(j))
        self._wakeup.set()
        return job

    def cancel(self, job: Job, reason: str = "cancelled") -> bool:
        """Drop a queued job (answered :class:`Cancelled` or :class:`Superseded`); False if it is
        no longer queued. A superseded job's lane keeps its round-robin place for the newer frame."""
        if job.state != "queued":
            return False
        superseded = reason == "superseded"
        exc = Superseded("a newer frame of this stream arrived") if superseded else Cancelled(
            "the request was cancelled")
        self._drop(job, reason, exc, keep_lane=superseded)
        return True

    def cancel_lane(self, lane: Hashable, reason: str = "cancelled") -> int:
        """Drop every queued job of ``lane``; returns how many. ``reason="cancelled"`` (the stream
        closed) also forgets the lane."""
        n = sum(self.cancel(j, reason) for j in list(self._lanes.get(lane, ())))
        if reason != "superseded" and lane in self._lanes and not self._lanes[lane]:
            del self._lanes[lane]
        return n

    # ------------------------------------------------------------------------------------------
    # internals

    def _remove(self, job: Job, keep_lane: bool = False) -> None:
        queue = self._lanes.get(job.lane)
        if queue is not None and job in queue:
            queue.remove(job)
            self._depth -= 1
            if not queue and not keep_lane:
                del self._lanes[job.lane]
        if job._timer is not None:
            job._timer.cancel()
            job._timer = None
        self._check_idle()

    def _drop(self, job: Job, state: str, exc: BaseException, keep_lane: bool = False) -> None:
        self._remove(job, keep_lane)
        job.state = state
        job.finished = self._loop.time() if self._loop else None
        self.observer.on_drop(state)
        if not job.future.done():
            job.future.set_exception(exc)
            job.future.exception()  # mark retrieved: nobody may be waiting any more

    def _expire(self, job: Job) -> None:
        if job.state == "queued":
            self._drop(job, "expired", DeadlineExceeded("the deadline passed while the frame was queued"))

    def _on_future_done(self, job: Job) -> None:
        if job.future.cancelled() and job.state == "queued":  # the waiter went away
            self._remove(job)
            job.state = "cancelled"
            self.observer.on_drop("cancelled")

    def _arrived(self, key: Hashable, now: float) -> None:
        a = self._arrivals.get(key)
        if a is None:
            self._arrivals[key] = _Arrivals(now)
            if len(self._arrivals) > ARRIVALS_KEYS:
                self._arrivals.popitem(last=False)
            return
        self._arrivals.move_to_end(key)
        a.soon += ARRIVALS_WEIGHT * (float(now - a.last <= self.max_batch_delay_s) - a.soon)
        a.last = now

    def _delay(self, key: Hashable) -> float:
        """How long the head of a batch of ``key`` may wait for mates (see the module docstring)."""
        if not self.adaptive_delay:
            return self.max_batch_delay_s
        a = self._arrivals.get(key)
        return self.max_batch_delay_s if a is not None and a.soon >= 0.5 else 0.0

    def _check_idle(self) -> None:
        if not self._depth and not self._running:
            self._idle.set()

    def _head(self) -> Optional[Job]:
        for queue in self._lanes.values():
            if queue:
                return queue[0]
        return None

    def _count_key(self, key: Hashable) -> int:
        return sum(1 for queue in self._lanes.values() for j in queue if j.key == key)

    def _take_batch(self) -> list[Job]:
        """Round-robin over lanes, one job of the head's key per lane per pass."""
        now = asyncio.get_running_loop().time()
        for job in [j for j in self.queued() if j.deadline <= now]:  # a timer may be a tick late
            self._expire(job)
        head = self._head()
        if head is None:
            return []
        key = head.key
        batch: list[Job] = []
        served: list[Hashable] = []
        progressed = True
        while progressed and len(batch) < self.max_batch_size:
            progressed = False
            for lane, queue in list(self._lanes.items()):
                if len(batch) >= self.max_batch_size:
                    break
                job = next((j for j in queue if j.key == key), None)
                if job is None:
                    continue
                self._remove(job)
                batch.append(job)
                progressed = True
                if lane not in served:
                    served.append(lane)
        for lane in served:  # served lanes go to the back, in the order they were served
            if lane in self._lanes:
                self._lanes[lane] = self._lanes.pop(lane)
        return batch

    def _form_at(self) -> float:
        """With a batch in the model: when to form the next one (FORM_AHEAD); -inf when its end is unknown."""
        last = self._flight[-1]
        if last.expected_end is None:
            return float("-inf")
        ahead = max(self.max_batch_delay_s, FORM_AHEAD * (last.expected_end - max(last.handed, self._last_end)))
        return last.expected_end - ahead

    async def _wait_for_batch_mates(self) -> None:
        loop = asyncio.get_running_loop()
        while self._accepting:
            head = self._head()
            if head is None:
                return
            until = head.enqueued + self._delay(head.key)
            if self._flight and self.max_in_flight > 1:  # it cannot start before the running batch ends
                until = max(until, self._form_at())
            remaining = until - loop.time()
            if remaining <= 0 or self._count_key(head.key) >= self.max_batch_size:
                return
            self._wakeup.clear()
            try:
                async with asyncio.timeout(remaining):
                    await self._wakeup.wait()
            except TimeoutError:
                return

    async def _run(self) -> None:
        while True:
            if not self._depth or len(self._batches) >= self.max_in_flight:
                self._wakeup.clear()
                await self._wakeup.wait()
                continue
            await self._wait_for_batch_mates()
            batch = self._take_batch()
            if not batch:
                continue
            rec = self._hand_over(batch)
            try:  # in the model's thread from now on, not once a task gets to it
                pending: asyncio.Future | BaseException = self._launch(batch)
            except Exception as exc:  # an observer that raises: the batch is answered with it below
                pending = exc
            if self.max_in_flight == 1:  # the next batch is formed once this one is done
                await self._run_batch(batch, rec, pending)
            else:  # formed and handed over while this one runs
                task = asyncio.create_task(self._run_batch(batch, rec, pending), name="silica-batch")
                self._batches.add(task)

    def _hand_over(self, batch: list[Job]) -> _InFlight:
        now = self._loop.time()
        key, n = batch[0].key, len(batch)
        est = self.step_times.estimate(key, n)
        start = max([now] + [f.expected_end for f in self._flight if f.expected_end is not None])
        rec = _InFlight(key, n, now, start + est if est is not None else None)
        self._flight.append(rec)
        return rec

    def _handed_back(self, rec: _InFlight, ok: bool) -> None:
        now = self._loop.time()
        if rec in self._flight:
            self._flight.remove(rec)
        if ok:
            self.step_times.record(rec.key, rec.size, now - max(rec.handed, self._last_end))
        self._last_end = now
        for f in self._flight:  # the next batch on the device started about now
            est = self.step_times.estimate(f.key, f.size)
            f.expected_end = max(f.handed, now) + est if est is not None else None

    async def _run_batch(self, batch: list[Job], rec: _InFlight, pending) -> None:
        ok = False
        try:
            if isinstance(pending, BaseException):
                raise pending
            await self._execute(batch, pending, rec)
            ok = all(j.state == "done" and j.batch_size == len(batch) for j in batch)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # never let the worker die, nor a frame go unanswered
            log.exception("batch worker error")
            for job in batch:
                if not job.future.done():
                    job.state = "failed"
                    job.future.set_exception(exc)
        finally:
            self._handed_back(rec, ok)
            for job in batch:
                if job in self._running:
                    self._running.remove(job)
            self._batches.discard(asyncio.current_task())
            self._check_idle()
            self._wakeup.set()  # a batch's place in the model is free

    def _launch(self, batch: list[Job]) -> asyncio.Future:
        """Mark ``batch`` running and hand it to a model thread; returns the future of ``(results, seconds)``."""
        loop = asyncio.get_running_loop()
        now = loop.time()
        self._running.extend(batch)
        self.batches += 1
        for job in batch:
            job.state = "running"
            job.started = now
            job.batch_size = len(batch)
        if self.max_in_flight == 1:  # (with more in flight: once its wait for the device is known)
            for job in batch:
                self.observer.on_start(job.queue_s)
        return loop.run_in_executor(self._executor, _timed_call, self.run_batch, [j.item for j in batch])

    def _waited_for_device(self, batch: list[Job], rec: _InFlight) -> float:
        """With batches in flight, one handed over while another held the device waited behind it (the
        device runs one at a time, this one from the previous one's end): that wait is queue time, not compute.
        Moves the batch's start there and reports each frame's queue time; returns the wait."""
        if self.max_in_flight == 1:
            return 0.0
        wait = max(0.0, self._last_end - rec.handed)
        for job in batch:
            if job.started is not None:
                job.started += wait
            self.observer.on_start(job.queue_s)
        return wait

    async def _execute(self, batch: list[Job], pending: asyncio.Future, rec: _InFlight) -> None:
        try:
            try:
                results, compute_s = await pending
            finally:
                wait = self._waited_for_device(batch, rec)
            compute_s = max(0.0, compute_s - wait)
            if len(results) != len(batch):
                raise RuntimeError(f"run_batch returned {len(results)} results for {len(batch)} items")
        except Exception as exc:
            self.observer.on_failure(len(batch))
            if self.isolate_failures and len(batch) > 1:
                log.warning("a batch of %d failed (%s: %s); rerunning its frames one by one",
                            len(batch), type(exc).__name__, exc)
                for job in batch:
                    await self._execute_one(job)
                return
            log.error("a batch of %d failed: %s: %s", len(batch), type(exc).__name__, exc, exc_info=exc)
            self._finish(batch, exc=exc)
            return
        self.observer.on_batch(len(batch), compute_s)
        self._finish(batch, results=results, compute_s=compute_s)

    async def _execute_one(self, job: Job) -> None:
        loop = asyncio.get_running_loop()
        job.batch_size = 1
        try:
            (result,), compute_s = await loop.run_in_executor(self._executor, _timed_call, self.run_batch, [job.item])
        except Exception as exc:
            log.error("a frame failed alone too: %s: %s", type(exc).__name__, exc, exc_info=exc)
            self.observer.on_failure(1)
            self._finish([job], exc=exc)
            return
        self.observer.on_batch(1, compute_s)
        self._finish([job], results=[result], compute_s=compute_s)

    def _finish(self, jobs: list[Job], *, results: Sequence | None = None, exc: BaseException | None = None,
                compute_s: float = 0.0) -> None:
        now = asyncio.get_running_loop().time()
        for i, job in enumerate(jobs):
            job.finished = now
            job.compute_s = compute_s
            job.state = "failed" if exc is not None else "done"
            if job.future.done():  # cancelled by its waiter while it ran: the result is dropped
                continue
            if exc is not None:
                job.future.set_exception(exc)
            else:
                job.future.set_result(results[i])
