"""app.admission: a frame's pixels admitted, waited for first come first served, refused beyond what may
wait, and given back (the service holds them for HTTP and the stream alike: tests/app/test_stream_session*.py,
tests/reliability/test_memory.py)."""

from __future__ import annotations

import asyncio

import pytest
from service_helpers import async_wait_until as until

from app.scheduler import SchedulerObserver

BOUND_S = 60.0  # the most any wait on a state may take (a loaded machine only makes the tests slower)


class Recorder(SchedulerObserver):
    def __init__(self):
        self.drops: list[str] = []
        self.rejects: list[str] = []

    def on_drop(self, reason):
        self.drops.append(reason)

    def on_reject(self, reason):
        self.rejects.append(reason)


async def settle(future):
    """The waiter's result (or its exception), waiting at most BOUND_S; it is never cancelled."""
    return await asyncio.wait_for(asyncio.shield(future), BOUND_S)


async def yield_loop(n: int = 5) -> None:
    """Let the loop run the callbacks and tasks that are ready (no time passes)."""
    for _ in range(n):
        await asyncio.sleep(0)


# ----------------------------------------------------------------------------------------------
# the pixel budget (its main scenario: tests/reliability/test_memory.py)


def test_image_pixels_reads_the_header_only():
    import io
    import zlib

    from PIL import Image

    from app.admission import image_pixels

    buf = io.BytesIO()
    Image.new("RGB", (30, 20)).save(buf, format="PNG")
    assert image_pixels(buf.getvalue()) == 600
    head = bytearray(buf.getvalue())
    head[16:24] = (8000).to_bytes(4, "big") + (6000).to_bytes(4, "big")  # the IHDR now says 8000 x 6000
    head[29:33] = zlib.crc32(bytes(head[12:29])).to_bytes(4, "big")
    assert image_pixels(bytes(head)) == 48_000_000  # from the header: its pixels were never decoded (nor there)
    assert image_pixels(b"not an image") == 0 and image_pixels(b"") == 0


async def test_pixel_budget_counts_releases_and_refuses_with_a_reason():
    from app.admission import Overloaded, PixelBudget

    rec = Recorder()
    b = PixelBudget(100, observer=rec)
    assert (b.limit, b.in_flight, b.peak, b.waiting) == (100, 0, 0, 0)
    assert await b.acquire(100) == 100 and b.in_flight == 100  # exactly the limit fits
    waiter = asyncio.create_task(b.acquire(40))
    await yield_loop()
    assert b.waiting == 40 and not waiter.done()
    with pytest.raises(Overloaded, match=r"^too many image pixels in flight \(100 computing, 40 waiting, limit 100\); "
                                         r"retry later$"):
        await b.acquire(61)  # 40 + 61 waiting would be more than the limit
    assert rec.rejects == ["overloaded"]
    b.release(0)  # nothing to give back: nothing changes
    assert not waiter.done() and b.in_flight == 100
    b.release(70)
    assert await settle(waiter) == 40 and b.in_flight == 70 and b.waiting == 0 and b.peak == 100
    b.release(500)  # more than is held: never below zero
    assert b.in_flight == 0
    assert await b.acquire(-5) == 0 and b.in_flight == 0  # a frame of no pixels takes nothing
    await b.acquire(100)
    exactly = asyncio.create_task(b.acquire(60))
    await yield_loop()
    also = asyncio.create_task(b.acquire(40))  # 60 + 40 waiting is the limit itself: it waits, it is not refused
    await yield_loop()
    assert b.waiting == 100 and not also.done()
    b.release(100)
    assert [await settle(exactly), await settle(also)] == [60, 40] and b.in_flight == 100


async def test_pixel_budget_waiters_go_first_come_first_served_and_a_cancelled_one_gives_way():
    from app.admission import PixelBudget
    from app.scheduler import DeadlineExceeded

    rec = Recorder()
    b = PixelBudget(100, observer=rec)
    await b.acquire(90)
    first = asyncio.create_task(b.acquire(50))
    await yield_loop()
    second = asyncio.create_task(b.acquire(20))
    await yield_loop()
    assert b.waiting == 70
    first.cancel()  # its client went away
    with pytest.raises(asyncio.CancelledError):
        await first
    assert b.waiting == 20 and not second.done()  # 90 + 20 does not fit yet
    b.release(90)
    assert await settle(second) == 20 and b.in_flight == 20
    loop = asyncio.get_running_loop()
    await b.acquire(80)
    loop.call_later(0.05, b.release, 100)  # room later: too late for a frame that is due already
    with pytest.raises(DeadlineExceeded, match=r"^the deadline passed while the frame waited for room \(pixels in "
                                               r"flight\)$"):
        await b.acquire(30, deadline=loop.time())  # already due: answered without waiting
    assert rec.drops == ["expired"] and b.waiting == 0 and b.in_flight == 100
    await until(lambda: b.in_flight == 0, "the later release")


async def test_pixel_budget_admits_past_a_waiter_that_gave_up_at_once():
    from app.admission import PixelBudget

    b = PixelBudget(100)
    await b.acquire(100)
    gave_up = asyncio.create_task(b.acquire(30))
    await yield_loop()
    after = asyncio.create_task(b.acquire(20))
    await yield_loop()
    gave_up.cancel()  # cancelled, but its task has not run its clean-up yet
    b.release(40)  # room for both: the one that gave up is passed over, the next admitted right here
    assert b.in_flight == 80
    assert await settle(after) == 20
    with pytest.raises(asyncio.CancelledError):
        await gave_up
    assert b.waiting == 0 and b.in_flight == 80


async def test_pixel_budget_a_frame_admitted_as_its_waiter_is_cancelled_gives_its_pixels_back():
    from app.admission import PixelBudget

    b = PixelBudget(100)
    await b.acquire(100)
    late = asyncio.create_task(b.acquire(50))
    await yield_loop()
    b.release(60)  # admits it (its pixels are counted) ...
    assert b.in_flight == 90
    late.cancel()  # ... but its client leaves before it runs again
    with pytest.raises(asyncio.CancelledError):
        await late
    assert b.in_flight == 40 and b.waiting == 0  # nothing is held for a frame that will not be decoded
