"""A one-slot hand-off from the executor's subscription callbacks to a worker thread.

``put()`` never waits: the callbacks only store a synchronised triple and return, so the executor keeps
taking messages off DDS whatever the conversion, the undistortion or the link to the service cost. The
worker takes the newest triple; one it had not taken yet when a newer came is ``replaced`` (latest wins,
as the stream itself does). Pure Python (no rclpy).
"""

from __future__ import annotations

import threading
from typing import Any, Callable


class LatestHandoff:
    def __init__(self, work: Callable[[Any], Any], name: str = "silica-handoff"):
        self._work = work
        self._cond = threading.Condition()
        self._item = None
        self._closed = False
        self.counts = {"taken": 0, "replaced": 0, "failed": 0}
        self.last_error = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, item) -> None:
        with self._cond:
            if self._item is not None:
                self.counts["replaced"] += 1
            self._item = item
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._item is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                item, self._item = self._item, None
                self.counts["taken"] += 1
            try:
                self._work(item)
            except Exception as exc:  # one bad triple never stops the node
                with self._cond:
                    self.counts["failed"] += 1
                    self.last_error = f"{type(exc).__name__}: {exc}"

    def close(self, timeout: float = 5.0) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout)
