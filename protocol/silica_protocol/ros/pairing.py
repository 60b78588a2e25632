"""Pairing colour and depth frames of a recording by header stamp.

Each colour frame is matched to at most one depth frame and the other way round: candidate pairs within
the slop are taken closest first (ties: the earlier colour frame), so a frame never steals a partner that is
nearer to another. Online, the ROS 2 node leaves this to message_filters' ApproximateTimeSynchronizer.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from typing import Hashable, Sequence


@dataclass
class Pairing:
    """``pairs``: (colour key, depth key, |stamp difference| ns), in colour stamp order; what is left over."""

    pairs: list[tuple[Hashable, Hashable, int]] = field(default_factory=list)
    unpaired_color: list[Hashable] = field(default_factory=list)
    unpaired_depth: list[Hashable] = field(default_factory=list)


def pair_by_stamp(color: Sequence[tuple[Hashable, int]], depth: Sequence[tuple[Hashable, int]],
                  slop_ns: int) -> Pairing:
    """Match ``(key, stamp_ns)`` colour frames to depth frames whose stamps differ by at most ``slop_ns``."""
    if slop_ns < 0:
        raise ValueError(f"slop must be >= 0, got {slop_ns} ns")
    order = sorted(range(len(depth)), key=lambda i: depth[i][1])
    stamps = [depth[i][1] for i in order]
    candidates = []
    for ci, (_, cs) in enumerate(color):
        lo, hi = bisect.bisect_left(stamps, cs - slop_ns), bisect.bisect_right(stamps, cs + slop_ns)
        candidates += [(abs(stamps[j] - cs), cs, ci, order[j]) for j in range(lo, hi)]
    candidates.sort()
    used_c: dict[int, tuple[int, int]] = {}
    used_d: set[int] = set()
    for diff, _, ci, di in candidates:
        if ci not in used_c and di not in used_d:
            used_c[ci] = (di, diff)
            used_d.add(di)
    out = Pairing()
    for ci in sorted(used_c, key=lambda i: (color[i][1], i)):
        di, diff = used_c[ci]
        out.pairs.append((color[ci][0], depth[di][0], diff))
    out.unpaired_color = [k for i, (k, _) in enumerate(color) if i not in used_c]
    out.unpaired_depth = [k for i, (k, _) in enumerate(depth) if i not in used_d]
    return out


def nearest(stamps: Sequence[int], stamp: int) -> int:
    """Index of the stamp in sorted ``stamps`` closest to ``stamp`` (the earlier on a tie); -1 when empty."""
    if not stamps:
        return -1
    i = bisect.bisect_left(stamps, stamp)
    if i == 0:
        return 0
    if i == len(stamps):
        return len(stamps) - 1
    return i - 1 if stamp - stamps[i - 1] <= stamps[i] - stamp else i
