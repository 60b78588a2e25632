"""clients/ros2/silica_ros/sync.py: the node's approximate-time policy (no rclpy needed), slop edges on
both sides, a 15 Hz camera paired on arrival, and a lost frame that must not shift the pairing."""

from __future__ import annotations

import pytest
from silica_ros.sync import ApproximateTime

MS = 1_000_000
PERIOD = 66_666_667  # 15 Hz


class Sets(list):
    def __call__(self, *msgs):
        self.append(msgs)


def policy(slop_s=0.1, queue_size=2, topics=2):
    got = Sets()
    return ApproximateTime(topics, slop_s, queue_size, got), got


@pytest.mark.parametrize("offset, paired", [(100 * MS, True), (100 * MS + 1, False),
                                            (-100 * MS, True), (-100 * MS - 1, False)])
def test_both_edges_of_the_slop_window(offset, paired):
    sync, got = policy(0.1)
    sync.add(0, 10**9, "c0")
    sync.add(1, 10**9 + offset, "d0")
    sync.add(0, 3 * 10**9, "c1")  # later frames, far away: they settle the first pair, or not
    sync.add(1, 3 * 10**9, "d1")
    assert got == ([("c0", "d0"), ("c1", "d1")] if paired else [("c1", "d1")])
    assert sync.counts["dropped"] == (0 if paired else 2)


def test_a_15hz_camera_is_paired_as_each_capture_completes():
    sync, got = policy()
    for k in range(20):
        sync.add(0, k * PERIOD, f"c{k}")
        sync.add(1, k * PERIOD + 3 * MS, f"d{k}")  # depth stamped 3 ms after its colour
        # the first pair waits for the next colour frame (it teaches the policy the interval); from then on
        # each pair leaves as soon as its second half arrives
        assert len(got) == (0 if k == 0 else k + 1)
    assert got == [(f"c{k}", f"d{k}") for k in range(20)]
    assert sync.counts == {"sets": 20, "dropped": 0, "late": 0}


def test_a_lost_depth_frame_does_not_shift_the_pairing_when_depth_arrives_first():
    sync, got = policy()
    for k in range(6):
        if k != 3:  # depth of capture 3 is lost
            sync.add(1, k * PERIOD + 3 * MS, f"d{k}")
        sync.add(0, k * PERIOD, f"c{k}")
    # c3 waited for a partner that never came: d4 was nearer to c4 (within the slop of both)
    assert got == [(f"c{k}", f"d{k}") for k in (0, 1, 2, 4, 5)]
    assert sync.counts["dropped"] == 1


def test_the_tightest_set_wins_and_output_stays_in_stamp_order():
    sync, got = policy(0.05, queue_size=3)
    sync.add(0, 0, "c0")
    sync.add(0, 40 * MS, "c1")
    sync.add(1, 38 * MS, "d0")  # within the slop of both colour frames; c1 is nearer
    sync.add(0, 500 * MS, "c2")
    assert got == []  # a depth frame nearer to c1 could still come
    sync.add(1, 500 * MS, "d1")
    assert got == [("c1", "d0"), ("c2", "d1")]
    assert sync.counts["dropped"] == 1  # c0 is older than what was emitted
    sync.add(0, 20 * MS, "old")  # older than an emitted frame: refused
    sync.add(0, 500 * MS, "again")  # a stamp already queued: refused
    assert sync.counts["late"] == 2


def test_queue_size_bounds_what_waits():
    sync, got = policy(0.01, queue_size=2)
    for k in range(5):
        sync.add(0, k * PERIOD, k)
    assert got == [] and sync.counts["dropped"] == 3


def test_three_topics():
    sync, got = policy(0.02, queue_size=2, topics=3)
    for k in range(4):
        sync.add(2, k * PERIOD + 5 * MS, f"i{k}")
        sync.add(0, k * PERIOD, f"c{k}")
        sync.add(1, k * PERIOD + 2 * MS, f"d{k}")
    assert got == [(f"c{k}", f"d{k}", f"i{k}") for k in range(4)]


def test_bad_settings_are_refused():
    for args, match in [((1, 0.1, 2), "two topics"), ((2, -0.1, 2), "slop"), ((2, 0.1, 0), "queue_size")]:
        with pytest.raises(ValueError, match=match):
            ApproximateTime(*args, on_set=print)


def test_the_handoff_never_waits_and_the_worker_gets_the_newest():
    import threading

    from silica_ros.handoff import LatestHandoff

    gate, done, got = threading.Event(), threading.Event(), []

    def work(item):
        gate.wait(5)
        got.append(item)
        if item == "boom":
            raise RuntimeError("bad triple")
        if item == 3:
            done.set()

    h = LatestHandoff(work)
    h.put(0)  # taken by the worker, which then waits on the gate
    while h.counts["taken"] < 1:
        pass
    for i in (1, 2, 3):  # put() returns at once; 1 and 2 are replaced by 3 before the worker is free
        h.put(i)
    gate.set()
    assert done.wait(5)
    assert got == [0, 3] and h.counts == {"taken": 2, "replaced": 2, "failed": 0}
    h.put("boom")  # a failing item is counted and the worker goes on
    while h.counts["failed"] < 1:
        pass
    assert "RuntimeError: bad triple" in h.last_error
    h.close()
