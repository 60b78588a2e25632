"""A thread that asks a server's ``/readyz`` every 100 ms while a harness attacks it: that the service stays
ready for everyone else, and how long it took to say so."""

from __future__ import annotations

import threading
import time
from typing import Callable, Optional

import httpx


class ReadyzProbe:
    """``with ReadyzProbe(url, on_probe=...) as probe:`` (or :meth:`start` ... :meth:`stop`) asks
    ``/readyz`` until the block ends, then waits up to 15 s for the last probe. ``on_probe()`` runs after
    each (a caller samples the server's descriptors or memory there). :meth:`summary` gives the latencies
    in ms and how many answers were not 200 (-1: no answer at all)."""

    def __init__(self, url: str, *, every_s: float = 0.1, on_probe: Optional[Callable[[], None]] = None):
        self.url, self.every_s, self.on_probe = url, every_s, on_probe
        self.latencies: list[float] = []
        self.bad: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> "ReadyzProbe":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(15)

    def __enter__(self) -> "ReadyzProbe":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=10) as c:
            while not self._stop.is_set():
                t0 = time.perf_counter()
                try:
                    status = c.get("/readyz").status_code
                except httpx.HTTPError:
                    status = -1
                self.latencies.append(time.perf_counter() - t0)
                if status != 200:
                    self.bad.append(status)
                if self.on_probe is not None:
                    self.on_probe()
                self._stop.wait(self.every_s)

    def summary(self) -> dict:
        """``{"probes", "not_200", "p50", "p99", "max"}``, latencies in ms (None without a probe)."""
        lat = sorted(self.latencies)

        def ms(i: int) -> Optional[float]:
            return round(lat[i] * 1e3, 1) if lat else None

        return {"probes": len(lat), "not_200": len(self.bad), "p50": ms(len(lat) // 2),
                "p99": ms(int(len(lat) * 0.99)), "max": ms(-1)}
