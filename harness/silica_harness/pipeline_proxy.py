"""The real pipeline with a knob or two on ``forward`` (delay, poisoned size, OOM, a gate), shared by the
service and client tests."""

from __future__ import annotations

import threading
import time


class ProxyPipeline:
    """The real pipeline with a knob or two on ``forward``: a delay, a poisoned image size, OOM, and a gate.

    Everything else (prepare, finish, config, info) is the real pipeline's.

    The gate lets a test know, without sleeping, that a batch is inside the model and keep it there:
    ``ProxyPipeline(pipe, hold=True)`` (or :meth:`hold`) makes every ``forward`` wait until :meth:`release`;
    :meth:`wait_entered` blocks until ``n`` forward calls have begun (``await asyncio.to_thread(
    proxy.wait_entered)`` from async code). A gate left closed opens by itself after ``gate_timeout``
    seconds and that call fails, so a failing test cannot hang the model thread."""

    def __init__(self, pipe, *, delay: float = 0.0, poison_size=None, exhausted: bool = False, hold: bool = False,
                 gate_timeout: float = 60.0):
        self._pipe = pipe
        self.delay = delay
        self.poison_size = poison_size
        self.exhausted = exhausted
        self.calls: list[list[tuple[int, int]]] = []  # original sizes per forward call
        self.lock = threading.Lock()
        self.gate_timeout = gate_timeout
        self._gate = threading.Event()
        self._entered = threading.Condition(self.lock)
        if not hold:
            self._gate.set()

    def __getattr__(self, name):
        return getattr(self._pipe, name)

    def hold(self) -> None:
        """From now on, ``forward`` waits inside the model until :meth:`release`."""
        self._gate.clear()

    def release(self) -> None:
        """Let the held ``forward`` calls (and later ones) run."""
        self._gate.set()

    @property
    def held(self) -> bool:
        return not self._gate.is_set()

    def wait_entered(self, n: int = 1, timeout: float = 60.0) -> None:
        """Block until ``n`` forward calls have begun (counting from the first); TimeoutError after ``timeout``."""
        with self._entered:
            if not self._entered.wait_for(lambda: len(self.calls) >= n, timeout):
                raise TimeoutError(f"{len(self.calls)} forward calls after {timeout} s, waited for {n}")

    def forward(self, batch, **kw):
        with self._entered:
            self.calls.append([p.original_size for p in batch])
            self._entered.notify_all()
        if not self._gate.wait(self.gate_timeout):
            raise RuntimeError(f"the test's gate stayed closed for {self.gate_timeout} s")
        if self.delay:
            time.sleep(self.delay)
        if self.exhausted:
            from silica_core.model.pipeline import ResourceExhaustedError

            raise ResourceExhaustedError("out of device memory on a batch of one")
        if self.poison_size is not None and any(p.original_size == self.poison_size for p in batch):
            raise RuntimeError("poisoned frame")
        return self._pipe.forward(batch, **kw)

    def computed_sizes(self) -> list[tuple[int, int]]:
        return [s for call in self.calls for s in call]
