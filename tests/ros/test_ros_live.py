"""silica_client.ros.live.LiveBridge (all of the ROS 2 node but rclpy) against the real app on loopback."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import ros_helpers as rh

from silica_client.ros.live import LiveBridge
from silica_protocol.ros.frames import OUTPUT_TYPES, OUTPUTS
from silica_protocol.ros.messages import build_message


@pytest.fixture(scope="module")
def ts():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


class Published:
    """``publish`` for the bridge: collects what it was given, from the stream's thread."""

    def __init__(self):
        self.items, self.cond = [], threading.Condition()

    def __call__(self, name, fields):
        with self.cond:
            self.items.append((name, fields))
            self.cond.notify_all()


def triple(ts, shot, ns, color="jpeg", depth="cd16"):
    hdr = rh._header(ts, ns, rh.OPTICAL, False)
    dmsg, sensor = rh.depth_message(ts, hdr, shot.depth_mm, depth)
    return rh.color_message(ts, hdr, shot.rgb, color), dmsg, rh.camera_info(ts, hdr, shot.k, shot.depth_mm.shape), \
        sensor


def wait_for(cond, pred, timeout=30.0):
    end = time.monotonic() + timeout
    with cond:
        while not pred():
            left = end - time.monotonic()
            assert left > 0, "timed out"
            cond.wait(left)


def test_a_frame_comes_back_as_every_output_under_its_header(served, ts, shared_data):
    shot = rh.tum(shared_data)
    pub = Published()
    # (max_age_s: the first frame on a loaded 2-core machine can take over the default 1 s: not this test's point)
    with LiveBridge(served.url, pub, image_encoding="png", max_age_s=30.0) as bridge:
        ns = time.time_ns()
        color, depth, info, sensor = triple(ts, shot, ns)
        seq = bridge.submit(color, depth, info)
        assert seq == 0
        wait_for(pub.cond, lambda: len(pub.items) == len(OUTPUTS))
        level, message, values = bridge.diagnostics()
    got = dict(pub.items)
    assert set(got) == set(OUTPUTS)
    for name, fields in got.items():
        assert (fields["header"].ns, fields["header"].frame_id) == (ns, rh.OPTICAL)
        msg = build_message(ts.types, OUTPUT_TYPES[name], fields)  # a real message, that rosbags can serialise
        assert len(ts.serialize_cdr(msg, OUTPUT_TYPES[name])) > 0
    glass = np.frombuffer(got["glass_mask"]["data"].tobytes(), np.uint8).reshape(120, 160) == 255
    fused = np.frombuffer(got["fused_depth"]["data"].tobytes(), "<u2").reshape(120, 160)
    assert got["fused_depth"]["encoding"] == "16UC1"  # compressedDepth 16UC1 in, 16UC1 out
    mm = np.nan_to_num(sensor * 1000).round().astype(np.uint16)
    assert np.array_equal(fused[~glass], mm[~glass])
    assert got["points"]["width"] == int((fused > 0).sum())
    assert level == "OK" and values["published"] == 1 and values["result"] == 1 and values["drops"] == 0
    assert values["connected"] and values["session_id"] and 0 <= values["last_age_s"] < 30
    # the SDK's adaptive uplink (the node's default): at loopback the frame went whole, and the rung is reported
    assert values["uplink"] == "full" and values["results_full"] == 1 and values["results_edge_fusion"] == 0


def test_latest_frame_wins_and_every_frame_is_accounted_for(served, ts, shared_data):
    shot = rh.cleargrasp(shared_data, "080")
    pub = Published()
    with LiveBridge(served.url, pub, outputs=["glass_mask"], deadline_ms=10_000) as bridge:
        frames = [triple(ts, shot, time.time_ns() + i, color="rgb8", depth="16UC1")[:3] for i in range(8)]
        seqs = [bridge.submit(*f) for f in frames]  # a burst faster than the model: submit never waits

        def settled():
            c = bridge.counts
            return sum(c[k] for k in ("result", "dropped", "superseded", "expired", "lost", "error")) == 8

        wait_for(pub.cond, settled)
        _, _, values = bridge.diagnostics()
    assert seqs == list(range(8))
    assert values["drops"] >= 1 and values["result"] + values["drops"] == 8
    assert values["published"] == values["result"] == len(pub.items)
    assert pub.items[-1][1]["header"].ns == frames[-1][0].header.stamp.sec * 10**9 + frames[-1][0].header.stamp.nanosec
    assert not bridge._frames  # nothing left waiting for an event


def test_bad_messages_and_a_missing_service_show_in_the_diagnostics(served, ts, shared_data):
    shot = rh.nyu(shared_data)
    with LiveBridge(served.url, Published()) as bridge:
        color, depth, info, _ = triple(ts, shot, time.time_ns(), color="rgb8", depth="16UC1")
        bad = type(color)(**{**color.__dict__, "encoding": "bayer_rggb8"})
        assert bridge.submit(bad, depth, info) is None
        level, message, values = bridge.diagnostics()
    assert level == "ERROR" and "every frame refused" in message and values["invalid"] == 1
    assert "bayer_rggb8" in values["last_error"]
    dead = LiveBridge("http://127.0.0.1:9", Published(), connect_timeout=1.0)
    assert dead.try_start() is False and "cannot open a stream to http://127.0.0.1:9" in dead.last_error
    assert dead.submit(color, depth, info) is None
    level, message, values = dead.diagnostics()
    assert level == "ERROR" and "not connected" in message and values["not_connected"] == 1
