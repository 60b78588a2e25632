"""A robot's network link, emulated: two network namespaces (service, robot) joined through a userspace
relay that adds one-way delay and random packet loss, with ``tc tbf`` rate caps per direction.

The kernel here has ``tbf`` but no ``sch_netem``, so delay and loss are done by a small relay in a third
namespace that bridges two veth pairs at layer 2 over ``AF_PACKET`` raw sockets::

    robot ns                 relay ns                                 service ns
    rob0 10.77.X.2/30 ==== rr0 -> [loss p, delay d] -> rs0 (tbf up)  ==== srv0 10.77.X.1/30
                           rr0 (tbf down) <- [loss p, delay d] <- rs0

- every Ethernet frame the robot sends arrives on ``rr0``; the relay drops it with probability ``loss``
  (IPv4 frames only: ARP is not needed, the neighbours are static), holds it for the one-way ``delay``
  (a FIFO per direction: the delay is constant, so due times are in order) and then writes it to ``rs0``,
  whose root qdisc is a ``tbf`` at the uplink rate: that token bucket is the bottleneck, with a
  ``queue_ms`` deep tail-drop buffer (a frame that finds it full is dropped: counted as ``queue_drops``);
- the other direction the same, with the downlink rate on ``rr0``;
- the endpoint veths and the relay's ports have checksum offload, scatter-gather, TSO, GSO and GRO
  switched off (the ``SIOCETHTOOL`` legacy ioctls from Python: there is no ethtool binary), so the relay
  sees real frames of at most the MTU with complete checksums (a frame with an offloaded checksum could
  not be re-sent through a packet socket); the relay counts the largest frame it saw and any over
  ``mtu + 14``;
- the relay runs at ``relay_nice`` (-10) relative to the harness, so it does not queue behind the
  endpoints' CPU work (it needs a few percent of a core at tens of Mbit/s).

What it does not model: jitter and reordering (the delay is constant), bursty / correlated loss, Wi-Fi
link-layer retransmission and rate adaptation, a shared medium (uplink and downlink are independent
pipes), AQM (the buffer is plain tail drop). TCP in the endpoints is the kernel's (congestion control:
the namespace default, inherited from the host, or ``Profile.tcp_cc``).

``loopback`` is the baseline: one veth pair straight between the two namespaces, no relay, no caps, the
usual offloads.

Usage::

    with Link("wifi-poor") as link:   # or a Profile, or "up=5,down=10,delay=30,loss=1%"
        srv = link.popen("server", ["python", "-m", "http.server", "--bind", link.server_addr, "8000"])
        link.run("robot", ["python", "-c", f"import urllib.request as u; u.urlopen('http://{link.server_addr}:8000/')"])
        link.counters("robot")        # rx/tx bytes of the robot's interface
        link.relay_stats()           # per direction: frames, bytes, random / queue drops, largest frame
        link.tcp_throughput("up"), link.connect_rtt(), link.udp_loss("down")   # probes (no iperf3 / nc here)

``python -m silica_harness.netlink verify [PROFILE ...]`` builds each profile's link and measures it (TCP
rate each way, connect round trip, UDP loss each way).

Everything the harness creates is named ``silica-link-<pid>-<n>-...`` (``SILICA_LINK_PREFIX`` instead of
``silica-link-``: runs sharing a machine keep apart, e.g. ``silica31-link-``) and removed on exit (context
manager, ``atexit`` and SIGTERM / SIGHUP); :func:`cleanup_stale` removes what a killed run left behind
(namespaces of this prefix whose owner pid is gone).

``link.set_rate("up", 5.0)`` changes a direction's cap mid-run (``tc qdisc change``), as a robot's Wi-Fi rate
changes when it drives away from the access point. Root and ``ip`` are needed: :func:`unavailable_reason` says why
not, for tests to skip with.

Stdlib only: this file is also the relay's and the namespace helper's program
(``python netlink.py relay ...`` inside the relay namespace).
"""

from __future__ import annotations

import argparse
import atexit
import collections
import ctypes
import errno
import fcntl
import itertools
import json
import os
import random
import re
import select
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, replace
from typing import Optional


def _prefix() -> str:
    p = os.environ.get("SILICA_LINK_PREFIX", "silica-link-")
    if not re.fullmatch(r"[a-z][a-z0-9-]{0,30}-", p):
        raise ValueError(f"SILICA_LINK_PREFIX must be lowercase letters, digits and '-', ending in '-'; got {p!r}")
    return p


PREFIX = _prefix()
MTU = 1500
ETH_FRAME_MAX = MTU + 14  # the largest frame a 1500-byte MTU allows on veth (no FCS, no VLAN)

# --------------------------------------------------------------------------- profiles


@dataclass(frozen=True)
class Profile:
    """A link. Rates in Mbit/s (None = uncapped), ``delay_ms`` one way (each direction), ``loss`` a
    probability per frame and direction, ``queue_ms`` the bottleneck buffer in time at its rate."""

    name: str
    up_mbit: Optional[float] = None    # robot -> service
    down_mbit: Optional[float] = None  # service -> robot
    delay_ms: float = 0.0
    loss: float = 0.0
    queue_ms: float = 100.0
    relay: bool = True
    tcp_cc: Optional[str] = None       # e.g. "cubic"; None = the namespace's default

    def describe(self) -> str:
        if not self.relay:
            return "direct veth, no relay, no caps"
        rate = f"{_fmt(self.up_mbit)}/{_fmt(self.down_mbit)} Mbit/s up/down"
        loss = f", {self.loss * 100:g} % loss" if self.loss else ""
        cc = f", TCP {self.tcp_cc}" if self.tcp_cc else ""
        return f"{rate}, {self.delay_ms:g} ms one way{loss}{cc}"

    @classmethod
    def parse(cls, spec: "str | Profile") -> "Profile":
        """``wifi-poor``, ``wifi-poor,loss=0,cc=cubic`` (a named profile with overrides) or
        ``up=5,down=10,delay=30,loss=1%`` (custom; ``rate=`` sets both directions, ``queue=`` ms)."""
        if isinstance(spec, Profile):
            return spec
        parts = [p.strip() for p in str(spec).split(",") if p.strip()]
        if not parts:
            raise ValueError("empty link profile")
        if "=" not in parts[0]:
            name = parts.pop(0)
            if name not in PROFILES:
                raise ValueError(f"unknown link profile {name!r}; known: {', '.join(PROFILES)} or key=value,...")
            prof = PROFILES[name]
        else:
            prof = Profile("custom")
        changes: dict = {}
        for p in parts:
            if "=" not in p:
                raise ValueError(f"link profile option {p!r} is not key=value")
            k, v = (s.strip() for s in p.split("=", 1))
            if k in ("up", "down", "rate"):
                val = None if v.lower() in ("none", "inf", "") else float(v)
                if k in ("up", "rate"):
                    changes["up_mbit"] = val
                if k in ("down", "rate"):
                    changes["down_mbit"] = val
            elif k == "delay":
                changes["delay_ms"] = float(v.removesuffix("ms"))
            elif k == "loss":
                changes["loss"] = float(v[:-1]) / 100.0 if v.endswith("%") else float(v)
            elif k == "queue":
                changes["queue_ms"] = float(v.removesuffix("ms"))
            elif k == "cc":
                changes["tcp_cc"] = v or None
            elif k == "name":
                changes["name"] = v
            else:
                raise ValueError(f"unknown link profile key {k!r} (up, down, rate, delay, loss, queue, cc, name)")
        if changes and "name" not in changes:
            changes["name"] = spec if isinstance(spec, str) else prof.name
        shaped = any(k in changes for k in ("up_mbit", "down_mbit", "delay_ms", "loss"))
        prof = replace(prof, relay=prof.relay or shaped, **changes)
        if not 0.0 <= prof.loss < 1.0:
            raise ValueError("loss must be in [0, 1)")
        if prof.delay_ms < 0 or prof.queue_ms <= 0:
            raise ValueError("delay must be >= 0 and queue > 0")
        for r in (prof.up_mbit, prof.down_mbit):
            if r is not None and r <= 0:
                raise ValueError("rates must be > 0 Mbit/s")
        return prof


def _fmt(v: Optional[float]) -> str:
    return "uncapped" if v is None else f"{v:g}"


PROFILES: dict[str, Profile] = {
    "loopback": Profile("loopback", relay=False),
    "wifi-good": Profile("wifi-good", 50.0, 50.0, 5.0),
    "wifi-poor": Profile("wifi-poor", 5.0, 10.0, 30.0, 0.01),
    "cellular": Profile("cellular", 2.0, 10.0, 60.0),
}

# --------------------------------------------------------------------------- availability, stale runs


def unavailable_reason() -> Optional[str]:
    """None where the harness can run here, else why not (for ``pytest.skip``)."""
    if not sys.platform.startswith("linux"):
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespaces need root (this process is not uid 0)"
    if shutil.which("ip") is None:
        return "no `ip` (iproute2) on PATH"
    if shutil.which("tc") is None:
        return "no `tc` (iproute2) on PATH"
    probe = f"{PREFIX}{os.getpid()}-probe"
    try:
        r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True, timeout=10)
        if r.returncode != 0:
            return f"`ip netns add` failed: {r.stderr.strip()}"
        r = subprocess.run(["ip", "-n", probe, "link", "add", "p0", "type", "veth", "peer", "name", "p1"],
                           capture_output=True, text=True, timeout=10)
        if r.returncode != 0:
            return f"cannot create a veth pair: {r.stderr.strip()}"
        r = subprocess.run(["tc", "-n", probe, "qdisc", "add", "dev", "p0", "root", "tbf", "rate", "1mbit",
                            "burst", "4kb", "limit", "32kb"], capture_output=True, text=True, timeout=10)
        if r.returncode != 0:
            return f"no tbf qdisc: {r.stderr.strip()}"
    except (OSError, subprocess.SubprocessError) as exc:
        return f"cannot run ip: {exc}"
    finally:
        subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=10)
    return None


_available = False


def _cached_unavailable_reason() -> Optional[str]:
    """:func:`unavailable_reason`, probed once per process once it said yes."""
    global _available
    if _available:
        return None
    reason = unavailable_reason()
    _available = reason is None
    return reason


def list_namespaces(prefix: str = PREFIX) -> list[str]:
    r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=10)
    names = [line.split()[0] for line in r.stdout.splitlines() if line.strip()]
    return sorted(n for n in names if n.startswith(prefix))


def _owner_pid(ns: str) -> Optional[int]:
    m = re.match(re.escape(PREFIX) + r"(\d+)-", ns)
    return int(m.group(1)) if m else None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _kill_ns_processes(ns: str, timeout: float = 5.0) -> None:
    """SIGTERM, then SIGKILL, every process whose network namespace is ``ns``."""
    def pids() -> list[int]:
        r = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True, timeout=10)
        return [int(p) for p in r.stdout.split() if p.isdigit() and int(p) != os.getpid()]

    left = pids()
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for p in left:
            try:
                os.kill(p, sig)
            except ProcessLookupError:
                pass
        end = time.monotonic() + timeout
        while left and time.monotonic() < end:
            time.sleep(0.05)
            left = [p for p in left if _pid_alive(p) and not _is_zombie(p)]
        if not left:
            return


def _is_zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def delete_namespace(ns: str) -> None:
    _kill_ns_processes(ns)
    subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


def cleanup_stale(prefix: str = PREFIX, *, everything: bool = False) -> list[str]:
    """Remove namespaces (and so their veths and processes) left by earlier runs that died: those named
    ``<prefix><pid>-...`` whose pid is not alive (``everything``: all with the prefix, also live runs').
    Returns the names removed."""
    removed = []
    for ns in list_namespaces(prefix):
        pid = _owner_pid(ns)
        if everything or pid is None or (pid != os.getpid() and not _pid_alive(pid)):
            delete_namespace(ns)
            removed.append(ns)
    return removed


# --------------------------------------------------------------------------- the link

_counter = itertools.count()
_live: "set[Link]" = set()
_live_lock = threading.Lock()
_handlers_installed = False


def _teardown_all(force: bool = False) -> None:
    with _live_lock:
        links = list(_live)
    for link in links:
        link.close(force=force)


def _on_signal(signum, _frame):  # SIGTERM / SIGHUP: tear down (also a close the signal interrupted), exit
    _teardown_all(force=True)
    raise SystemExit(128 + signum)


def _install_handlers() -> None:
    global _handlers_installed
    if _handlers_installed:
        return
    _handlers_installed = True
    atexit.register(_teardown_all)
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGHUP):
            if signal.getsignal(sig) in (signal.SIG_DFL, None):
                signal.signal(sig, _on_signal)


def _pdeathsig():  # preexec: the child gets SIGTERM when the harness dies
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _death_signal():
    """The preexec hook, from the main thread only: the parent-death signal fires when the forking
    *thread* ends, which for a worker thread could be long before the harness does."""
    return _pdeathsig if threading.current_thread() is threading.main_thread() else None


class LinkError(RuntimeError):
    pass


class Link:
    """Two namespaces ``server`` and ``robot`` joined as ``profile`` says. Context manager; ``open()`` /
    ``close()`` also work (close is idempotent and also runs at exit)."""

    SIDES = ("server", "robot")

    def __init__(self, profile: "Profile | str" = "wifi-good", *, seed: Optional[int] = None,
                 python: Optional[str] = None, relay_nice: int = -10):
        self.profile = Profile.parse(profile)
        self.seed = seed
        self.relay_nice = relay_nice
        self.python = python or sys.executable
        n = next(_counter)
        self.tag = f"{os.getpid()}-{n}"
        base = f"{PREFIX}{self.tag}"
        self.ns = {"server": f"{base}-srv", "robot": f"{base}-rob", "relay": f"{base}-rly"}
        self.subnet = (os.getpid() + n) % 250 + 1
        self.server_addr = f"10.77.{self.subnet}.1"
        self.robot_addr = f"10.77.{self.subnet}.2"
        self.dev = {"server": "srv0", "robot": "rob0", "relay_robot": "rr0", "relay_server": "rs0"}
        self.rates = {"up": self.profile.up_mbit, "down": self.profile.down_mbit}  # the caps now (set_rate)
        self._procs: list[subprocess.Popen] = []
        self._relay: Optional[subprocess.Popen] = None
        self._relay_lock = threading.Lock()
        self._opened = False
        self._closed = False

    # ---- lifecycle

    def __enter__(self) -> "Link":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> "Link":
        reason = _cached_unavailable_reason()
        if reason:
            raise LinkError(reason)
        _install_handlers()
        with _live_lock:
            _live.add(self)
        self._opened = True
        try:
            self._build()
        except BaseException:
            self.close()
            raise
        return self

    def close(self, *, force: bool = False) -> None:
        """Stop what runs inside and delete the namespaces (their veths go with them). Idempotent;
        ``force`` redoes it even if a close already began (a signal may have interrupted that one)."""
        if not self._opened or (self._closed and not force):
            return
        self._closed = True
        for p in reversed(self._procs):
            _stop(p)
        if self._relay is not None:
            try:
                self._relay.stdin.close()
            except OSError:
                pass
            _stop(self._relay, grace=2.0)
        for ns in self.ns.values():
            delete_namespace(ns)
        with _live_lock:
            _live.discard(self)

    @property
    def namespaces(self) -> list[str]:
        return [self.ns["server"], self.ns["robot"]] + ([self.ns["relay"]] if self.profile.relay else [])

    # ---- running things inside

    def argv(self, side: str, cmd: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns[side], *map(str, cmd)]

    def popen(self, side: str, cmd: list[str], **kw) -> subprocess.Popen:
        """Start ``cmd`` in ``side``'s namespace; it is stopped (SIGTERM, then SIGKILL) at close."""
        kw.setdefault("start_new_session", True)
        kw.setdefault("preexec_fn", _death_signal())
        p = subprocess.Popen(self.argv(side, cmd), **kw)
        self._procs.append(p)
        return p

    def run(self, side: str, cmd: list[str], **kw) -> subprocess.CompletedProcess:
        kw.setdefault("capture_output", True)
        kw.setdefault("text", True)
        return subprocess.run(self.argv(side, cmd), **kw)

    def stop(self, p: subprocess.Popen, grace: float = 10.0) -> Optional[int]:
        _stop(p, grace)
        return p.returncode

    # ---- measuring

    def counters(self, side: str) -> dict:
        """rx/tx bytes and packets of ``side``'s interface (``ip -s link``, kernel counters)."""
        r = _ip(["-n", self.ns[side], "-j", "-s", "link", "show", "dev", self.dev[side]])
        st = json.loads(r.stdout)[0]["stats64"]
        return {"rx_bytes": st["rx"]["bytes"], "tx_bytes": st["tx"]["bytes"],
                "rx_packets": st["rx"]["packets"], "tx_packets": st["tx"]["packets"]}

    def relay_stats(self) -> Optional[dict]:
        """The relay's counters: ``up`` (robot -> service) and ``down``, each with ``frames``, ``bytes``
        (forwarded), ``random_drops``, ``queue_drops`` (the tbf buffer was full), ``max_frame``,
        ``oversize`` (frames over MTU + 14), ``rx_kernel_drops`` (the relay fell behind); None without relay."""
        if self._relay is None:
            return None
        with self._relay_lock:
            try:
                self._relay.stdin.write(b"stats\n")
                self._relay.stdin.flush()
                line = self._relay.stdout.readline()
            except (BrokenPipeError, ValueError):
                line = b""
        if not line:
            raise LinkError("the relay has died")
        return json.loads(line)

    @property
    def relay_pid(self) -> Optional[int]:
        """The relay process (``ip netns exec`` execs it: the same pid); None without relay."""
        return self._relay.pid if self._relay is not None else None

    def set_rate(self, direction: str, mbit: Optional[float]) -> None:
        """Change the cap of ``up`` (robot -> service), ``down`` or ``both`` now (``tc qdisc change``; a
        direction without a cap gets one, None takes it away), the buffer staying ``queue_ms`` deep."""
        if not self.profile.relay:
            raise LinkError("the loopback profile has no relay and no caps to change")
        if direction == "both":
            self.set_rate("up", mbit)
            self.set_rate("down", mbit)
            return
        dev = {"up": "rs0", "down": "rr0"}.get(direction)
        if dev is None:
            raise ValueError("direction is 'up', 'down' or 'both'")
        rly, had = self.ns["relay"], self.rates[direction] is not None
        if mbit is None:
            if had:
                _tc(["-n", rly, "qdisc", "del", "dev", dev, "root"])
        else:
            _tc(["-n", rly, "qdisc", "change" if had else "replace", "dev", dev, "root",
                 *tbf_args(mbit, self.profile.queue_ms)])
        self.rates[direction] = mbit

    def tcp_cc(self, side: str = "robot") -> str:
        r = self.run(side, ["cat", "/proc/sys/net/ipv4/tcp_congestion_control"], timeout=10)
        return r.stdout.strip()

    def info(self) -> dict:
        return {"profile": asdict(self.profile), "describe": self.profile.describe(), "namespaces": self.ns,
                "server_addr": self.server_addr, "robot_addr": self.robot_addr, "mtu": MTU,
                "tcp_cc": self.tcp_cc("robot"), "seed": self.seed}

    # ---- probes (there is no iperf3 / nc / ping here: this module's own, run inside the namespaces)

    def _ends(self, direction: str) -> tuple[str, str, str]:
        """(sending side, receiving side, receiver's address) of ``up`` (robot -> service) or ``down``."""
        if direction == "up":
            return "robot", "server", self.server_addr
        if direction == "down":
            return "server", "robot", self.robot_addr
        raise ValueError("direction is 'up' (robot -> service) or 'down'")

    def _probe(self, side: str, args: list[str]) -> subprocess.Popen:
        p = self.popen(side, [self.python, os.path.abspath(__file__), *args], stdout=subprocess.PIPE,
                       stderr=subprocess.PIPE, stdin=subprocess.PIPE)
        line = p.stdout.readline()
        if not line.startswith(b'{"listening"'):
            p.kill()
            raise LinkError(f"probe {args[0]} did not start: {line!r} {p.stderr.read().decode(errors='replace')}")
        return p

    def _probe_result(self, p: subprocess.Popen, timeout: float) -> dict:
        out, err = p.communicate(timeout=timeout)
        if p.returncode != 0:
            raise LinkError(f"probe failed ({p.returncode}): {err.decode(errors='replace')[-2000:]}")
        return json.loads(out.decode().strip().splitlines()[-1])

    def _run_probe(self, side: str, args: list[str], timeout: float) -> dict:
        r = self.run(side, [self.python, os.path.abspath(__file__), *args], timeout=timeout)
        if r.returncode != 0:
            raise LinkError(f"probe {args[0]} failed ({r.returncode}): {r.stderr[-2000:]}")
        return json.loads(r.stdout.strip().splitlines()[-1])

    def tcp_throughput(self, direction: str = "up", seconds: float = 3.0, skip: float = 0.5,
                       port: int = 5201) -> dict:
        """One bulk TCP transfer for ``seconds``; ``mbit_s`` = payload bits the receiver got after its
        first ``skip`` seconds (slow start) / that time. Payload only: the cap counts Ethernet frames,
        so expect about ``rate * 1448 / 1514`` with TCP timestamps."""
        src, dst, addr = self._ends(direction)
        sink = self._probe(dst, ["tcp-sink", "--bind", addr, "--port", str(port), "--skip", str(skip)])
        self._run_probe(src, ["tcp-source", "--connect", addr, "--port", str(port), "--seconds", str(seconds)],
                        timeout=seconds + 60)
        return {"direction": direction, **self._probe_result(sink, timeout=60)}

    def connect_rtt(self, n: int = 15, port: int = 5202) -> list[float]:
        """``n`` TCP connects robot -> service (SYN to SYN-ACK: one round trip), ms each."""
        lst = self._probe("server", ["listen", "--bind", self.server_addr, "--port", str(port)])
        try:
            return self._run_probe("robot", ["connect-rtt", "--connect", self.server_addr, "--port", str(port),
                                             "--n", str(n)], timeout=60 + 3 * n)["rtt_ms"]
        finally:
            lst.stdin.close()
            _stop(lst, 5)

    def udp_loss(self, direction: str = "up", n: int = 2000, size: int = 200, pps: Optional[float] = None,
                 port: int = 5203) -> dict:
        """``n`` numbered UDP datagrams of ``size`` bytes at ``pps`` (default: 2000/s, or half the cap of
        that direction if less, so the tbf buffer never overflows); how many arrived."""
        src, dst, addr = self._ends(direction)
        if pps is None:
            cap = self.profile.up_mbit if direction == "up" else self.profile.down_mbit
            frame = size + 8 + 20 + 14  # UDP, IPv4, Ethernet headers
            pps = 2000.0 if cap is None else min(2000.0, 0.5 * cap * 1e6 / 8 / frame)
        sink = self._probe(dst, ["udp-sink", "--bind", addr, "--port", str(port)])
        sent = self._run_probe(src, ["udp-burst", "--connect", addr, "--port", str(port), "--n", str(n),
                                     "--size", str(size), "--pps", str(pps)], timeout=60 + n / pps)
        got = self._probe_result(sink, timeout=60)
        return {"direction": direction, "sent": sent["sent"], "received": got["received"],
                "lost": sent["sent"] - got["received"], "lost_fraction": 1 - got["received"] / sent["sent"]}

    # ---- building

    def _build(self) -> None:
        prof = self.profile
        for ns in self.namespaces:
            _ip(["netns", "add", ns])
            # no IPv6 (no stray router solicitations / DAD through the relay), then the profile's TCP
            self._sysctl(ns, {"net/ipv6/conf/all/disable_ipv6": "1", "net/ipv6/conf/default/disable_ipv6": "1"})
        srv, rob = self.ns["server"], self.ns["robot"]
        if prof.relay:
            rly = self.ns["relay"]
            _ip(["link", "add", "rob0", "netns", rob, "type", "veth", "peer", "name", "rr0", "netns", rly])
            _ip(["link", "add", "srv0", "netns", srv, "type", "veth", "peer", "name", "rs0", "netns", rly])
        else:
            _ip(["link", "add", "rob0", "netns", rob, "type", "veth", "peer", "name", "srv0", "netns", srv])
        mac = {}
        for side, addr in (("server", self.server_addr), ("robot", self.robot_addr)):
            ns, dev = self.ns[side], self.dev[side]
            _ip(["-n", ns, "link", "set", "lo", "up"])
            _ip(["-n", ns, "link", "set", dev, "mtu", str(MTU)])
            _ip(["-n", ns, "addr", "add", f"{addr}/30", "dev", dev])
            mac[side] = json.loads(_ip(["-n", ns, "-j", "link", "show", "dev", dev]).stdout)[0]["address"]
        if prof.relay:  # real frames of at most the MTU with full checksums, for the relay to re-send
            for side in self.SIDES:
                self._helper(self.ns[side], ["offload", self.dev[side]])
            self._helper(self.ns["relay"], ["offload", "rr0", "rs0"])
        for side, other, other_addr in (("server", "robot", self.robot_addr), ("robot", "server", self.server_addr)):
            ns, dev = self.ns[side], self.dev[side]
            _ip(["-n", ns, "neigh", "replace", other_addr, "lladdr", mac[other], "nud", "permanent", "dev", dev])
            if prof.tcp_cc:
                try:
                    self._sysctl(ns, {"net/ipv4/tcp_congestion_control": prof.tcp_cc})
                except LinkError as exc:
                    with open("/proc/sys/net/ipv4/tcp_allowed_congestion_control") as f:
                        allowed = f.read().strip()
                    raise LinkError(f"TCP congestion control {prof.tcp_cc!r} cannot be set in a namespace here: "
                                    f"only the host's tcp_allowed_congestion_control ({allowed}) can") from exc
        if prof.relay:
            rly = self.ns["relay"]
            for dev, rate in (("rs0", prof.up_mbit), ("rr0", prof.down_mbit)):
                _ip(["-n", rly, "link", "set", dev, "mtu", str(MTU), "promisc", "on", "up"])
                if rate is not None:
                    _tc(["-n", rly, "qdisc", "replace", "dev", dev, "root", *tbf_args(rate, prof.queue_ms)])
            self._start_relay()
        for side in self.SIDES:
            _ip(["-n", self.ns[side], "link", "set", self.dev[side], "up"])

    def _sysctl(self, ns: str, values: dict) -> None:
        args = [a for k, v in values.items() for a in (k, v)]
        self._helper(ns, ["sysctl", *args])

    def _helper(self, ns: str, args: list[str]) -> None:
        r = subprocess.run(["ip", "netns", "exec", ns, self.python, os.path.abspath(__file__), *args],
                           capture_output=True, text=True, timeout=30)
        if r.returncode != 0:
            raise LinkError(f"helper {args} in {ns} failed: {r.stderr.strip() or r.stdout.strip()}")

    def _start_relay(self) -> None:
        prof = self.profile
        cmd = [self.python, os.path.abspath(__file__), "relay", "--robot-dev", "rr0", "--server-dev", "rs0",
               "--delay-ms", str(prof.delay_ms), "--loss", str(prof.loss)]
        if self.seed is not None:
            cmd += ["--seed", str(self.seed)]
        self._relay = subprocess.Popen(["ip", "netns", "exec", self.ns["relay"], *cmd], stdin=subprocess.PIPE,
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
                                       preexec_fn=_death_signal())
        line = self._relay.stdout.readline()
        if self.relay_nice:  # the link must not queue behind the endpoints' CPU work (it needs little CPU)
            try:
                os.setpriority(os.PRIO_PROCESS, self._relay.pid, os.getpriority(os.PRIO_PROCESS, 0) + self.relay_nice)
            except OSError:
                pass
        if not line.startswith(b'{"ready"'):
            err = self._relay.stderr.read().decode(errors="replace") if self._relay.poll() is not None else ""
            raise LinkError(f"the relay did not start: {line!r} {err}")


def tbf_args(rate_mbit: float, queue_ms: float) -> list[str]:
    """A tbf at ``rate_mbit`` with a ``queue_ms`` deep buffer (at least 16 full frames); the bucket holds
    2 frames (or 1 ms at the rate), so bursts do not exceed the rate by more than that."""
    bps = rate_mbit * 1e6 / 8
    burst = max(2 * ETH_FRAME_MAX, int(bps * 0.001))
    limit = max(16 * ETH_FRAME_MAX, int(bps * queue_ms / 1000.0))
    return ["tbf", "rate", f"{int(rate_mbit * 1e6)}bit", "burst", str(burst), "limit", str(limit)]


def _ip(args: list[str]) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        raise LinkError(f"ip {' '.join(args)}: {r.stderr.strip()}")
    return r


def _tc(args: list[str]) -> subprocess.CompletedProcess:
    r = subprocess.run(["tc", *args], capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        raise LinkError(f"tc {' '.join(args)}: {r.stderr.strip()}")
    return r


def _stop(p: subprocess.Popen, grace: float = 10.0) -> None:
    if p.poll() is not None:
        return
    for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(p.pid, sig)
        except (ProcessLookupError, PermissionError):
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                pass
        try:
            p.wait(wait)
            return
        except subprocess.TimeoutExpired:
            continue


# --------------------------------------------------------------------------- in-namespace helpers

SIOCETHTOOL = 0x8946
# legacy per-feature ethtool commands (still served by the kernel: net/ethtool/ioctl.c)
ETHTOOL_SET = {"rx": 0x15, "tx": 0x17, "sg": 0x19, "tso": 0x1F, "gso": 0x24, "gro": 0x2C}
ETHTOOL_GET = {"rx": 0x14, "tx": 0x16, "sg": 0x18, "tso": 0x1E, "gso": 0x23, "gro": 0x2B}


def _ethtool(sock: socket.socket, dev: str, cmd: int, data: int = 0) -> int:
    buf = ctypes.create_string_buffer(struct.pack("II", cmd, data))
    ifr = struct.pack("16sP", dev.encode(), ctypes.addressof(buf)).ljust(40, b"\0")
    fcntl.ioctl(sock.fileno(), SIOCETHTOOL, ifr)
    return struct.unpack("II", buf.raw[:8])[1]


def offload_off(devs: list[str]) -> dict:
    """Switch off tx checksum, scatter-gather, TSO, GSO and GRO on ``devs`` (this namespace's)."""
    out = {}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for dev in devs:
            for feat in ("gro", "gso", "tso", "sg", "tx"):
                try:
                    _ethtool(s, dev, ETHTOOL_SET[feat], 0)
                except OSError as exc:
                    if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                        raise
            out[dev] = {f: _ethtool(s, dev, ETHTOOL_GET[f]) for f in ("tx", "sg", "tso", "gso", "gro")}
            if any(out[dev].values()):
                raise OSError(f"offloads still on for {dev}: {out[dev]}")
    return out


def set_sysctls(pairs: list[str]) -> None:
    for k, v in zip(pairs[::2], pairs[1::2]):
        with open(f"/proc/sys/{k}", "w") as f:
            f.write(v)


# --------------------------------------------------------------------------- the relay

ETH_P_ALL = 0x0003
SOL_PACKET = 263
PACKET_STATISTICS = 6
PACKET_IGNORE_OUTGOING = 23
PACKET_OUTGOING = 4


class _Dir:
    __slots__ = ("name", "rx", "tx", "q", "frames", "bytes", "random_drops", "queue_drops", "max_frame",
                 "oversize", "rx_frames")

    def __init__(self, name, rx, tx):
        self.name, self.rx, self.tx = name, rx, tx
        self.q: collections.deque = collections.deque()
        self.frames = self.bytes = self.random_drops = self.queue_drops = self.max_frame = 0
        self.oversize = self.rx_frames = 0

    def stats(self) -> dict:
        return {"frames": self.frames, "bytes": self.bytes, "rx_frames": self.rx_frames,
                "random_drops": self.random_drops, "queue_drops": self.queue_drops, "max_frame": self.max_frame,
                "oversize": self.oversize, "queued": len(self.q)}


def _packet_socket(dev: str) -> socket.socket:
    s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
    try:
        s.setsockopt(SOL_PACKET, PACKET_IGNORE_OUTGOING, 1)  # our own sends on this device: not seen
    except OSError:
        pass  # older kernels: filtered by pkttype below
    for opt, force in ((socket.SO_RCVBUF, 33), (socket.SO_SNDBUF, 32)):  # SO_RCVBUFFORCE / SO_SNDBUFFORCE
        try:
            s.setsockopt(socket.SOL_SOCKET, force, 16 << 20)
        except OSError:
            s.setsockopt(socket.SOL_SOCKET, opt, 16 << 20)
    s.bind((dev, ETH_P_ALL))
    s.setblocking(False)
    return s


def run_relay(robot_dev: str, server_dev: str, delay_ms: float, loss: float, seed: Optional[int]) -> int:
    """Bridge ``robot_dev`` and ``server_dev``: each frame, except for a ``loss`` fraction of the IPv4
    ones, is written to the other device ``delay_ms`` after it arrived. Reads ``stats`` lines on stdin
    (answers one JSON line each), exits at end of stdin."""
    rng = random.Random(seed)
    delay = delay_ms / 1000.0
    a, b = _packet_socket(robot_dev), _packet_socket(server_dev)
    up, down = _Dir("up", a, b), _Dir("down", b, a)
    by_fd = {a.fileno(): up, b.fileno(): down}
    stdin = sys.stdin.buffer.raw
    fds = [a.fileno(), b.fileno(), stdin.fileno()]
    sys.stdout.write(json.dumps({"ready": True, "pid": os.getpid()}) + "\n")
    sys.stdout.flush()
    inbuf = b""
    kernel_drops = {"up": 0, "down": 0}
    dirs = (up, down)
    mono = time.monotonic
    while True:
        due = [d.q[0][0] for d in dirs if d.q]
        # select(): microsecond timeouts (epoll's are whole milliseconds, rounded up)
        timeout = max(0.0, min(due) - mono()) if due else None
        readable, _, _ = select.select(fds, [], [], timeout)
        for fd in readable:
            d = by_fd.get(fd)
            if d is None:  # stdin
                chunk = os.read(stdin.fileno(), 4096)
                if not chunk:
                    return 0
                inbuf += chunk
                while b"\n" in inbuf:
                    line, inbuf = inbuf.split(b"\n", 1)
                    if line.strip() == b"stats":
                        for dd, s in ((up, a), (down, b)):
                            raw = s.getsockopt(SOL_PACKET, PACKET_STATISTICS, 8)
                            kernel_drops[dd.name] += struct.unpack("II", raw)[1]  # reading resets them
                        doc = {dd.name: {**dd.stats(), "rx_kernel_drops": kernel_drops[dd.name]} for dd in dirs}
                        sys.stdout.write(json.dumps(doc) + "\n")
                        sys.stdout.flush()
                continue
            now = mono()
            while True:
                try:
                    frame, addr = d.rx.recvfrom(65536)
                except BlockingIOError:
                    break
                if addr[2] == PACKET_OUTGOING:
                    continue
                d.rx_frames += 1
                n = len(frame)
                if n > d.max_frame:
                    d.max_frame = n
                if n > ETH_FRAME_MAX:
                    d.oversize += 1
                    continue
                # IPv4 only is subject to loss (ethertype 0x0800); neighbours are static, so no ARP is needed
                if loss and frame[12:14] == b"\x08\x00" and rng.random() < loss:
                    d.random_drops += 1
                    continue
                d.q.append((now + delay, frame))
        now = mono()
        for d in dirs:
            q = d.q
            while q and q[0][0] <= now:
                _, frame = q.popleft()
                try:
                    d.tx.send(frame)
                    d.frames += 1
                    d.bytes += len(frame)
                except (BlockingIOError, OSError) as exc:  # ENOBUFS: the tbf buffer is full (tail drop)
                    if isinstance(exc, BlockingIOError) or exc.errno in (errno.ENOBUFS, errno.EAGAIN):
                        d.queue_drops += 1
                    else:
                        raise


def verify(spec: "str | Profile", *, seconds: float = 4.0, n_rtt: int = 20, n_udp: int = 2000,
           seed: Optional[int] = 1) -> dict:
    """Measure a profile's link as built: bulk TCP goodput each way, TCP connect round trips, UDP loss
    each way, with the relay's own counts and the load average."""
    load0 = os.getloadavg()
    with Link(spec, seed=seed) as link:
        prof = link.profile
        up = link.tcp_throughput("up", seconds)
        down = link.tcp_throughput("down", seconds)
        rtt = sorted(link.connect_rtt(n_rtt))
        udp = [link.udp_loss(d, n_udp) for d in ("up", "down")]
        relay = link.relay_stats()
        info = link.info()
    exp = {d: None if r is None else r * 1448 / 1514 for d, r in (("up", prof.up_mbit), ("down", prof.down_mbit))}
    return {"profile": prof.name, "describe": prof.describe(), "tcp_cc": info["tcp_cc"],
            "tcp_mbit_s": {"up": up["mbit_s"], "down": down["mbit_s"]}, "tcp_payload_mbit_s_at_cap": exp,
            "connect_rtt_ms": {"min": rtt[0], "p50": rtt[len(rtt) // 2], "max": rtt[-1], "n": len(rtt),
                               "expected": 2 * prof.delay_ms},
            "udp_lost_fraction": {u["direction"]: u["lost_fraction"] for u in udp}, "udp_sent_each_way": n_udp,
            "loss_expected": prof.loss, "relay": relay, "load_average": [load0, os.getloadavg()]}


# --------------------------------------------------------------------------- probe programs (in-namespace)


def _listening(**kw) -> None:
    sys.stdout.write(json.dumps({"listening": True, **kw}) + "\n")
    sys.stdout.flush()


def probe_tcp_sink(bind: str, port: int, skip: float) -> dict:
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((bind, port))
    srv.listen(1)
    srv.settimeout(60)
    _listening(port=port)
    conn, _ = srv.accept()
    conn.settimeout(60)
    total = 0
    t_first = t_last = None
    base = None  # (t, bytes) once skip seconds have passed
    while True:
        data = conn.recv(1 << 16)
        now = time.monotonic()
        if not data:
            break
        if t_first is None:
            t_first = now
        total += len(data)
        t_last = now
        if base is None and now - t_first >= skip:
            base = (now, total)
    conn.close()
    if base is None or t_last <= base[0]:
        raise SystemExit("the transfer was shorter than the skip")
    span = t_last - base[0]
    return {"bytes": total, "seconds": t_last - t_first, "measured_seconds": span,
            "mbit_s": (total - base[1]) * 8 / span / 1e6}


def probe_tcp_source(addr: str, port: int, seconds: float) -> dict:
    s = socket.create_connection((addr, port), timeout=30)
    chunk = b"\0" * (1 << 16)
    end = time.monotonic() + seconds
    sent = 0
    while time.monotonic() < end:
        s.sendall(chunk)
        sent += len(chunk)
    s.shutdown(socket.SHUT_WR)
    s.settimeout(60)
    s.recv(1)  # the sink closes once it has everything
    s.close()
    return {"sent": sent}


def probe_listen(bind: str, port: int) -> dict:
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((bind, port))
    srv.listen(1024)  # the kernel completes handshakes into the backlog: no accept() needed
    _listening(port=port)
    sys.stdin.buffer.read()  # until the harness closes stdin
    return {}


def probe_connect_rtt(addr: str, port: int, n: int) -> dict:
    out = []
    for _ in range(n):
        s = socket.socket()
        s.settimeout(30)
        t0 = time.perf_counter()
        s.connect((addr, port))
        out.append((time.perf_counter() - t0) * 1000.0)
        s.close()
        time.sleep(0.01)
    return {"rtt_ms": out}


def probe_udp_sink(bind: str, port: int, idle: float = 1.5) -> dict:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    s.bind((bind, port))
    _listening(port=port)
    s.settimeout(60)
    seqs = set()
    while True:
        try:
            data = s.recv(65536)
        except socket.timeout:
            break
        if data.startswith(b"END"):
            s.settimeout(idle)  # stragglers still in the relay's delay line
            continue
        seqs.add(struct.unpack("!I", data[:4])[0])
    return {"received": len(seqs)}


def probe_udp_burst(addr: str, port: int, n: int, size: int, pps: float) -> dict:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    pad = b"\0" * max(0, size - 4)
    t0 = time.monotonic()
    for i in range(n):
        delay = t0 + i / pps - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        s.sendto(struct.pack("!I", i) + pad, (addr, port))
    for _ in range(20):  # the end marker may be lost too
        s.sendto(b"END", (addr, port))
        time.sleep(0.005)
    return {"sent": n}


# --------------------------------------------------------------------------- command line (in-namespace)


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("relay", help="run the L2 relay (inside the relay namespace)")
    r.add_argument("--robot-dev", required=True)
    r.add_argument("--server-dev", required=True)
    r.add_argument("--delay-ms", type=float, default=0.0)
    r.add_argument("--loss", type=float, default=0.0)
    r.add_argument("--seed", type=int, default=None)
    o = sub.add_parser("offload", help="switch the offloads of these devices off (inside their namespace)")
    o.add_argument("devs", nargs="+")
    s = sub.add_parser("sysctl", help="write /proc/sys/KEY VALUE pairs (inside a namespace)")
    s.add_argument("pairs", nargs="+")
    sub.add_parser("cleanup", help="remove namespaces left by dead runs")
    v = sub.add_parser("verify", help="build each profile's link and measure it: TCP rate each way, connect "
                                      "round trip, UDP loss each way (JSON lines)")
    v.add_argument("profiles", nargs="*", default=list(PROFILES))
    v.add_argument("--seconds", type=float, default=4.0, help="each bulk TCP transfer")
    v.add_argument("--rtt", type=int, default=20, help="TCP connects")
    v.add_argument("--udp", type=int, default=2000, help="UDP datagrams each way")
    for name in ("tcp-sink", "tcp-source", "listen", "connect-rtt", "udp-sink", "udp-burst"):
        pp = sub.add_parser(name, help="a link probe (Link.tcp_throughput / connect_rtt / udp_loss)")
        pp.add_argument("--bind")
        pp.add_argument("--connect")
        pp.add_argument("--port", type=int, required=True)
        pp.add_argument("--seconds", type=float, default=3.0)
        pp.add_argument("--skip", type=float, default=0.5)
        pp.add_argument("--n", type=int, default=10)
        pp.add_argument("--size", type=int, default=200)
        pp.add_argument("--pps", type=float, default=2000.0)
    a = ap.parse_args(argv)
    probes = {"tcp-sink": lambda: probe_tcp_sink(a.bind, a.port, a.skip),
              "tcp-source": lambda: probe_tcp_source(a.connect, a.port, a.seconds),
              "listen": lambda: probe_listen(a.bind, a.port),
              "connect-rtt": lambda: probe_connect_rtt(a.connect, a.port, a.n),
              "udp-sink": lambda: probe_udp_sink(a.bind, a.port),
              "udp-burst": lambda: probe_udp_burst(a.connect, a.port, a.n, a.size, a.pps)}
    if a.cmd in probes:
        print(json.dumps(probes[a.cmd]()), flush=True)
        return 0
    if a.cmd == "relay":
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
        return run_relay(a.robot_dev, a.server_dev, a.delay_ms, a.loss, a.seed)
    if a.cmd == "offload":
        print(json.dumps(offload_off(a.devs)))
        return 0
    if a.cmd == "sysctl":
        set_sysctls(a.pairs)
        return 0
    if a.cmd == "verify":
        for spec in a.profiles:
            print(json.dumps(verify(spec, seconds=a.seconds, n_rtt=a.rtt, n_udp=a.udp)), flush=True)
        return 0
    if a.cmd == "cleanup":
        print("\n".join(cleanup_stale()))
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
