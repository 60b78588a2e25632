"""Admission: a frame enters the frame path only when there is room for its image's pixels.

:class:`PixelBudget` bounds the image pixels in flight (``SILICA_MAX_PIXELS_IN_FLIGHT``) and makes a frame
wait, first come first served, for room; :class:`Admission` is what the service holds (``Service.admit`` /
``Service.done``, for HTTP and the stream alike): the budget, and the heap trimmed after large frames
(``SILICA_TRIM_AFTER_PIXELS``, glibc ``malloc_trim``), so large frames leave no RSS behind. Its gauges and
counter are declared with the others, in :mod:`app.metrics`.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import io
import warnings
from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Callable, Optional

from PIL import Image

from .scheduler import DeadlineExceeded, SchedulerError, SchedulerObserver


def _load_malloc_trim() -> Optional[Callable[[], bool]]:
    """glibc's ``malloc_trim(0)``: hand the heap's free pages back to the OS (None off glibc)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return lambda: bool(trim(0))


malloc_trim = _load_malloc_trim()


class Overloaded(SchedulerError):
    code = "overloaded"


def image_pixels(data: bytes) -> int:
    """Width x height of an encoded image from its header (nothing is decoded); 0 when the bytes are not an
    image PIL can open (decoding then answers what is wrong with them)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # DecompressionBombWarning: the size limit is checked at decode
            with Image.open(io.BytesIO(data)) as img:
                w, h = img.size
        return max(0, int(w) * int(h))
    except Exception:  # noqa: BLE001 (any undecodable header: counted as nothing here)
        return 0


@dataclass(eq=False)
class _Waiter:
    pixels: int
    future: asyncio.Future


class PixelBudget:
    """Bounds the image pixels in flight (decoding, queued, in the model, being encoded), so the memory
    they take is bounded however many requests arrive at once: the large arrays of a frame (decoded
    image, maps at full size, outputs) are proportional to its pixels.

    - :meth:`acquire` admits a frame at once while the pixels in flight plus its own stay within
      ``limit`` and nobody waits before it; otherwise it waits, first come first served, for room;
    - while more than ``limit`` pixels are waiting already, a new frame is refused at once with
      :class:`Overloaded` (503 ``overloaded``, retryable); a frame still waiting at its deadline gets
      :class:`DeadlineExceeded` (never decoded);
    - :meth:`release` gives the pixels back and admits whoever now fits.

    ``limit`` 0 means no bound. A frame larger than ``limit`` is counted as ``limit`` (the settings make
    ``limit`` at least the largest accepted image)."""

    def __init__(self, limit: int, observer: Optional[SchedulerObserver] = None):
        self.limit = int(limit)
        self.in_flight = 0
        self.peak = 0
        self._waiters: list[_Waiter] = []
        self.observer = observer or SchedulerObserver()

    @property
    def waiting(self) -> int:
        """Pixels of the frames waiting for room."""
        return sum(w.pixels for w in self._waiters)

    def _fits(self, pixels: int) -> bool:
        return self.in_flight + pixels <= self.limit

    def _take(self, pixels: int) -> None:
        self.in_flight += pixels
        self.peak = max(self.peak, self.in_flight)

    async def acquire(self, pixels: int, deadline: Optional[float] = None) -> int:
        """Wait for room for ``pixels`` (``deadline`` in ``loop.time()``); returns what to :meth:`release`."""
        if not self.limit:
            return 0
        pixels = max(0, min(int(pixels), self.limit))
        if not self._waiters and self._fits(pixels):
            self._take(pixels)
            return pixels
        if self.waiting + pixels > self.limit:
            self.observer.on_reject("overloaded")
            raise Overloaded(f"too many image pixels in flight ({self.in_flight} computing, {self.waiting} waiting, "
                             f"limit {self.limit}); retry later")
        loop = asyncio.get_running_loop()
        waiter = _Waiter(pixels, loop.create_future())
        self._waiters.append(waiter)
        timeout = None if deadline is None else max(0.0, deadline - loop.time())
        try:
            async with asyncio.timeout(timeout):
                await waiter.future
        except TimeoutError:
            if waiter.future.done() and not waiter.future.cancelled():  # admitted at the last moment
                self.release(pixels)
            self.observer.on_drop("expired")
            raise DeadlineExceeded("the deadline passed while the frame waited for room (pixels in flight)") from None
        except asyncio.CancelledError:
            if waiter.future.done() and not waiter.future.cancelled():
                self.release(pixels)
            raise
        finally:
            if waiter in self._waiters:
                self._waiters.remove(waiter)
                self._wake()
        return pixels

    def release(self, pixels: int) -> None:
        if not pixels:
            return
        self.in_flight = max(0, self.in_flight - pixels)
        self._wake()

    def _wake(self) -> None:
        while self._waiters and self._fits(self._waiters[0].pixels):
            w = self._waiters.pop(0)
            if w.future.done():  # gone (cancelled, timed out)
                continue
            self._take(w.pixels)
            w.future.set_result(None)


class Admission:
    """A frame holds its pixels from before it is decoded until its answer is encoded, HTTP and stream
    alike, so the memory of large frames in flight is bounded however many arrive at once. After a frame of
    at least ``trim_after_pixels`` pixels, once no other such frame is in flight, the heap's free memory is
    handed back to the OS in ``pool`` (the service's CPU pool)."""

    def __init__(self, max_pixels_in_flight: int, max_pixels: int, trim_after_pixels: int, pool: Executor,
                 observer: Optional[SchedulerObserver] = None, on_trim: Callable[[], None] = lambda: None):
        self.pixels = PixelBudget(max_pixels_in_flight, observer=observer)
        self.max_pixels, self.trim_after_pixels = max_pixels, trim_after_pixels
        self._pool, self._on_trim = pool, on_trim
        self._large = 0  # frames of at least trim_after_pixels in flight
        self.trims = 0

    async def admit(self, pixels: int, deadline: Optional[float]) -> tuple[int, int]:
        """Wait for room for a frame's ``pixels`` (its outputs'; :meth:`app.service.Service.admit` counts them
        from the headers); returns the ticket for :meth:`done`. Raises :class:`Overloaded` or
        :class:`~app.scheduler.DeadlineExceeded`."""
        pixels = int(pixels)
        held = await self.pixels.acquire(min(pixels, self.max_pixels), deadline)
        large = bool(self.trim_after_pixels) and pixels >= self.trim_after_pixels
        self._large += large
        return held, int(large)

    def done(self, ticket: tuple[int, int]) -> None:
        """The frame is answered (or failed): give its pixels back; trim after the last large frame."""
        held, large = ticket
        self.pixels.release(held)
        if large:
            self._large -= 1
            if self._large == 0 and malloc_trim is not None:
                try:
                    self._pool.submit(self._trim)
                except RuntimeError:  # the pool is shut down: the process is stopping
                    pass

    def _trim(self) -> None:
        if self._large == 0:  # none started meanwhile
            malloc_trim()
            self.trims += 1
            self._on_trim()
