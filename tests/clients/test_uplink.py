"""The adaptive uplink's estimator and policy (clients/silica_client/uplink.py) on a scripted clock and link:
the throughput from busy periods, the step rule, the costs of the rungs, which rung it keeps, leaves and
climbs to, the probes. The kernel meter against a real socket; the stream's use of all this against a
scripted service is tests/clients/test_stream_auto.py, over a capped link tests/link/test_uplink_link.py."""

from __future__ import annotations

import socket
import threading

import pytest

from silica_client import uplink as up

MB = 1e6 / 8  # bytes/s of one Mbit/s


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def busy_period(busy: up.BusyPeriods, t0: float, nbytes: int, rate: float, rtt: float, tick: float = 0.005):
    """A write of ``nbytes`` at ``t0`` on an idle pipe of ``rate`` bytes/s and ``rtt``: the acknowledged
    count the kernel would show every ``tick``; returns when the last byte is acknowledged."""
    busy.start(t0, 0)
    end = t0 + rtt + nbytes / rate
    t = t0
    while True:
        t = min(t + tick, end)
        acked = nbytes if t >= end else int(max(0.0, min(nbytes, (t - t0 - rtt) * rate)))
        busy.sample(t, acked, nbytes - acked, rtt)
        if t >= end:
            return t


def test_a_busy_period_measures_the_rate_less_one_round_trip():
    thr = up.Throughput()
    busy = up.BusyPeriods(thr)
    end = busy_period(busy, 0.0, 384_000, 5 * MB, rtt=0.06)
    assert not busy.busy
    assert thr.rate(end) == pytest.approx(5 * MB, rel=0.02)
    whole = [s for s in thr.segments if s.whole]
    assert len(whole) == 1 and len(thr.segments) == 3  # 0.61 s cut into 0.25 s segments, the last one whole
    assert sum(s.nbytes for s in thr.segments) == 384_000


def test_small_writes_say_nothing_of_the_rate():
    thr = up.Throughput()
    busy = up.BusyPeriods(thr)
    busy_period(busy, 0.0, 8_000, 5 * MB, rtt=0.06)
    assert thr.rate(1.0) is None and thr.newest() is None


def test_a_step_down_is_followed_by_the_newest_segment_alone():
    thr = up.Throughput()
    busy = up.BusyPeriods(thr)
    t = 0.0
    for _ in range(10):  # 50 Mbit/s: 384 KB frames every 0.1 s
        busy_period(busy, t, 384_000, 50 * MB, rtt=0.01)
        t += 0.1
    assert thr.rate(t) == pytest.approx(50 * MB, rel=0.05)
    busy.start(t, 0)  # now 5 Mbit/s: a frame still going after 0.15 s, its partial segment
    busy.sample(t + 0.16, int(0.15 * 5 * MB), 300_000, 0.01)
    assert thr.rate(t + 0.16) == pytest.approx(5 * MB, rel=0.05)


def test_a_short_burst_of_acknowledgements_does_not_move_the_rate():
    """After a loss the cumulative acknowledgement jumps: a part of a period shorter than JUMP_MIN_S is not
    the rate, only a whole period is."""
    thr = up.Throughput()
    for i in range(4):
        thr.add(up.Segment(float(i) * 0.3, 5 * MB * 0.25, 0.25))
    thr.add(up.Segment(1.3, 150_000, 0.03))  # 40 Mbit/s for 30 ms, the pipe still busy
    assert thr.rate(1.3) < 10 * MB
    thr.add(up.Segment(1.6, 150_000, 0.03, whole=True))  # a whole probe at 40 Mbit/s: the link is fast now
    assert thr.rate(1.6) == pytest.approx(40 * MB)


def test_old_segments_age_out_but_the_last_is_kept():
    thr = up.Throughput()
    thr.add(up.Segment(0.0, 5 * MB, 1.0, whole=True))
    thr.add(up.Segment(10.0, 50 * MB * 0.5, 0.5, whole=True))
    assert thr.rate(10.5) == pytest.approx(50 * MB)  # the one of 10 s ago is not blended in
    assert thr.rate(100.0) == pytest.approx(50 * MB)  # stale, but the last known


def test_two_sockets_the_faster_recent_estimate_stands():
    """Right after the frames move to a socket whose TCP had not carried them (idle, or slower so far), its
    measurement is what that sender has found yet: the other socket's recent one stands for LINK_FRESH_S."""
    clock = Clock()
    est = up.Estimator(clock)
    est.kernel = True
    edge = est.link()
    edge.add(up.Segment(clock(), 20 * MB * 0.2, 0.2, whole=True))
    clock.t += 0.5
    est.up.add(up.Segment(clock(), 5 * MB * 0.2, 0.2, whole=True))
    assert est.rate_up() == pytest.approx(20 * MB)
    clock.t += up.LINK_FRESH_S
    assert est.rate_up() == pytest.approx(5 * MB)  # (the edge socket's is older now: the newest one's)
    assert est.fresh(clock() - 2) and not est.fresh(clock())


def test_the_median_is_not_moved_by_one_slow_sample():
    r = up.Recent()
    for x in (0.3, 0.31, 2.5, 0.29):  # a first fusion that compiled its kernels
        r.add(x, 0.0)
    assert r.value == pytest.approx(0.305)


def estimator(clock, *, rate_mbit: float, service_s: float = 0.4, fusion_s: float = 0.08) -> up.Estimator:
    """An estimator that has seen 1280x720 D435-like frames (parts' sizes as measured on glass_gt 080) on a
    link of ``rate_mbit`` each way."""
    est = up.Estimator(clock)
    est.kernel = True
    est.on_parts({"image": 177_000, "image_small": 19_000, "depth": 141_000, "depth_lean": 123_000})
    est.pixels = (1280 * 720, 456 * 256)
    set_rate(est, clock, rate_mbit)
    for mode, down in (("full", 181_000), ("edge_fusion", 30_000), ("edge_fusion", 30_000)):
        est.on_answer(mode, up_bytes=1, down_bytes=down, written=clock() - 1.0, acked=None, received=clock(),
                      service_s=service_s, fusion_s=fusion_s if mode == "edge_fusion" else None)
    est.down.clear()
    return est


def set_rate(est: up.Estimator, clock: Clock, rate_mbit: float) -> None:
    est.up.add(up.Segment(clock(), rate_mbit * MB * 0.5, 0.5, whole=True))


def test_the_costs_of_the_rungs_on_a_5_mbit_link():
    clock = Clock()
    est = estimator(clock, rate_mbit=5)
    c = {m: est.cost(m) for m in up.MODES}
    assert c["full"] == pytest.approx((177_000 + 141_000 + 100) / (5 * MB) + 181_000 / (5 * MB))
    assert c["lean_depth"] == pytest.approx((177_000 + 123_000 + 100) / (5 * MB) + 181_000 / (5 * MB))
    assert c["model_image"] == pytest.approx((19_000 + 123_000 + 100) / (5 * MB) + 181_000 / (5 * MB))
    assert c["edge_fusion"] == pytest.approx((19_000 + 100) / (5 * MB) + 30_000 / (5 * MB) + 0.08)
    assert c["full"] > c["lean_depth"] > c["model_image"] > c["edge_fusion"]
    est.down.append((clock(), 10 * MB))  # a measured downlink of 10 Mbit/s is used while fresh ...
    assert est.cost("full") == pytest.approx((177_000 + 141_000 + 100) / (5 * MB) + 181_000 / (10 * MB))
    clock.t += up.DOWN_FRESH_S + 1
    set_rate(est, clock, 50)  # ... and once old, taken as at least the uplink's
    assert est.rate_down(clock()) == pytest.approx(50 * MB)


def test_the_downlink_is_the_fastest_recent_answer_and_the_first_fusion_is_not_counted():
    """A download time also holds delays outside the service's timings: the fastest recent sample stands."""
    clock = Clock()
    est = up.Estimator(clock)
    for secs in (0.2, 1.5, 0.25):
        est.on_answer("full", up_bytes=384_000, down_bytes=200_000, written=clock() - 2.0,
                      acked=clock() - 0.4 - secs, received=clock(), service_s=0.4)
    assert est.rate_down(clock()) == pytest.approx(200_000 / 0.2)
    for f in (2.0, 0.09, 0.1, 0.11):  # the first fusion compiled its kernels
        est.on_answer("edge_fusion", up_bytes=8_000, down_bytes=30_000, written=clock() - 1.0, acked=None,
                      received=clock(), service_s=0.4, fusion_s=f)
    assert est.fusion_s() == pytest.approx(0.1)


def test_nothing_is_decided_before_anything_is_measured():
    clock = Clock()
    est = up.Estimator(clock)
    pol = up.Policy(est, clock)
    assert pol.decide(up.MODES) == "full" and not pol.switches


def policy_on(rate_mbit: float, **kw):
    clock = Clock()
    est = estimator(clock, rate_mbit=rate_mbit, **kw)
    return clock, est, up.Policy(est, clock)


def test_at_loopback_speed_it_stays_on_full_frames():
    clock, est, pol = policy_on(2000)
    for _ in range(20):
        clock.t += 0.1
        assert pol.decide(up.MODES) == "full"
    assert not pol.switches


def test_at_50_mbit_full_frames_stay():
    clock, est, pol = policy_on(50)
    assert pol.decide(up.MODES) == "full"


def test_at_5_mbit_it_leaves_for_edge_fusion_in_one_switch():
    clock, est, pol = policy_on(5)
    assert pol.decide(up.MODES) == "edge_fusion"
    (sw,) = pol.switches
    assert (sw["from"], sw["to"], sw["why"]) == ("full", "edge_fusion", "leave")
    assert sw["up_mbit_s"] == pytest.approx(5.0) and sw["costs_ms"]["full"] > 700


def test_without_edge_fusion_it_takes_the_leanest_rung_it_has():
    clock, est, pol = policy_on(5)
    assert pol.decide(("full", "lean_depth", "model_image")) == "model_image"


def test_a_rung_that_goes_away_is_replaced_by_the_nearest_leaner_one():
    clock, est, pol = policy_on(5)
    pol.mode = "lean_depth"
    assert pol.decide(("full", "model_image")) == "model_image"
    assert pol.switches[0]["why"] in ("unavailable", "leave")


def test_it_climbs_back_only_after_the_dwell_and_on_a_fresh_measurement():
    clock, est, pol = policy_on(5)
    assert pol.decide(up.MODES) == "edge_fusion"
    clock.t += up.DWELL_S + 0.1
    assert pol.decide(up.MODES) == "edge_fusion"  # no measurement since the switch: nothing to climb on
    est.up.add(up.Segment(clock(), 50 * MB * 0.1, 0.1, whole=True))  # the link is fast now (a probe says)
    assert pol.decide(up.MODES) == "full"
    clock.t += 0.1
    set_rate(est, clock, 5)
    assert pol.decide(up.MODES) == "edge_fusion"  # leaving needs no dwell
    clock.t += 0.1
    est.up.add(up.Segment(clock(), 50 * MB * 0.1, 0.1, whole=True))
    assert pol.decide(up.MODES) == "edge_fusion"  # climbing does: not yet
    assert [s["why"] for s in pol.switches] == ["leave", "climb", "leave"]


def test_after_a_climb_the_new_rung_has_time_to_show_its_rate():
    """Right after a climb the measured rate is what the sender's TCP had found so far: the new rung is
    left only at twice the usual bound for GRACE_S."""
    clock, est, pol = policy_on(5)
    pol.decide(up.MODES)
    clock.t += up.DWELL_S + 0.1
    set_rate(est, clock, 50)
    assert pol.decide(up.MODES) == "full"
    clock.t += 0.1
    set_rate(est, clock, 12)  # the full frames' first measurement: 12 Mbit/s (share ~0.8 of the service time)
    share = est.cost("full") / est.service_s("full")
    assert up.LEAVE_AT < share < 2 * up.LEAVE_AT
    assert pol.decide(up.MODES) == "full"
    clock.t += up.GRACE_S
    set_rate(est, clock, 12)
    assert pol.decide(up.MODES) != "full"


def test_hysteresis_a_rung_between_the_bounds_is_kept():
    """A cost between CLIMB_AT and LEAVE_AT of the service time: neither left nor climbed to."""
    clock, est, pol = policy_on(5)
    pol.mode = "model_image"
    s = est.service_s("full")
    share = est.cost("model_image") / s
    assert share > up.LEAVE_AT  # (at 5 Mbit/s model_image costs too much)
    clock.t += 1
    set_rate(est, clock, 16)
    share = est.cost("model_image") / s
    lean = est.cost("lean_depth") / s
    assert up.CLIMB_AT < lean and share < up.LEAVE_AT
    assert pol.decide(up.MODES) == "model_image"


def test_a_slow_service_tolerates_a_slower_link():
    """The target is a share of the service time: the same 5 Mbit/s link is worth model_image for a
    service that takes 1.5 s a frame."""
    clock, est, pol = policy_on(5, service_s=1.5)
    assert pol.decide(up.MODES) == "model_image"


def test_probes_only_in_edge_fusion_and_every_probe_interval():
    clock, est, pol = policy_on(5)
    assert not pol.want_probe()
    pol.decide(up.MODES)
    assert pol.want_probe()
    pol.probed()
    clock.t += up.PROBE_EVERY_S / 2
    assert not pol.want_probe()
    clock.t += up.PROBE_EVERY_S / 2
    assert pol.want_probe()


def test_edge_fusions_session_is_prepared_once_the_link_costs_something():
    clock, est, pol = policy_on(2000)
    assert not pol.prepare_edge(up.MODES)
    clock, est, pol = policy_on(50, service_s=0.2)
    assert pol.prepare_edge(up.MODES) and not pol.prepare_edge(("full",))


def test_without_the_kernels_view_the_answers_link_time_stands_in():
    """No TCP_INFO: an answer's bytes both ways over its link time (which counts the delay as transfer:
    a lower rate than the link's, never a higher one)."""
    clock = Clock()
    est = up.Estimator(clock)
    est.on_answer("full", up_bytes=384_000, down_bytes=181_000, written=clock() - 1.2, acked=None,
                  received=clock(), service_s=0.4)
    assert est.rate_up() == pytest.approx(565_000 / 0.8)
    assert est.service["results"].value == 0.4 and est.link_s.value == pytest.approx(0.8)


def test_the_download_rate_comes_from_acknowledged_frames():
    clock = Clock()
    est = up.Estimator(clock)
    est.on_answer("full", up_bytes=384_000, down_bytes=200_000, written=clock() - 1.0, acked=clock() - 0.6,
                  received=clock(), service_s=0.4)
    assert est.down[-1][1] == pytest.approx(200_000 / 0.2)
    est.on_answer("edge_fusion", up_bytes=8_000, down_bytes=30_000, written=clock() - 1.0, acked=clock() - 0.6,
                  received=clock(), service_s=0.5)
    assert len(est.down) == 1  # too small a download to time
    assert est.service_s("edge_fusion") == 0.5 and est.service_s("full") == 0.4


def test_the_kernel_meter_counts_what_a_real_socket_delivered():
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    got = []

    def sink():
        c, _ = srv.accept()
        n = 0
        while (b := c.recv(1 << 16)):
            n += len(b)
        got.append(n)

    t = threading.Thread(target=sink, daemon=True)
    t.start()
    cli = socket.create_connection(srv.getsockname())

    class Transport:
        def get_extra_info(self, name):
            return cli if name == "socket" else None

        def get_write_buffer_size(self):
            return 0

    class Conn:
        transport = Transport()

    meter = up.TcpMeter.of(Conn())
    if meter is None:
        pytest.skip("no TCP_INFO on this platform")
    a0, d0, pending0, _ = meter.read()
    cli.sendall(b"x" * 300_000)
    for _ in range(2000):
        acked, delivered, pending, min_rtt = meter.read()
        if acked - a0 >= 300_000:
            break
        threading.Event().wait(0.001)
    assert acked - a0 == 300_000 and delivered >= acked and pending == 0 and 0 <= min_rtt < 0.1
    cli.close()
    t.join(5)
    srv.close()
    assert got == [300_000]


def test_a_rising_throughput_climbs_one_rung_to_find_out_how_far_it_goes():
    """At 5 Mbit/s on edge fusion, the probes then find 9.5 Mbit/s (a sender's TCP finds a higher rate a step
    at a time): not enough for model_image by its cost, but 1.9 x the usual: one rung up, on trial."""
    clock, est, pol = policy_on(5)
    assert pol.decide(up.MODES) == "edge_fusion"
    for _ in range(10):  # settled at 5 Mbit/s
        clock.t += 0.1
        set_rate(est, clock, 5)
        assert pol.decide(up.MODES) == "edge_fusion"
    set_rate(est, clock, 5 * 1.3)  # noise-sized rises do nothing
    assert pol.decide(up.MODES) == "edge_fusion"
    clock.t += 0.1
    set_rate(est, clock, 9.5)
    assert up.CLIMB_AT < est.cost("model_image") / est.service_s("model_image") <= 2 * up.LEAVE_AT
    assert pol.decide(up.MODES) == "model_image"
    assert pol.switches[-1]["why"] == "rise"


def test_a_rung_reached_after_the_link_got_faster_rises_against_the_rate_a_richer_rung_was_left_at():
    """Full frames left at 5 Mbit/s; later, at 11 Mbit/s (the sender's TCP, with model_image's small
    bursts, finds no more), model_image's own usual is 11, but full frames stopped fitting at 5: one rung up."""
    clock, est, pol = policy_on(5)
    assert pol.decide(up.MODES) == "edge_fusion"
    for _ in range(8):  # settled at 5 Mbit/s after leaving full frames
        clock.t += 0.1
        set_rate(est, clock, 5)
        pol.decide(up.MODES)
    assert pol.left["full"][1] == pytest.approx(5 * MB)
    pol._switch("model_image", clock(), "climb")
    modes = []
    for _ in range(12):
        clock.t += 0.1
        set_rate(est, clock, 11)
        modes.append(pol.decide(up.MODES))
    # one rung up, and past lean depth to full frames: with PNG depth they cost about as much (ALIKE)
    assert est.cost("full") <= up.ALIKE * est.cost("lean_depth")
    assert "full" in modes and "lean_depth" not in modes and [s["why"] for s in pol.switches][2] == "rise"
    assert modes.index("full") * 0.1 >= up.RISE_DWELL_S - 0.1  # (not before it was on the rung a while)


def test_a_climb_or_rise_goes_past_a_rung_that_costs_about_as_much_and_no_further():
    """From model_image, with PNG depth lean depth saves only its few KB: one step to full frames; from edge
    fusion model_image costs far less than the image at full size: a rise stops there."""
    clock, est, pol = policy_on(5)
    pol._switch("model_image", clock(), "leave")
    clock.t += up.DWELL_S + 0.1
    set_rate(est, clock, 32.7)  # lean depth under CLIMB_AT, full frames a little over it
    share = {m: est.cost(m) / est.service_s(m) for m in ("full", "lean_depth")}
    assert share["lean_depth"] <= up.CLIMB_AT < share["full"] <= up.LEAVE_AT
    assert pol.decide(up.MODES) == "full" and pol.switches[-1]["why"] == "climb"
    est.parts = up.Parts()  # float metres: their lean form is far leaner, a rung of its own
    est.on_parts({"image": 177_000, "image_small": 19_000, "depth": 3_686_528, "depth_lean": 123_000})
    pol._switch("model_image", clock(), "leave")
    clock.t += up.DWELL_S + 0.1
    set_rate(est, clock, 60)
    assert pol.decide(up.MODES) == "lean_depth"
    clock, est, pol = policy_on(5)
    assert pol.decide(up.MODES) == "edge_fusion"
    for _ in range(10):
        clock.t += 0.1
        set_rate(est, clock, 5)
        pol.decide(up.MODES)
    clock.t += 0.1
    set_rate(est, clock, 20)
    assert pol.decide(up.MODES) == "model_image" and pol.switches[-1]["why"] in ("rise", "climb")


def test_no_rise_is_seen_in_the_transient_of_a_switch():
    clock, est, pol = policy_on(5)
    set_rate(est, clock, 1.5)  # the stall right after a drop
    assert pol.decide(up.MODES) == "edge_fusion"
    for _ in range(3):
        clock.t += 0.1
        set_rate(est, clock, 1.5)
        pol.decide(up.MODES)
    for _ in range(8):
        clock.t += 0.1
        set_rate(est, clock, 3)  # settled at 3 Mbit/s: 2 x the transient's, 1 x its usual
        assert pol.decide(up.MODES) == "edge_fusion"


def test_probes_come_sooner_while_the_link_gets_faster():
    clock, est, pol = policy_on(5)
    pol.decide(up.MODES)
    pol.probed()
    clock.t += up.PROBE_SOON_S + 0.01
    assert not pol.want_probe()  # as fast as before
    set_rate(est, clock, 5 * up.RISE * 1.1)
    assert pol.want_probe()


def test_heavy_float_depth_goes_lean_first_and_the_image_stays_full_size():
    """Float32 metres as the ROS node sends them (``depth_encoding="npy"``: 3.7 MB a 1280x720 frame) on a
    50 Mbit/s link: the same metres losslessly in JPEG XL (``lean_depth``) carry it, the image stays as given;
    at 5 Mbit/s edge fusion; at loopback speed full frames."""
    sizes = {"image": 177_000, "image_small": 19_000, "depth": 1280 * 720 * 4 + 128, "depth_lean": 123_000}
    for rate, want in ((50, "lean_depth"), (5, "edge_fusion"), (2000, "full")):
        clock, est, pol = policy_on(rate)
        est.parts = up.Parts()
        est.on_parts(sizes)
        assert pol.decide(up.MODES) == want, rate
        if want != "full":
            assert pol.switches[-1]["from"] == "full" and pol.switches[-1]["to"] == want
