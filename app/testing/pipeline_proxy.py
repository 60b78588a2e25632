"""The real pipeline with a knob or two on ``forward`` (delay, poisoned size, OOM), shared by the service
and client tests."""

from __future__ import annotations

import threading
import time


class ProxyPipeline:
    """The real pipeline with a knob or two on ``forward``: a delay, a poisoned image size, OOM.

    Everything else (prepare, finish, config, info) is the real pipeline's."""

    def __init__(self, pipe, *, delay: float = 0.0, poison_size=None, exhausted: bool = False):
        self._pipe = pipe
        self.delay = delay
        self.poison_size = poison_size
        self.exhausted = exhausted
        self.calls: list[list[tuple[int, int]]] = []  # original sizes per forward call
        self.lock = threading.Lock()

    def __getattr__(self, name):
        return getattr(self._pipe, name)

    def forward(self, batch, **kw):
        with self.lock:
            self.calls.append([p.original_size for p in batch])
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
