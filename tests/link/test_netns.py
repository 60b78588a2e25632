"""The link harness (harness/silica_harness/netlink.py) does what it says: rate caps, delay, loss, a real stream
session through it, and nothing left behind. Needs root and iproute2; skipped with the reason elsewhere.

Tolerances are loose enough for a loaded 2-core machine and tight enough that a broken mechanism fails:
without the tbf a transfer runs at hundreds of Mbit/s, without the relay's delay a connect takes well
under a millisecond, and without its loss nothing is lost (the relay's own drop count must also match).
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

from silica_harness import link_robot
from silica_harness.netlink import Link, cleanup_stale, list_namespaces

pytestmark = pytest.mark.netns
REPO = Path(__file__).resolve().parents[2]
OUR_DEVS = {"rob0", "srv0", "rr0", "rs0"}


def root_ns_devices() -> set[str]:
    r = subprocess.run(["ip", "-j", "link", "show"], capture_output=True, text=True, check=True)
    return {d["ifname"] for d in json.loads(r.stdout)}


@pytest.mark.usefixtures("netns")
def test_caps_hold_both_ways_on_wifi_poor():
    """wifi-poor: 5 Mbit/s up, 10 Mbit/s down (with its 30 ms and 1 % loss): a bulk TCP transfer each
    way measures within 20 % of the cap (payload is 1448/1514 of the frames the cap counts)."""
    with Link("wifi-poor", seed=7) as link:
        up = link.tcp_throughput("up", seconds=3.0)
        down = link.tcp_throughput("down", seconds=3.0)
        relay = link.relay_stats()
    assert 4.0 <= up["mbit_s"] <= 6.0, up
    assert 8.0 <= down["mbit_s"] <= 12.0, down
    for d in ("up", "down"):  # real frames, never a GSO super-frame, and the relay kept up
        assert relay[d]["max_frame"] <= 1514 and relay[d]["oversize"] == 0, relay
        assert relay[d]["rx_kernel_drops"] == 0, relay


@pytest.mark.usefixtures("netns")
def test_set_rate_changes_the_cap_of_a_live_link():
    """``tc qdisc change`` mid-run: 20 Mbit/s up, then 4, then no cap, each measured by a bulk transfer."""
    with Link("up=20,down=20,delay=2") as link:
        fast = link.tcp_throughput("up", seconds=2.0)
        link.set_rate("up", 4.0)
        slow = link.tcp_throughput("up", seconds=2.0)
        link.set_rate("both", None)
        free = link.tcp_throughput("up", seconds=2.0)
        assert link.rates == {"up": None, "down": None}
        with pytest.raises(ValueError):
            link.set_rate("sideways", 1.0)
    assert 16.0 <= fast["mbit_s"] <= 24.0, fast
    assert 3.2 <= slow["mbit_s"] <= 4.8, slow
    assert free["mbit_s"] > 40.0, free  # (the relay's own speed: far above any cap here)


@pytest.mark.usefixtures("netns")
def test_delay_holds():
    """A TCP connect (SYN -> SYN-ACK) takes 2 x the one-way delay, and far less without the relay."""
    with Link("delay=25") as link:
        rtt = link.connect_rtt(n=15)
    with Link("loopback") as link:
        base = link.connect_rtt(n=15)
    med = statistics.median(rtt)
    assert 50.0 - 0.5 <= med <= 50.0 + 10.0, rtt
    assert min(rtt) >= 49.5, rtt  # the relay never forwards early
    assert statistics.median(base) < 5.0, base


@pytest.mark.usefixtures("netns")
def test_loss_holds():
    """5 % loss: 2000 UDP datagrams lose 3-7 %, and exactly those the relay says it dropped."""
    with Link("loss=5%", seed=11) as link:
        before = link.relay_stats()["up"]["random_drops"]
        res = link.udp_loss("up", n=2000)
        after = link.relay_stats()["up"]
    assert 0.03 <= res["lost_fraction"] <= 0.07, res
    # the relay also drops ~5 % of the 20 end markers: the datagrams lost are the data frames it dropped
    assert after["random_drops"] - before >= res["lost"] >= after["random_drops"] - before - 20, (res, after)
    assert after["queue_drops"] == 0


@pytest.mark.usefixtures("netns")
def test_stream_session_through_wifi_good(tmp_path):
    """The real service in the service's namespace, the SDK's AsyncStream in the robot's, 320x180 RGB-D
    frames through wifi-good for 5 s: results come back, every byte through the relay."""
    with Link("wifi-good") as link:
        url = f"http://{link.server_addr}:8000"
        env = {k: v for k, v in os.environ.items() if k != "SILICA_MODEL"}
        env.update(SILICA_ACCESS_LOG="false", SILICA_LOG_LEVEL="warning", SILICA_PROCESSING_RESOLUTION="64")
        log = open(tmp_path / "serve.log", "wb")
        srv = link.popen("server", [str(Path(sys.executable).parent / "silica"), "serve", "--host", link.server_addr,
                                    "--port", "8000"], cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
        robot = [sys.executable, "-m", "silica_harness.link_robot", "--url", url]
        ready = link.run("robot", robot + ["--ready-only", "--wait-ready", "120"], cwd=REPO, timeout=150)
        assert ready.returncode == 0, (ready.stderr, (tmp_path / "serve.log").read_text())
        r = link.run("robot", robot + ["--rate", "5", "--duration", "5", "--warmup", "1", "--size", "320x180",
                                       "--iface", "rob0"], cwd=REPO, timeout=120)
        relay = link.relay_stats()
        assert srv.poll() is None
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads(r.stdout.strip().splitlines()[-1][len(link_robot.RESULT_PREFIX):])
    assert doc["frame_shape"] == [180, 320, 3]
    assert doc["results"] >= 3, doc["counts"]
    assert doc["age_ms"]["p50"] > 10.0  # at least the 2 x 5 ms of the link
    assert doc["breakdown_ms"]["server_total"]["n"] == doc["results"]
    assert doc["net"]["tx_bytes"] > doc["results"] * doc["frame_message_bytes"]["p50"] * 0.9
    assert relay["up"]["bytes"] >= doc["net"]["tx_bytes"]  # all of it went through the relay
    assert relay["up"]["max_frame"] <= 1514 and relay["down"]["max_frame"] <= 1514


def test_stream_kwargs_unknown_fail_loudly():
    with pytest.raises(TypeError, match="no_such_option"):
        link_robot.check_stream_kwargs({"no_such_option": 1})
    link_robot.check_stream_kwargs({"outputs": ["mask"], "jpeg_quality": 80})


@pytest.mark.usefixtures("netns")
def test_teardown_leaves_nothing_also_when_the_body_raises():
    with pytest.raises(RuntimeError, match="boom"):
        with Link("wifi-poor") as link:
            names = set(link.namespaces)
            sleeper = link.popen("server", ["sleep", "300"])
            assert names <= set(list_namespaces())
            raise RuntimeError("boom")
    assert sleeper.poll() is not None
    assert not names & set(list_namespaces())
    assert not OUR_DEVS & root_ns_devices()  # no veth end was ever left in the root namespace


@pytest.mark.usefixtures("netns")
def test_sigterm_tears_down_and_cleanup_stale_removes_a_killed_runs_leftovers():
    code = ("import json, sys, time\nfrom silica_harness.netlink import Link\n"
            "link = Link('wifi-good').open()\nprint(json.dumps(link.namespaces), flush=True)\ntime.sleep(120)\n")
    for sig in (signal.SIGTERM, signal.SIGKILL):
        p = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
        try:
            names = set(json.loads(p.stdout.readline()))
            assert names <= set(list_namespaces())
            p.send_signal(sig)
            p.wait(30)
        finally:
            if p.poll() is None:
                p.kill()
        if sig == signal.SIGTERM:  # the harness's handler tears the link down
            assert not names & set(list_namespaces())
        else:  # killed outright: left behind until the next cleanup_stale(), which finds the owner gone
            assert names <= set(list_namespaces())
            removed = cleanup_stale()
            assert names <= set(removed)
            assert not names & set(list_namespaces())


def test_profiles_parse():
    from silica_harness.netlink import PROFILES, Profile

    p = Profile.parse("wifi-poor")
    assert (p.up_mbit, p.down_mbit, p.delay_ms, p.loss) == (5.0, 10.0, 30.0, 0.01)
    c = Profile.parse("up=2,down=10,delay=60,loss=1%")
    assert (c.up_mbit, c.down_mbit, c.delay_ms, c.loss, c.relay) == (2.0, 10.0, 60.0, 0.01, True)
    assert Profile.parse("wifi-poor,loss=0").loss == 0.0
    assert not PROFILES["loopback"].relay
    for bad in ("nope", "up=5,bogus=1", "loss=1.5"):
        with pytest.raises(ValueError):
            Profile.parse(bad)
    with pytest.raises(ValueError):
        Profile.parse("")
