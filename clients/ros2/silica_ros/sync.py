"""Approximate-time synchronisation of N topics, without message_filters (which has no wheel on PyPI).

:class:`ApproximateTime` keeps the last ``queue_size`` messages of each topic and emits a set, one message
per topic, whose stamps lie within ``slop`` of each other (``max - min <= slop``, both edges inclusive),
the set with the smallest spread first. A set is emitted as soon as no message still to come can make a
tighter set with any of its members: a topic's next stamp is taken to be at least its smallest recent
interval after its last one (ROS 1's inter-message lower bound, learned from the stamps), so a camera's
colour and depth of one capture are paired when the second of them arrives, and a frame whose partner
was lost never steals the next capture's partner. Once a set is emitted, its messages and every older
one are dropped: what is emitted is in stamp order on every topic.

Pure Python (no rclpy): the node feeds it from its subscription callbacks, ``tests/ros`` test it alone.
"""

from __future__ import annotations

import bisect
import itertools
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Sequence

#: consecutive stamp intervals remembered per topic for the lower bound on the next one
INTERVALS = 8


@dataclass
class _Topic:
    stamps: list = field(default_factory=list)  # sorted, ns
    msgs: list = field(default_factory=list)
    last: Optional[int] = None  # newest stamp ever seen (kept when its message is emitted)
    intervals: deque = field(default_factory=lambda: deque(maxlen=INTERVALS))

    def next_earliest(self) -> Optional[int]:
        """The earliest stamp the next message can have (None: no message yet, anything can come)."""
        if self.last is None:
            return None
        gap = min(self.intervals) if self.intervals else 0
        return self.last + max(gap, 1)


class ApproximateTime:
    """``add(i, stamp_ns, msg)`` for topic ``i``; ``on_set(*msgs)`` is called with each synchronised set.

    ``counts``: ``sets`` emitted, ``dropped`` (a message that left its queue unmatched: pushed out by
    ``queue_size`` newer ones, or older than an emitted set), ``late`` (older than what was emitted already,
    or a repeated stamp: refused).
    """

    def __init__(self, topics: int, slop_s: float, queue_size: int, on_set: Callable[..., Any]):
        if topics < 2:
            raise ValueError("synchronising needs at least two topics")
        if not slop_s >= 0:
            raise ValueError(f"slop must be >= 0 seconds, got {slop_s}")
        if int(queue_size) < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self.slop_ns = int(round(slop_s * 1e9))
        self.queue_size = int(queue_size)
        self.on_set = on_set
        self._topics = [_Topic() for _ in range(topics)]
        self._floor = [None] * topics  # stamp of the last emitted message per topic
        self.counts = {"sets": 0, "dropped": 0, "late": 0}

    def add(self, i: int, stamp_ns: int, msg) -> None:
        t, stamp_ns = self._topics[i], int(stamp_ns)
        floor = self._floor[i]
        if (floor is not None and stamp_ns <= floor) or stamp_ns in t.stamps:
            self.counts["late"] += 1
            return
        if t.last is not None and stamp_ns > t.last:
            t.intervals.append(stamp_ns - t.last)
        t.last = stamp_ns if t.last is None else max(t.last, stamp_ns)
        k = bisect.bisect(t.stamps, stamp_ns)
        t.stamps.insert(k, stamp_ns)
        t.msgs.insert(k, msg)
        while len(t.stamps) > self.queue_size:
            t.stamps.pop(0)
            t.msgs.pop(0)
            self.counts["dropped"] += 1
        while self._emit_one():
            pass

    def _emit_one(self) -> bool:
        """Emit the oldest of the sets that are settled; tighter sets keep their members from looser ones."""
        settled, taken = [], set()
        for spread, members in sorted(self._sets()):
            keys = set(enumerate(members))
            if keys & taken:
                continue
            taken |= keys
            if self._final(spread, members):
                settled.append(members)
        if not settled:
            return False
        self._take(min(settled, key=lambda m: max(t.stamps[j] for t, j in zip(self._topics, m))))
        return True

    def _sets(self):
        """``(spread, (index in each queue))`` of every set within the slop."""
        queues = [t.stamps for t in self._topics]
        if not all(queues):
            return
        for idx in itertools.product(*(range(len(q)) for q in queues)):
            stamps = [q[j] for q, j in zip(queues, idx)]
            spread = max(stamps) - min(stamps)
            if spread <= self.slop_ns:
                yield spread, idx

    def _final(self, spread: int, members: Sequence[int]) -> bool:
        """No message to come can replace members of this set and make it tighter."""
        stamps = [t.stamps[j] for t, j in zip(self._topics, members)]
        n = len(stamps)
        for r in range(1, n):
            for replaced in itertools.combinations(range(n), r):
                earliest = [self._topics[i].next_earliest() for i in replaced]
                if any(e is None for e in earliest):
                    return False
                kept = [stamps[i] for i in range(n) if i not in replaced]
                # the tightest set those future messages could make with the members kept
                best = max(max(kept), max(earliest)) - min(kept)
                if best < spread:
                    return False
        return True

    def _take(self, members: Sequence[int]) -> None:
        msgs = []
        for i, (t, j) in enumerate(zip(self._topics, members)):
            msgs.append(t.msgs[j])
            self._floor[i] = t.stamps[j]
            self.counts["dropped"] += j  # the older ones in this queue can no longer be emitted in order
            del t.stamps[:j + 1], t.msgs[:j + 1]
        self.counts["sets"] += 1
        self.on_set(*msgs)
