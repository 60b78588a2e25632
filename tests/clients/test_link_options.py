"""The stream options for a real-world link (issue #14), against the real app on loopback: the in-flight
window, lean depth uplinks, a downsized image, and edge fusion equal to server-side fusion."""

from __future__ import annotations

import asyncio
import threading

import numpy as np
import pytest
from client_helpers import BOUND_S, async_wait_until, make_app
from PIL import Image

from silica_client import SilicaClient
from silica_client.stream import AsyncStream
from silica_harness.loopback import LoopbackServer
from silica_harness.pipeline_proxy import ProxyPipeline
from silica_protocol.maths.geometry import Intrinsics, backproject
from silica_protocol.wire import codecs

H, W = 120, 160
K = (150.0, 150.0, 80.0, 60.0)


@pytest.fixture(scope="module")
def frame(shared_data):
    """A real RGB-D frame (ClearGrasp 080), downscaled to 160x120; depth in millimetres (uint16)."""
    rgb = np.asarray(Image.open(shared_data / "glass_gt" / "cleargrasp_080_rgb.jpg").convert("RGB")
                     .resize((W, H), Image.BILINEAR))
    mm = np.asarray(Image.open(shared_data / "glass_gt" / "cleargrasp_080_depth_sensor_mm.png"))
    mm = np.asarray(Image.fromarray(mm).resize((W, H), Image.NEAREST), dtype=np.uint16)
    return rgb, mm


@pytest.fixture(scope="module")
def gated(small_pipeline):
    """The real app whose model a test can hold (a gate, not a delay): frames pile up while it is held."""
    proxy = ProxyPipeline(small_pipeline, gate_timeout=BOUND_S)
    with LoopbackServer(make_app(proxy)) as srv:
        srv.proxy = proxy
        yield srv


def _window_run(srv, frame, window, n=12):
    """The first frame held inside the model, then ``n - 1`` more sent one after the other (unbounded: each
    once the one before is written); once the older ones have settled on the client (dropped unsent) or the
    server (superseded), the model is let go.
    Returns the largest number in flight seen and every frame's outcome."""
    proxy = srv.proxy

    async def run():
        rgb, mm = frame
        seen, kinds = 0, {}
        entered = len(proxy.calls)
        proxy.hold()
        try:
            async with AsyncStream(srv.url, outputs=["mask"], depth_units="mm", max_in_flight=window,
                                   deadline_ms=60000) as s:
                s.send(rgb, mm)
                await async_wait_until(lambda: len(proxy.calls) == entered + 1, "the first frame in the model")
                for i in range(2, n + 1):
                    s.send(rgb, mm)
                    for _ in range(5):  # let the sender run
                        await asyncio.sleep(0)
                    if window is None:  # the next frame comes once this one is written (the outbox has one slot)
                        await async_wait_until(lambda: s.stats["sent"] == i, f"frame {i} written")
                    seen = max(seen, s.in_flight)
                if window == 1:  # the window stayed full: the newest frame waits in the outbox, the others dropped
                    assert s.stats["sent"] == 1 and s.stats["dropped"] == n - 2, s.stats
                else:  # every frame written: the server supersedes each queued one with the next
                    await async_wait_until(lambda: s.stats["superseded"] == n - 2, "stale frames superseded")
                    assert s.stats["dropped"] == 0, s.stats
                seen = max(seen, s.in_flight)
                assert len(proxy.calls) == entered + 1  # nothing else reached the model meanwhile
                proxy.release()
                # the held frame's and the newest frame's results, before closing (close(drain) once missed a frame
                # being encoded: test_close_accounts_for_a_frame_that_is_being_encoded)
                await async_wait_until(lambda: s.stats["result"] == 2, "both results")
                await s.close(drain=0.5)
        finally:
            proxy.release()
        async for ev in s:
            kinds[ev.kind] = kinds.get(ev.kind, 0) + 1
        return seen, kinds

    return asyncio.run(run())


def test_the_window_bounds_frames_sent_but_unanswered(gated, frame):
    seen, kinds = _window_run(gated, frame, window=1)
    assert seen == 1
    # newer frames replaced the waiting one: the held frame and the newest are answered, the ten between dropped
    assert kinds == {"result": 2, "dropped": 10}, kinds
    seen, kinds = _window_run(gated, frame, window=None)
    # unbounded: every frame is written as it comes (none dropped here); the server supersedes the stale ones
    assert seen > 1 and kinds == {"result": 2, "superseded": 10}, kinds


@pytest.mark.parametrize("encoding", ["u16.zst", "jxl16", "npy"])
def test_lean_depth_uplinks_give_the_png_result(served, frame, encoding):
    rgb, mm = frame
    with SilicaClient(served.url) as c:
        ref = c.predict(rgb, mm, depth_units="mm", outputs=["mask", "fused_depth"], image_encoding="png")
        got = c.predict(rgb, mm, depth_units="mm", outputs=["mask", "fused_depth"], image_encoding="png",
                        depth_encoding=encoding)
    np.testing.assert_array_equal(got.mask, ref.mask)
    np.testing.assert_array_equal(got.fused_depth, ref.fused_depth)
    assert got.alignment == ref.alignment


def test_an_image_sent_downsized_gives_outputs_at_the_depths_size(served, frame):
    rgb, mm = frame
    small = np.asarray(Image.fromarray(rgb).resize((W // 2, H // 2), Image.BILINEAR))
    with SilicaClient(served.url) as c:
        res = c.predict(small, mm, depth_units="mm", intrinsics=K, outputs=["mask", "fused_depth", "points"],
                        image_encoding="png")
        assert res.mask.shape == (H, W) and res.fused_depth.shape == (H, W) and (res.height, res.width) == (H, W)
        # the intrinsics are the depth's: the cloud is the fused depth back-projected with them
        np.testing.assert_allclose(res.points, backproject(res.fused_depth, Intrinsics(*K)), rtol=1e-5, atol=1e-5)
        wrong = np.zeros((H // 2 + 7, W // 2, 3), np.uint8)  # not the same picture downsized
        with pytest.raises(Exception, match="shape_mismatch"):
            c.predict(wrong, mm, depth_units="mm", image_encoding="png")


def test_edge_fusion_equals_server_side_fusion(served, frame):
    rgb, mm = frame
    sensor = np.where(mm > 0, mm / 1000.0, np.nan).astype(np.float32)

    async def run(**kw):
        async with AsyncStream(served.url, depth_units="mm", intrinsics=K, outputs=["mask", "fused_depth", "points"],
                               image_encoding="png", **kw) as s:
            s.send(rgb, mm)
            ev = await s.next_event(timeout=60)
            return ev, s.server_model

    server, _ = asyncio.run(run())
    edge, model = asyncio.run(run(edge_fusion=True))
    assert server.ok and edge.ok, (server, edge)
    a, b = server.result, edge.result
    assert b.header["edge_fusion"] and "maps" in b.header and b.mask.shape == (H, W)
    # the maps travelled at the model's size and 16 bits: the mask differs at most on pixels within the
    # quantisation of the threshold, and the fit uses (nearly) the same pixels
    differ = a.mask != b.mask
    assert differ.mean() < 0.002
    assert abs(a.alignment.points_used - b.alignment.points_used) <= differ.sum()
    assert b.alignment.scale == pytest.approx(a.alignment.scale, rel=1e-3)
    same = ~differ
    both = np.isfinite(a.fused_depth) & np.isfinite(b.fused_depth) & same
    np.testing.assert_allclose(b.fused_depth[both], a.fused_depth[both], rtol=2e-3)
    np.testing.assert_array_equal(np.isfinite(a.fused_depth)[same], np.isfinite(b.fused_depth)[same])
    outside = same & ~a.mask & np.isfinite(sensor)
    np.testing.assert_array_equal(b.fused_depth[outside], sensor[outside])  # the sensor, untouched
    assert b.points.shape[1] == 3 and abs(len(b.points) - len(a.points)) <= differ.sum()


def test_edge_fusion_sends_only_the_downsized_image(served, frame):
    rgb, mm = frame
    sizes = []

    async def run():
        async with AsyncStream(served.url, depth_units="mm", edge_fusion=True, image_encoding="png") as s:
            orig = s._encode

            def spy(p):
                msg = orig(p)
                sizes.append(msg)
                return msg

            s._encode = spy
            s.send(rgb, mm)
            ev = await s.next_event(timeout=60)
            return ev, s.server_model

    ev, model = asyncio.run(run())
    assert ev.ok and ev.result.fused_depth.shape == (H, W)
    from silica_protocol import wire

    header, blobs = wire.unpack(sizes[0], magic=wire.FRAME_MAGIC)
    assert set(blobs) == {"image"}  # the depth never crossed the link
    img = codecs.decode_image(blobs["image"])
    assert max(img.shape[:2]) == min(max(H, W), model["processing_resolution"])


def test_the_sync_stream_takes_the_same_options(served, frame):
    rgb, mm = frame
    got = threading.Event()
    events = []

    def on_event(ev):
        events.append(ev)
        got.set()

    with SilicaClient(served.url).stream(outputs=["mask", "fused_depth"], depth_units="mm", depth_encoding="u16.zst",
                                         max_in_flight=1, on_event=on_event) as s:
        s.send(rgb, mm)
        assert got.wait(60)
    assert events[0].ok and events[0].result.fused_depth.shape == (H, W)


@pytest.mark.parametrize("transport", ["http", "ws"])
def test_silica_load_sends_the_depth_re_encoded(served, shared_data, transport):
    from silica_client.load import LoadConfig, run_once

    cfg = LoadConfig(url=served.url, images=[shared_data / "nyu" / "nyu_bookstore_160x120_rgb.jpg"], mode="closed",
                     transport=transport, concurrency=1, duration=1.0, outputs="mask,fused_depth", progress=False,
                     depth=shared_data / "nyu" / "nyu_bookstore_160x120_depth_mm.png", depth_encoding="jxl16")
    from silica_client import inputs
    from silica_client.load import _depth_to_send

    sent = _depth_to_send(cfg)  # the PNG's millimetres, which the SDK then encodes as asked
    assert sent.dtype == np.uint16
    assert inputs.encode_depth(sent, depth_scale=1000.0, depth_encoding="jxl16")[0].startswith(codecs.JXL_MAGICS)
    rep = asyncio.run(run_once(cfg))
    ok = rep["status_counts"].get("200" if transport == "http" else "result", 0)
    assert ok >= 1 and ok == rep["completed"], rep["status_counts"]


def test_close_accounts_for_a_frame_that_is_being_encoded(gated, frame):
    """Every frame sent gets exactly one event, also the one being encoded when the stream is closed (here its
    encoding is held until close has returned, past a short drain). A frame being encoded was once neither in
    the outbox nor in flight: close did not wait for it, the sender was cancelled under it, and it got no event."""
    rgb, mm = frame

    async def run():
        events = []
        encoding, go = threading.Event(), threading.Event()
        s = AsyncStream(gated.url, outputs=["mask"], depth_units="mm", deadline_ms=60000, on_event=events.append)
        await s.start()
        real = s._encode

        def held_encode(p):
            encoding.set()
            go.wait(BOUND_S)
            return real(p)

        s._encode = held_encode
        try:
            s.send(rgb, mm)
            await asyncio.to_thread(encoding.wait, BOUND_S)
            await s.close(drain=0.5)
        finally:
            go.set()
        return [e.kind for e in events]

    kinds = asyncio.run(run())
    assert len(kinds) == 1 and kinds[0] in ("result", "lost", "dropped"), kinds
