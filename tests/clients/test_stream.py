"""The robot stream against the real app on a loopback uvicorn: results, latest-wins, expiry,
config errors, ping, and reconnect with the session config re-sent."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest
from client_helpers import make_app
from PIL import Image

from silica_client import AsyncSilicaClient, SilicaClient
from silica_client.stream import StreamConfigError
from silica_harness.loopback import LoopbackServer, free_port
from silica_protocol.wire.io import read_depth, read_image


@pytest.fixture(scope="module")
def frame(data_dir):
    rgb = read_image(data_dir / "rgbd" / "tum_color.png")
    depth = read_depth(data_dir / "rgbd" / "tum_depth_x5000.png", 5000)
    return rgb, depth


def test_sync_stream_results_echo_and_decode(served, frame):
    rgb, depth = frame
    with SilicaClient(served.url).stream(outputs=["mask", "fused_depth"], depth_units="m",
                                         deadline_ms=5000) as s:
        assert s.session_id and s.stream.server_config["outputs"] == ["mask", "fused_depth"]
        evs = []
        for i in range(3):
            t = time.time()
            s.send(rgb, depth, frame_id=f"f{i}", stamp=t)
            ev = s.get(timeout=10)
            assert ev is not None and ev.kind == "result", ev
            assert (ev.seq, ev.frame_id, ev.stamp) == (i, f"f{i}", t)
            evs.append(ev)
    r = evs[-1].result
    assert r.mask.dtype == bool and r.mask.shape == (480, 640)
    assert r.fused_depth.dtype == np.float32
    keep = ~r.mask & np.isfinite(depth)
    np.testing.assert_allclose(r.fused_depth[keep], depth[keep], atol=6e-4)
    assert all(0 < ev.age < 10 for ev in evs) and r.timings.compute > 0


@pytest.mark.parametrize("setting", ["auto", "fixed"])
def test_the_image_at_the_models_size_beside_a_depth_ten_times_larger_is_answered(served, frame, setting):
    """The 64 px test model and 640 px frames: a 10x downsize, beyond the 8x the service accepts beside a
    depth. The model_image rung (forced here, as the auto policy picks it on a loaded loopback) and the fixed
    ``image_size="model"`` send the image at 80 px instead, and the frame is answered at the depth's size."""
    rgb, depth = frame
    kw = {"image_size": "model"} if setting == "fixed" else {}
    with SilicaClient(served.url).stream(outputs=["mask", "fused_depth"], depth_units="m", deadline_ms=5000,
                                         **kw) as s:
        if setting == "auto":
            s.stream.policy.decide = lambda _possible: "model_image"
        s.send(rgb, depth)
        ev = s.get(timeout=10)
    assert ev is not None and ev.kind == "result" and ev.mode == "model_image", ev
    assert ev.result.mask.shape == ev.result.fused_depth.shape == (480, 640)


async def test_latest_wins_every_frame_gets_exactly_one_event(served, frame):
    rgb, _ = frame
    async with AsyncSilicaClient(served.url).stream(outputs=["mask"], deadline_ms=10000) as s:
        seqs = [s.send(rgb) for _ in range(8)]  # a burst, faster than the model: never blocks
        events = []
        while len(events) < 8:
            ev = await s.next_event(timeout=15)
            assert ev is not None, f"only {len(events)} events"
            events.append(ev)
    assert sorted(ev.seq for ev in events) == seqs
    kinds = {ev.seq: ev.kind for ev in events}
    assert kinds[seqs[-1]] == "result"  # the newest frame is always computed
    assert any(k in ("superseded", "dropped") for k in kinds.values())
    assert set(kinds.values()) <= {"result", "superseded", "dropped"}


async def test_expired_frames_are_reported(served):
    # a 1600x1200 noise PNG takes tens of milliseconds to decode alone: over its 1 ms deadline before it
    # can be queued, however fast the rest is
    noise = np.random.default_rng(3).integers(0, 256, (1200, 1600, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(noise).save(buf, format="PNG", compress_level=1)
    async with AsyncSilicaClient(served.url).stream(outputs=["mask"], deadline_ms=1) as s:
        s.send(buf.getvalue())
        ev = await s.next_event(timeout=10)
    assert ev.kind == "expired" and ev.seq == 0


async def test_bad_config_is_refused_at_start(served):
    with pytest.raises(StreamConfigError) as ei:
        async with AsyncSilicaClient(served.url).stream(outputs=["points"]):
            pass
    assert ei.value.error["code"] == "intrinsics_required"


async def test_async_iterator_and_ping(served, frame):
    rgb, _ = frame
    async with AsyncSilicaClient(served.url).stream(outputs=["mask"], formats={"mask": "rle"}) as s:
        assert 0 < await s.ping() < 5
        s.send(rgb, frame_id="x")
        async for ev in s:
            assert ev.kind == "result" and ev.frame_id == "x" and ev.result.meta["mask"]["encoding"] == "rle"
            break


def test_reconnect_resends_the_session_config(small_pipeline, frame):
    rgb, _ = frame
    port = free_port()
    events = []
    srv = LoopbackServer(make_app(small_pipeline), port=port).start()
    s = SilicaClient(srv.url).stream(outputs=["mask"], formats={"mask": "rle"}, deadline_ms=5000,
                                     on_event=events.append)
    s.start()
    try:
        first = s.session_id
        s.send(rgb)
        _wait(lambda: len(events) == 1)
        srv.stop()  # the service goes away under the robot
        _wait(lambda: not s.stream.connected)
        srv = LoopbackServer(make_app(small_pipeline), port=port).start()
        _wait(lambda: s.stream.connected, timeout=20)
        assert s.session_id != first and s.stream.connects == 2
        assert s.stream.server_config["formats"] == {"mask": "rle"}  # the config went again
        s.send(rgb)
        _wait(lambda: len(events) == 2)
        assert [e.kind for e in events] == ["result", "result"]
        assert events[1].result.meta["mask"]["encoding"] == "rle"
    finally:
        s.close()
        srv.stop()


def _wait(cond, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError("condition not met in time")
        time.sleep(0.02)


def test_a_frame_in_flight_when_the_link_drops_is_reported_lost_then_the_stream_recovers(small_pipeline, frame):
    """Wi-Fi goes under the robot while the server computes its frame: exactly one ``lost`` event for
    it, then the stream reconnects by itself and the next frame gets its result."""
    from silica_harness.pipeline_proxy import ProxyPipeline

    rgb, _ = frame
    events = []
    proxy = ProxyPipeline(small_pipeline)
    with LoopbackServer(make_app(proxy)) as srv:
        s = SilicaClient(srv.url).stream(outputs=["mask"], deadline_ms=10000, on_event=events.append)
        s.start()
        try:
            proxy.hold()
            s.send(rgb)
            _wait(lambda: s.stream.stats["sent"] == 1)
            proxy.wait_entered()  # the server is computing it (and keeps at it until released)
            s.stream._loop.call_soon_threadsafe(s.stream._ws.transport.abort)  # the link dies, no close frame
            _wait(lambda: len(events) == 1)
            assert events[0].kind == "lost" and s.stream.stats["lost"] == 1 and events[0].seq == 0
            proxy.release()
            _wait(lambda: s.stream.connected, timeout=20)
            assert s.stream.connects == 2
            s.send(rgb)
            _wait(lambda: len(events) == 2, timeout=20)
            assert events[1].kind == "result"
        finally:
            s.close()


def test_transient_refusal_is_retried_until_the_service_has_room(small_pipeline, frame):
    rgb, _ = frame
    with LoopbackServer(make_app(small_pipeline, max_streams=1)) as srv:
        first = SilicaClient(srv.url).stream(outputs=["mask"])
        first.start()
        second = SilicaClient(srv.url).stream(outputs=["mask"], connect_timeout=15)
        import threading

        opened = threading.Thread(target=second.start)
        opened.start()  # refused with too_many_streams, retried with backoff
        refused = srv.wait_metric("silica_rejected_total", 2, labels='{reason="too_many_streams"}', timeout=30)
        assert refused >= 2  # refused, came back, refused again: still waiting for room
        assert not (second.stream and second.stream.connected)
        first.close()  # room now
        opened.join(15)
        assert second.stream.connected
        second.send(rgb)
        ev = second.get(timeout=10)
        assert ev.kind == "result"
        second.close()


def test_unauthorized_stream_is_final(small_pipeline):
    with LoopbackServer(make_app(small_pipeline, api_keys="k")) as srv:
        with pytest.raises(StreamConfigError) as ei:
            SilicaClient(srv.url).stream(outputs=["mask"]).start()
        assert ei.value.error["code"] == "unauthorized"
        s = SilicaClient(srv.url, api_key="k").stream(outputs=["mask"])
        s.start()
        assert s.stream.connected
        s.close()
