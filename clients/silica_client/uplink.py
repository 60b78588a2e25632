"""The stream's adaptive uplink (``AsyncStream(uplink="auto")``, the default): which representation each frame
travels in, chosen from what the stream measures of its own sends and of the answers.

The rungs, richest first; each sends fewer bytes up than the one before:

- ``full``: the image as given, the depth in the stream's ``depth_encoding`` (``png16`` unless asked);
- ``lean_depth``: the same depth, losslessly in fewer bytes: JPEG XL of the same integer units, or for float
  metres (``depth_encoding="npy"``) JPEG XL of the units when they hold the metres exactly, else zstd of the
  float32 metres (never anything lossy: the service decodes the same values);
- ``model_image``: and the image downsized to the model's processing size (the results stay at the depth's
  size, as with ``image_size="model"``);
- ``edge_fusion``: the downsized image alone; the service answers the maps and the robot fuses
  (:mod:`silica_client.edge`).

What it measures (:class:`Estimator`):

- the uplink's throughput: while a socket has bytes queued (a busy period), the kernel's count of the bytes the
  service acknowledged, selectively too (``TCP_INFO``, Linux; :class:`TcpMeter`), in segments of at most 0.25 s;
  the first segment of a period less one minimum round trip (the first acknowledgement comes one round trip
  after the first byte). A socket's estimate is the rate over the newest 0.5 s of busy time of the last 3 s, or
  the newest segment alone when it differs from that by more than 1.5x (a step is followed at once: a slower one
  once it lasted 80 ms, a stall included; a faster one with enough bytes, not a burst of acknowledgements after
  a loss). With two sessions (edge fusion's) the faster of their recent estimates (each is what its own TCP
  sender has found so far). Without ``TCP_INFO`` it is the answers' bytes both ways over their link time
  (below), a conservative stand-in;
- per answer, its link time (answer received - frame written - the service's ``timings_ms.total``) and, with
  the frame's acknowledgement time, its download time (answer received - frame acknowledged - service time);
- the service's time per frame: its work on the answers (``timings_ms`` total less queue: what a frame costs
  it, not what it waited behind others), per kind of answer (full-size results, and edge fusion's maps);
- the bytes of every part a rung sends (the image as given and downsized, the depth as configured and lean), as
  encoded; every few seconds the parts a frame does not send are encoded too (a few ms), so every rung's size is
  known; edge fusion's time on the robot.

What it decides (:class:`Policy`): the cost of a rung is the time its bytes take on the link (up at the uplink's
rate, its answer down at the downlink's, or the uplink's when that is not measured) plus, for edge fusion, the
fusion on the robot: what it adds to a result's age beyond the service time. The stream keeps the richest rung
whose cost stays under a share of the service time: it leaves a rung at once when its cost passes
``LEAVE_AT`` x the service time (for the richest rung under ``TARGET``), and climbs to a richer one when that
one's cost is under ``CLIMB_AT`` (after ``DWELL_S`` on the current one, and only on a fresh throughput sample),
or one rung when the throughput rose ``RISE_CLIMB`` x above its usual on this rung, or above the one a richer
rung was left at (a TCP sender finds a higher rate only while it has the bytes to send: the larger frames let
it); a rung climbed to is left within ``GRACE_S`` only at twice ``LEAVE_AT``.
In edge fusion a frame's bytes are too few to measure the link: every ``PROBE_EVERY_S`` one frame is followed
by a ping padded to about a lean depth's bytes (the service answers a small pong; the frame itself is not
delayed: it goes on to the service while the padding follows), whose acknowledgement measures the link; on
edge fusion's own session, whose TCP sender, kept busy by the frames, then finds a higher rate probe by probe
(BBR about doubles its rate per probe).
"""

from __future__ import annotations

import fcntl
import math
import socket
import struct
import termios
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable, Optional

MODES = ("full", "lean_depth", "model_image", "edge_fusion")
#: what the service answers for each rung: full-size results, or edge fusion's maps at the model's size
ANSWER_KIND = {"full": "results", "lean_depth": "results", "model_image": "results", "edge_fusion": "maps"}

LEAVE_AT = 0.5     # leave the current rung when its cost passes this share of the service time
TARGET = 0.35      # ... for the richest rung whose cost is under this share
CLIMB_AT = 0.3     # climb to a richer rung whose cost is under this share
PREPARE_AT = 0.15  # open edge fusion's session (before it is needed) once the current rung costs this share
DWELL_S = 0.4      # the least time on a rung before climbing
GRACE_S = 1.0      # after a climb, the new rung is left this soon only at twice LEAVE_AT (the sender's TCP
#                    finds the higher rate over a few round trips of the larger frames)
PROBE_EVERY_S = 1.0  # edge fusion: one frame this often carries enough bytes to measure the link, ...
PROBE_SOON_S = 0.3   # ... this soon after a probe that found the link RISE times faster than before it
RISE = 1.2
RISE_CLIMB = 1.8   # a throughput this many times the rung's usual one: climb a rung to find out how far it
#                    goes (its cost may be up to 2 x LEAVE_AT: a sender's TCP needs the bytes to find the rate)
RISE_DWELL_S = 0.5  # ... once this long on the rung, its usual throughput measured from SETTLE_S after the switch
SETTLE_S = 0.3
ALIKE = 1.25       # a climb or a rise goes on to a richer rung that costs at most this many times as much
SERVICE_PRIOR_S = 1.0  # the service time assumed before the first answer (a slow one: only a slow link is left)
FUSION_S_PER_PIXEL = 6e-8  # edge fusion's time on the robot before it was measured (~55 ms at 1280x720)

SEGMENT_S = 0.25   # a busy period is measured in segments of this length
WINDOW_S = 0.5     # the estimate: the newest this much busy time ...
FRESH_S = 3.0      # ... of the segments of the last this many seconds
MIN_BYTES = 24_000  # a segment with fewer acknowledged bytes says little of the rate (unless it says "slow")
FLOOR = 1_000.0    # bytes/s: the least rate said (a stalled link)
JUMP = 1.5         # the newest substantial segment alone, when it differs from the window's rate this much
JUMP_MIN_S = 0.08  # ... and lasted this long, or was a whole busy period (a shorter part of one may be a
#                    burst of acknowledgements after a loss, not the rate)
LINK_FRESH_S = 1.5  # two sockets' measurements: the faster of those this recent
ALPHA = 0.3        # the weight of a new sample in the sizes' moving averages
RECENT = 7         # the times (service, fusion, download rate) are the median of this many newest samples
DOWN_FRESH_S = 5.0  # the downlink's rate: the fastest of the last DOWN_SAMPLES answers of this long (older:
DOWN_SAMPLES = 5    # at least the uplink's)


class TcpMeter:
    """The kernel's view of one TCP socket's sends (Linux): bytes the peer acknowledged, bytes not yet
    acknowledged (in flight or queued), the connection's minimum round trip."""

    _INFO_LEN = 152

    def __init__(self, sock, transport=None):
        self.sock, self.transport = sock, transport
        self.fd = sock.fileno()

    @classmethod
    def of(cls, ws) -> Optional["TcpMeter"]:
        """The meter of a websockets connection's socket, or None where the platform has no ``TCP_INFO``."""
        transport = getattr(ws, "transport", None)
        sock = transport.get_extra_info("socket") if transport is not None else None
        if sock is None or not hasattr(socket, "TCP_INFO"):
            return None
        m = cls(sock, transport)
        try:
            m.read()
        except (OSError, struct.error, ValueError):
            return None
        return m

    def read(self) -> tuple[int, int, int, float]:
        """``(bytes acknowledged, bytes delivered, bytes written and not acknowledged, min RTT s)``: delivered
        adds the segments the peer acknowledged selectively (SACK) beyond a hole, so it grows smoothly through a
        loss where the cumulative acknowledgement stalls and then jumps; written-not-acknowledged includes
        what the event loop still holds for the socket."""
        raw = self.sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, self._INFO_LEN)
        if len(raw) < self._INFO_LEN:
            raise ValueError("TCP_INFO too short (kernel before 4.6)")
        mss, sacked = struct.unpack_from("I", raw, 16)[0], struct.unpack_from("I", raw, 28)[0]
        acked = struct.unpack_from("Q", raw, 120)[0]
        min_rtt = struct.unpack_from("I", raw, 148)[0] / 1e6
        outq = struct.unpack("i", fcntl.ioctl(self.fd, termios.TIOCOUTQ, b"\0\0\0\0"))[0]
        held = self.transport.get_write_buffer_size() if self.transport is not None else 0
        return acked, acked + sacked * mss, outq + held, min_rtt


@dataclass
class Average:
    """A moving average (weight ``ALPHA`` per sample) and when it last moved."""

    value: Optional[float] = None
    at: float = -math.inf

    def add(self, x: float, now: float) -> None:
        self.value = x if self.value is None else self.value + ALPHA * (x - self.value)
        self.at = now


class Recent:
    """The median of the newest ``RECENT`` samples (one slow outlier, e.g. a first call that compiles, does
    not move it) and when the last came."""

    def __init__(self):
        self.samples: deque[float] = deque(maxlen=RECENT)
        self.at = -math.inf

    def add(self, x: float, now: float) -> None:
        self.samples.append(float(x))
        self.at = now

    @property
    def value(self) -> Optional[float]:
        if not self.samples:
            return None
        v = sorted(self.samples)
        n = len(v)
        return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


@dataclass
class Segment:
    end: float      # when it ended (monotonic s)
    nbytes: float   # bytes acknowledged in it
    secs: float     # the time they took on the link
    whole: bool = False  # a whole busy period: every byte written was acknowledged at its end


class Throughput:
    """Bytes/s from :class:`Segment` s (see the module's docstring)."""

    def __init__(self):
        self.segments: deque[Segment] = deque(maxlen=128)
        self.partial: Optional[Segment] = None

    def add(self, seg: Segment) -> None:
        if (seg.nbytes >= MIN_BYTES and seg.secs > 0.002) or seg.secs >= JUMP_MIN_S:
            self.segments.append(seg)
        self.partial = None

    def set_partial(self, seg: Optional[Segment]) -> None:
        """The busy period going on, so far (a stalled one, nothing acknowledged for a while, says the link is
        slow as much as a slow one does)."""
        self.partial = seg if seg is not None and seg.secs >= JUMP_MIN_S else None

    def newest(self) -> Optional[float]:
        """When the newest usable segment ended (None: never measured)."""
        if self.partial is not None:
            return self.partial.end
        return self.segments[-1].end if self.segments else None

    def rate(self, now: float) -> Optional[float]:
        segs = list(self.segments) + ([self.partial] if self.partial is not None else [])
        if not segs:
            return None
        fresh = [s for s in segs if s.end >= now - FRESH_S] or segs[-1:]  # stale: the last one known
        nbytes = secs = 0.0
        for s in reversed(fresh):
            nbytes, secs = nbytes + s.nbytes, secs + s.secs
            if secs >= WINDOW_S:
                break
        rate = max(nbytes / secs, FLOOR)
        last = fresh[-1]
        own = max(last.nbytes / last.secs, FLOOR)
        if own < rate / JUMP and last.secs >= JUMP_MIN_S:  # slower: it lasted long enough to say so
            return own
        if own > JUMP * rate and last.nbytes >= 2 * MIN_BYTES and (last.secs >= JUMP_MIN_S or last.whole):
            return own  # faster: enough bytes, and not a burst of acknowledgements
        return rate


class BusyPeriods:
    """One socket's busy periods, cut into segments for :class:`Throughput` (fed by the stream's ticker)."""

    def __init__(self, sink: Throughput):
        self.sink = sink
        self.t0: Optional[float] = None  # the current segment's start
        self.acked0 = 0
        self.first = False               # the first segment of its period (one round trip to subtract)

    @property
    def busy(self) -> bool:
        return self.t0 is not None

    def start(self, now: float, delivered: int) -> None:
        if self.t0 is None:
            self.t0, self.acked0, self.first = now, delivered, True

    def sample(self, now: float, delivered: int, pending: int, min_rtt: float) -> None:
        if self.t0 is None:
            return
        secs = now - self.t0 - (min_rtt if self.first else 0.0)
        seg = Segment(now, delivered - self.acked0, secs)
        if pending <= 0:  # the period ended: everything written is acknowledged
            seg.whole = True
            self.sink.add(seg)
            self.t0 = None
        elif now - self.t0 >= SEGMENT_S + (min_rtt if self.first else 0.0):
            self.sink.add(seg)  # the pipe stays busy: the next segment needs no round trip subtracted
            self.t0, self.acked0, self.first = now, delivered, False
        else:
            self.sink.set_partial(seg)


@dataclass
class Parts:
    """Bytes of what the rungs send, as encoded (moving averages): the image as given (``image``) and at the
    model's size (``image_small``), the depth as configured (``depth``) and lean (``depth_lean``)."""

    image: Average = field(default_factory=Average)
    image_small: Average = field(default_factory=Average)
    depth: Average = field(default_factory=Average)
    depth_lean: Average = field(default_factory=Average)

    def up(self, mode: str) -> Optional[float]:
        v = lambda a: a.value  # noqa: E731
        image = v(self.image_small) if mode in ("model_image", "edge_fusion") else v(self.image)
        depth = {"full": v(self.depth), "lean_depth": v(self.depth_lean), "model_image": v(self.depth_lean),
                 "edge_fusion": 0.0}[mode]
        return None if image is None or depth is None else image + depth + 100.0  # + the frame's header


class Estimator:
    """What the stream has measured: the uplink's throughput, the downlink's, the service's time per frame,
    the bytes of each rung, edge fusion's time here."""

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self.clock = clock
        self.up = Throughput()         # the main session's socket (link(): another session's)
        self.links: list[Throughput] = [self.up]
        self.down: deque[tuple[float, float]] = deque(maxlen=32)  # (when, bytes/s) of answers of 48 KB or more
        self.answer_link = Throughput()  # without TCP_INFO: bytes both ways over the link time
        self.kernel = False            # a TcpMeter fed the uplink
        self.service = {"results": Recent(), "maps": Recent()}
        self.down_bytes = {"results": Average(), "maps": Average()}
        self.fusion = Recent()
        self.fusions = 0
        self.parts = Parts()
        self.pixels: Optional[tuple[int, int]] = None  # (the image's, the downsized image's)
        self.link_s = Average()        # the answers' link time (for the record)

    # --- what comes in

    def on_parts(self, sizes: dict) -> None:
        now = self.clock()
        for name, n in sizes.items():
            if n is not None:
                getattr(self.parts, name).add(float(n), now)

    def on_answer(self, mode: str, *, up_bytes: int, down_bytes: int, written: float, acked: Optional[float],
                  received: float, service_s: Optional[float], fusion_s: Optional[float] = None,
                  link_s: Optional[float] = None) -> None:
        """An answer to a frame sent in ``mode``: ``service_s`` the service's work on it (its ``timings_ms``
        total less the queue), ``link_s`` the total (arrival to encoded, what the link time is net of; default
        ``service_s``)."""
        kind = ANSWER_KIND[mode]
        now = self.clock()
        if service_s is not None and math.isfinite(service_s) and service_s >= 0:
            self.service[kind].add(service_s, now)
        service_s = service_s if link_s is None else link_s
        self.down_bytes[kind].add(float(down_bytes), now)
        if fusion_s is not None:
            self.fusions += 1
            if self.fusions > 1:  # (the first one also compiled the fusion's kernels)
                self.fusion.add(fusion_s, now)
        s = service_s if service_s is not None and math.isfinite(service_s) else 0.0
        link = received - written - s
        self.link_s.add(link, now)
        if acked is not None:
            down_s = received - acked - s
            if down_bytes >= 48_000 and down_s > 0.003:
                self.down.append((now, down_bytes / down_s))
        elif link > 0.002:  # no kernel view: the whole exchange as one pipe (it counts the delay as transfer)
            self.answer_link.add(Segment(received, float(up_bytes + down_bytes), link))

    # --- what it says

    def link(self) -> Throughput:
        """The throughput of another socket to the same service (edge fusion's session)."""
        thr = Throughput()
        self.links.append(thr)
        return thr

    def rate_up(self, now: Optional[float] = None) -> Optional[float]:
        """The uplink's rate: each socket's measurement is what its own TCP sender has found of the link (one
        that was idle a while, or has just taken over the frames, may not have found it yet): the fastest of
        those measured in the last ``LINK_FRESH_S``, else the one measured last."""
        now = self.clock() if now is None else now
        if not self.kernel:
            return self.answer_link.rate(now)
        known = [(t.newest(), t) for t in self.links if t.newest() is not None]
        if not known:
            return None
        fresh = [t.rate(now) for n, t in known if n >= now - LINK_FRESH_S]
        return max(fresh) if fresh else max(known, key=lambda x: x[0])[1].rate(now)

    def fresh(self, since: float) -> bool:
        """A throughput sample newer than ``since``."""
        times = [t.newest() for t in (self.links if self.kernel else [self.answer_link])]
        return any(t is not None and t > since for t in times)

    def rate_down(self, now: float, up: Optional[float] = None) -> Optional[float]:
        """The downlink's rate: the fastest of the last ``DOWN_SAMPLES`` answers of the last ``DOWN_FRESH_S``
        (an answer's download time also holds whatever kept it at the service outside its timings, so a sample
        errs only slow); none lately, the last known or the uplink's, whichever is faster (Wi-Fi and cellular
        links are rarely slower down than up); ``up``: the uplink's rate at ``now``, when the caller has it."""
        fresh = [r for t, r in list(self.down)[-DOWN_SAMPLES:] if t >= now - DOWN_FRESH_S]
        if fresh:
            return max(fresh)
        up = self.rate_up(now) if up is None else up
        known = [r for r in (self.down[-1][1] if self.down else None, up) if r is not None]
        return max(known) if known else None

    def service_s(self, mode: str) -> float:
        kind = ANSWER_KIND[mode]
        other = "maps" if kind == "results" else "results"
        for k in (kind, other):
            if self.service[k].value is not None:
                return max(self.service[k].value, 1e-3)  # (an answer may say 0 ms of work: shares divide by it)
        return SERVICE_PRIOR_S

    def down_bytes_of(self, mode: str) -> float:
        kind = ANSWER_KIND[mode]
        if self.down_bytes[kind].value is not None:
            return self.down_bytes[kind].value
        if kind == "maps" and self.pixels is not None:
            return float(self.pixels[1])  # two maps at the model's size, about a byte per pixel
        other = self.down_bytes["results"].value
        return other if other is not None else 0.0

    def fusion_s(self) -> float:
        if self.fusion.value is not None:
            return self.fusion.value
        return FUSION_S_PER_PIXEL * (self.pixels[0] if self.pixels else 0)

    def cost(self, mode: str, now: Optional[float] = None) -> Optional[float]:
        """Seconds the rung adds to a result's age beyond the service time (None: not known yet)."""
        now = self.clock() if now is None else now
        up, r_up = self.parts.up(mode), self.rate_up(now)
        if up is None or not r_up:
            return None
        r_down = self.rate_down(now, r_up) or r_up
        extra = self.fusion_s() if mode == "edge_fusion" else 0.0
        return up / r_up + self.down_bytes_of(mode) / r_down + extra

    def snapshot(self, now: Optional[float] = None) -> dict:
        now = self.clock() if now is None else now
        r_up, r_down = self.rate_up(now), self.rate_down(now)
        return {"up_mbit_s": None if r_up is None else r_up * 8e-6,
                "down_mbit_s": None if r_down is None else r_down * 8e-6,
                "service_ms": {k: None if a.value is None else a.value * 1e3 for k, a in self.service.items()},
                "link_ms": None if self.link_s.value is None else self.link_s.value * 1e3,
                "costs_ms": {m: None if (c := self.cost(m, now)) is None else c * 1e3 for m in MODES},
                "kernel_view": self.kernel}


class Policy:
    """The rung frames go in (see the module's docstring); ``possible`` says which rungs this stream can use."""

    def __init__(self, est: Estimator, clock: Callable[[], float] = time.monotonic, start: str = "full"):
        self.est, self.clock = est, clock
        self.mode = start
        self.since = clock()  # on this rung since
        self.climbed = False  # ... which it climbed to
        self._rates: deque[tuple[float, Optional[float]]] = deque(maxlen=200)  # (when, throughput) on this rung
        self.left: dict[str, list] = {}  # rung -> [when it was last left, the throughput the stream settled at]
        self.switches: deque[dict] = deque(maxlen=1000)
        self.last_probe = -math.inf
        self.rate_at_probe: Optional[float] = None  # the uplink's rate when the last probe went

    def decide(self, possible: Iterable[str]) -> str:
        """The rung for the next frame; records a switch."""
        now = self.clock()
        rungs = [m for m in MODES if m in set(possible)]
        if not rungs:
            return self.mode
        if self.mode not in rungs:  # (e.g. edge fusion's session is gone): the nearest leaner one, else richer
            leaner = [m for m in rungs if MODES.index(m) > MODES.index(self.mode)]
            self._switch(leaner[0] if leaner else rungs[-1], now, "unavailable")
        costs = {m: self.est.cost(m, now) for m in rungs}
        cur = costs[self.mode]
        if cur is None:
            return self.mode
        share = lambda m: costs[m] / self.est.service_s(m)  # noqa: E731
        leave_at = LEAVE_AT * (2.0 if self.climbed and now - self.since < GRACE_S else 1.0)
        if share(self.mode) > leave_at:
            known = [m for m in rungs if costs[m] is not None and MODES.index(m) > MODES.index(self.mode)]
            fit = [m for m in known if share(m) <= TARGET]
            target = fit[0] if fit else min(known, key=lambda m: costs[m], default=self.mode)
            if target != self.mode:
                self._switch(target, now, "leave")
        elif now - self.since >= DWELL_S and self.est.fresh(self.since):
            richer = [m for m in rungs if MODES.index(m) < MODES.index(self.mode) and costs[m] is not None]
            fit = [m for m in richer if share(m) <= CLIMB_AT]
            rate, usual = self.est.rate_up(now), self._usual()
            if fit:
                self._switch(self._alike(fit[0], richer, costs, share, LEAVE_AT), now, "climb")
            elif richer and rate and usual and rate >= RISE_CLIMB * usual and share(richer[-1]) <= 2 * LEAVE_AT \
                    and now - self.since >= RISE_DWELL_S:
                self._switch(self._alike(richer[-1], richer, costs, share, 2 * LEAVE_AT), now, "rise")
        self._rates.append((now, self.est.rate_up(now)))
        return self.mode

    @staticmethod
    def _alike(target: str, richer: list[str], costs: dict, share, bound: float) -> str:
        """The richest rung above ``target`` that costs about as much (``ALIKE`` x its cost at most, e.g. full
        frames beside lean depth when the depth's lean form saves little) and stays under ``bound``: one
        step, not two dwells."""
        alike = [m for m in richer if MODES.index(m) < MODES.index(target) and costs[m] <= ALIKE * costs[target]
                 and share(m) <= bound]
        return alike[0] if alike else target

    def _usual(self) -> Optional[float]:
        """What the throughput is measured against for a rise: the median seen on this rung once settled
        (from ``SETTLE_S`` after the switch on), or the one the stream settled at after it last left a richer
        rung (in the last minute) when that is lower: the link is now faster than when that rung stopped fitting."""
        v = sorted(r for t, r in self._rates if r and t >= self.since + SETTLE_S)
        here = v[len(v) // 2] if len(v) >= 3 else None
        now = self.clock()
        for entry in self.left.values():  # a leave from a richer rung to this one: the rate it settled at
            if entry[1] is None and entry[0] == self.since and here:
                entry[1] = here
        left = [r for m, (t, r) in self.left.items() if MODES.index(m) < MODES.index(self.mode) and r
                and now - t < 60.0]
        lows = [x for x in (here, min(left) if left else None) if x]
        return min(lows) if lows else None

    def prepare_edge(self, possible: Iterable[str]) -> bool:
        """Whether edge fusion's session should be open already: the link costs a share of the service
        time, so edge fusion may soon be the rung (its session then needs no time to open)."""
        c = self.est.cost(self.mode)
        return "edge_fusion" in set(possible) and c is not None and c / self.est.service_s(self.mode) > PREPARE_AT

    def want_probe(self) -> bool:
        """In edge fusion, whether the next frame should carry the bytes that measure the link: every
        ``PROBE_EVERY_S``, or ``PROBE_SOON_S`` after one that found the link faster (a sender's TCP finds a
        higher rate a step at a time: BBR about doubles its rate per probe of this size)."""
        if self.mode != "edge_fusion":
            return False
        since = self.clock() - self.last_probe
        if since >= PROBE_EVERY_S:
            return True
        rate, before = self.est.rate_up(), self.rate_at_probe
        return since >= PROBE_SOON_S and rate is not None and before is not None and rate >= RISE * before

    def probed(self) -> None:
        self.last_probe = self.clock()
        self.rate_at_probe = self.est.rate_up()

    def _switch(self, mode: str, now: float, why: str) -> None:
        snap = self.est.snapshot(now)
        if MODES.index(mode) > MODES.index(self.mode):  # leaving for a leaner rung (the rate settled at: later)
            self.left[self.mode] = [now, None]
        self.switches.append({"t": time.time(), "from": self.mode, "to": mode, "why": why, **snap})
        self.mode, self.since, self.climbed = mode, now, why in ("climb", "rise")
        self._rates.clear()
