"""The robot stream's adaptive uplink (``uplink="auto"``, the default) against the scripted service of
test_stream_unit.py: what each rung sends (and that the depth arrives exactly as the full frame's would), edge
fusion's own session, the fallbacks, the events' modes and the counts. Which rung the policy picks is
tests/clients/test_uplink.py (scripted link) and tests/link/test_uplink_link.py (a real capped link); here the
policy is told the rung where a test needs one."""

from __future__ import annotations

import asyncio
import logging

import numpy as np
import pytest
from test_stream_unit import RGB, FakeService, next_event, until

from silica_client import uplink as up
from silica_client.stream import EDGE_RETRY_S, AsyncStream, Stream
from silica_protocol.maths.units import units_to_metres
from silica_protocol.wire import codecs
from silica_protocol.wire.sizes import frame_size

READY = {"type": "ready", "session_id": "s1", "config": {}, "model": {"processing_resolution": 16}}
MAPS_INFO = {"outputs": {"glass_prob": {}, "depth_map": {}, "mask": {}, "disparity": {}, "fused_depth": {}}}


@pytest.fixture
def service():
    with FakeService() as srv:
        srv.auto_edge = True
        yield srv


def ready_with_size(service, n: int = 4) -> None:
    service.hellos = [dict(READY, session_id=f"s{i + 1}") for i in range(n)]


def on_rung(s: AsyncStream, mode: str) -> None:
    """The policy aims at ``mode`` from now on (its choice is tested on its own)."""
    s.policy.decide = lambda _possible: mode
    s.policy.mode = mode


def depth_mm() -> np.ndarray:
    d = np.linspace(500, 3000, 24 * 32).reshape(24, 32).round()
    d[0, 0] = 0
    return d


def test_auto_is_the_default_and_the_lean_settings_make_it_fixed():
    assert AsyncStream("http://h").uplink_setting == "auto"
    assert AsyncStream("http://h", depth_encoding="jxl16").uplink_setting == "auto"  # the full frames' encoding
    assert AsyncStream("http://h", image_size="model").uplink_setting == "fixed"
    assert AsyncStream("http://h", edge_fusion=True).uplink_setting == "fixed"
    assert AsyncStream("http://h", uplink="fixed").uplink_setting == "fixed"
    with pytest.raises(ValueError, match="^uplink='auto' chooses the image size and edge fusion itself"):
        AsyncStream("http://h", uplink="auto", edge_fusion=True)
    with pytest.raises(ValueError, match=r"^uplink must be 'auto' or 'fixed', not 'fast'$"):
        AsyncStream("http://h", uplink="fast")
    s = AsyncStream("http://h", outputs=["mask", "fused_depth"], intrinsics=(30, 30, 16, 12), depth_units="mm")
    assert s.config["intrinsics"] == [30.0, 30.0, 16.0, 12.0]  # auto's full frames: the whole config goes
    assert "intrinsics" not in s._edge_conn.config and "outputs" not in s._edge_conn.config  # kept here for edge


async def test_at_loopback_the_defaults_stay_full_frames_on_one_session(service):
    ready_with_size(service)
    async with AsyncStream(service.url, depth_units="mm") as s:
        for i in range(6):
            s.send(RGB, depth_mm(), frame_id=f"f{i}")
            ev = await next_event(s)
            assert (ev.kind, ev.mode) == ("result", "full")
        assert s.uplink["mode"] == "full" and s.uplink["setting"] == "auto"
    assert s.stats["modes"] == {"full": 6, "lean_depth": 0, "model_image": 0, "edge_fusion": 0}
    assert s.stats["switches"] == 0 and s.stats["probes"] == 0
    assert service.connections == 1 and not service.info_headers  # no second session, no /v1/info asked
    for header, blobs in service.frames:
        assert blobs["depth"].startswith(codecs.PNG_MAGIC)  # the configured encoding
        assert codecs.decode_image(blobs["image"]).shape == (24, 32, 3)


@pytest.mark.skipif(codecs.imagecodecs is None, reason="JPEG XL needs imagecodecs")
async def test_lean_depth_sends_the_same_millimetres_as_jpeg_xl(service):
    ready_with_size(service)
    async with AsyncStream(service.url, depth_units="mm") as s:
        on_rung(s, "lean_depth")
        s.send(RGB, depth_mm())
        ev = await next_event(s)
    assert ev.mode == "lean_depth"
    blob = service.frames[0][1]["depth"]
    assert blob.startswith(codecs.JXL_MAGICS)
    np.testing.assert_array_equal(codecs.decode_units_jxl(blob), depth_mm().astype(np.uint16))  # lossless
    assert codecs.decode_image(service.frames[0][1]["image"]).shape == (24, 32, 3)  # the image as given


@pytest.mark.parametrize("exact", [True, False])
async def test_lean_depth_of_float_metres_is_bit_exact_at_the_service(service, exact):
    """``depth_encoding="npy"`` (float32 metres, what the ROS node and ``silica bag`` send): units when they
    give back exactly these float32 metres, else zstd of the float32 metres themselves."""
    ready_with_size(service)
    metres = (depth_mm() / 1000.0).astype(np.float32)
    metres[0, 0] = np.nan
    if not exact:
        metres[3, 3] += np.float32(0.0004)  # a sub-millimetre reading
    async with AsyncStream(service.url, depth_units="m", depth_encoding="npy") as s:
        on_rung(s, "lean_depth")
        s.send(RGB, metres)
        assert (await next_event(s)).mode == "lean_depth"
    blob = service.frames[0][1]["depth"]
    if exact:
        units = codecs.decode_units_jxl(blob) if blob.startswith(codecs.JXL_MAGICS) else codecs.decode_npy(blob)
        assert units.dtype == np.uint16
        got = units_to_metres(units, 1000.0)  # what the service makes of them
    else:
        assert blob.startswith(codecs.ZSTD_MAGIC)
        got = codecs.decode_depth_npy(blob)
    np.testing.assert_array_equal(got, metres)  # bit for bit, NaN where no reading
    full = codecs.encode_npy(metres, dtype="float32", compress=False)
    assert len(blob) < len(full)


async def test_model_image_sends_the_image_at_the_models_size_and_the_depth_lean(service):
    ready_with_size(service)
    async with AsyncStream(service.url, depth_units="mm", image_encoding="png") as s:
        on_rung(s, "model_image")
        s.send(RGB, depth_mm())
        ev = await next_event(s)
    assert ev.mode == "model_image"
    header, blobs = service.frames[0]
    assert codecs.decode_image(blobs["image"]).shape == (12, 16, 3)
    want = codecs.JXL_MAGICS if codecs.imagecodecs is not None else (codecs.ZSTD_MAGIC,)
    assert blobs["depth"].startswith(want)


@pytest.mark.parametrize("fixed", [False, True])
async def test_the_small_image_is_never_smaller_than_the_service_accepts_beside_its_depth(service, fixed):
    """A model whose size is 16x below the frame's (2 px for 32 px): beside its depth the image goes at an
    eighth of it (the service's MAX_DOWNSIZE, beyond which it refuses the frame), in the auto rung and the
    fixed setting alike; without a depth (fixed: the image at the model's size) as small as the model's."""
    service.hellos = [dict(READY, session_id=f"s{i + 1}", model={"processing_resolution": 2}) for i in range(4)]
    async with AsyncStream(service.url, depth_units="mm", image_encoding="png",
                           **({"image_size": "model"} if fixed else {})) as s:
        if not fixed:
            on_rung(s, "model_image")
        s.send(RGB, depth_mm())
        await next_event(s)
        if fixed:
            s.send(RGB)
            await next_event(s)
    small = codecs.decode_image(service.frames[0][1]["image"]).shape[:2]
    assert small == (3, 4) and frame_size(small, depth_mm().shape) == (24, 32)
    if fixed:
        assert codecs.decode_image(service.frames[1][1]["image"]).shape[:2] == (1, 2)


async def test_without_the_models_size_the_image_rungs_are_not_used(service):
    """An older service that does not say its processing size: full and lean frames only."""
    async with AsyncStream(service.url, depth_units="mm") as s:
        on_rung(s, "edge_fusion")
        s.send(RGB, depth_mm())
        ev = await next_event(s)
    assert ev.mode in ("full", "lean_depth") and service.connections == 1


async def test_edge_fusion_has_its_own_session_fuses_here_and_probes_the_link(service, monkeypatch):
    monkeypatch.setattr(up, "RISE", 1e9)  # (loopback's rate jumps about: no sooner probe here, and no later one
    monkeypatch.setattr(up, "PROBE_EVERY_S", 600.0)  # while the first fusion compiles its kernels)
    ready_with_size(service)
    service.info = MAPS_INFO
    async with AsyncStream(service.url, depth_units="mm", intrinsics=(30, 30, 16, 12)) as s:
        on_rung(s, "edge_fusion")
        s.send(RGB, depth_mm(), frame_id="opening")  # edge fusion's session is not open yet: the nearest rung
        first = await next_event(s)
        await until(lambda: s._edge_conn.connected.is_set(), "edge fusion's session open")
        events = []
        for i in range(3):
            s.send(RGB, depth_mm(), frame_id=f"e{i}")
            events.append(await next_event(s))
    assert first.mode == "model_image" and first.ok
    assert [(e.kind, e.mode) for e in events] == [("result", "edge_fusion")] * 3
    assert service.connections == 2 and len(service.info_headers) == 1
    edge_config = service.configs[1]
    assert edge_config["resolution"] == "model" and edge_config["outputs"] == ["glass_prob", "depth_map"]
    assert "intrinsics" not in edge_config and edge_config["depth_scale"] == 1000.0
    ev = events[1]
    assert ev.result.fused_depth.shape == (24, 32) and ev.result.header["edge_fusion"] is True
    # outputs not named: those the service would have given (mask, disparity, fused_depth, points)
    assert set(ev.result.outputs) == {"mask", "disparity", "fused_depth", "points"}
    np.testing.assert_allclose(ev.result.fused_depth.ravel()[1:], depth_mm().ravel()[1:] / 1000.0, atol=1e-6)
    # the first edge fusion frame probes the link: a padded ping right behind it (the service's pong is not the
    # user's), the frames themselves the image alone
    sent = {h["frame_id"]: b for h, b in service.frames}
    assert all("depth" not in sent[f] for f in ("e0", "e1", "e2"))
    assert service.pings == 1 and 2 * up.MIN_BYTES <= service.ping_sizes[0] <= 200_000
    assert all(codecs.decode_image(sent[f]["image"]).shape == (12, 16, 3) for f in ("e0", "e1", "e2"))
    assert s.stats["probes"] == 1 and s.stats["modes"]["edge_fusion"] == 3 and s.stats["modes"]["model_image"] == 1


async def test_a_frame_without_depth_in_edge_fusion_comes_back_at_its_images_size(service):
    ready_with_size(service)
    service.info = MAPS_INFO
    async with AsyncStream(service.url) as s:
        on_rung(s, "edge_fusion")
        s.policy.last_probe = float("inf")  # (no probe: the frame as edge fusion sends it)
        s._open_edge()
        await until(lambda: s._edge_conn.connected.is_set(), "edge fusion's session open")
        s.send(RGB)
        ev = await next_event(s)
    assert ev.mode == "edge_fusion" and ev.result.mask.shape == (24, 32)  # enlarged to the image, not the maps
    assert set(ev.result.outputs) == {"mask", "disparity"}
    assert codecs.decode_image(service.frames[-1][1]["image"]).shape == (12, 16, 3)


async def test_no_edge_fusion_from_a_service_without_info_the_other_rungs_go_on(service, caplog):
    ready_with_size(service)
    with caplog.at_level(logging.WARNING, logger="silica.stream"):
        async with AsyncStream(service.url, depth_units="mm") as s:
            on_rung(s, "edge_fusion")
            s.send(RGB, depth_mm())
            assert (await next_event(s)).mode == "model_image"
            await until(lambda: s._edge_retry_at > 0, "edge fusion given up for now")
            assert "edge_fusion" not in s._possible()
            s.send(RGB, depth_mm())
            assert (await next_event(s)).mode == "model_image"
    assert service.connections == 1 and len(service.info_headers) == 1  # not asked again within EDGE_RETRY_S
    assert EDGE_RETRY_S >= 10
    assert any("no edge fusion session" in r.getMessage() for r in caplog.records)


async def test_depth_files_keep_their_bytes_in_every_rung(service):
    ready_with_size(service)
    png = codecs.encode_depth_png16(depth_mm() / 1000.0)
    async with AsyncStream(service.url) as s:
        on_rung(s, "lean_depth")  # no lean form of a file's bytes: the nearest leaner rung that takes them
        s.send(RGB, png)
        ev = await next_event(s)
    assert ev.mode == "model_image" and service.frames[0][1]["depth"] == png


async def test_the_real_policy_leaves_full_frames_on_a_slow_link_and_counts_the_switch(service):
    """The estimator told of a 2 Mbit/s uplink and a 0.3 s service: the stream's next frame goes lean, the
    switch is on record with the estimates it was made on."""
    ready_with_size(service)
    async with AsyncStream(service.url, depth_units="mm") as s:
        s.send(RGB, depth_mm())
        assert (await next_event(s)).mode == "full"
        est = s.estimator
        est.kernel = True
        est.up.add(up.Segment(est.clock(), 2e6 / 8 * 0.5, 0.5, whole=True))
        est.on_parts({"image": 177_000, "image_small": 19_000, "depth": 141_000, "depth_lean": 123_000})
        for _ in range(3):
            est.service["results"].add(0.3, est.clock())
        s.send(RGB, depth_mm())
        ev = await next_event(s)
    assert ev.mode in ("model_image", "lean_depth")  # (edge fusion needs its session: none from this service)
    (sw,) = s.uplink_switches
    assert sw["from"] == "full" and sw["why"] == "leave" and sw["up_mbit_s"] == pytest.approx(2.0)
    assert s.stats["switches"] == 1


async def test_the_real_policy_switches_both_ways_and_every_answer_says_its_rung(service, monkeypatch):
    """Told of a 2 Mbit/s uplink the stream goes lean (no edge fusion from this service: the image at the
    model's size); told of a fast one again (after the dwell) it climbs back to full frames. Each answer says
    the rung its frame went in, stats() counts them, and the depth's bytes decode to the same millimetres in
    every rung; the image stays the user's JPEG (quality 70: the full frames' bytes are that encoding's, the
    downsized one a JPEG too)."""
    import asyncio

    from silica_client import inputs as _in

    monkeypatch.setattr(up, "DWELL_S", 0.05)
    ready_with_size(service)
    async with AsyncStream(service.url, depth_units="mm", jpeg_quality=70) as s:
        est = s.estimator
        modes = []

        async def frame(fid):
            s.send(RGB, depth_mm(), frame_id=fid)
            ev = await next_event(s)
            assert ev.kind == "result" and ev.frame_id == fid
            modes.append(ev.mode)

        await frame("a")
        est.kernel = True
        est.up.add(up.Segment(est.clock(), 2e6 / 8 * 0.5, 0.5, whole=True))
        est.on_parts({"image": 177_000, "image_small": 19_000, "depth": 141_000, "depth_lean": 123_000})
        for _ in range(3):
            est.service["results"].add(0.3, est.clock())
        await frame("b")
        # it aimed at edge fusion, which this service does not give (no /v1/info): the leanest rung it has
        await until(lambda: s._edge_retry_at > 0, "edge fusion given up for now")
        await frame("c")
        await asyncio.sleep(0.1)
        est.up.add(up.Segment(est.clock(), 2000e6 / 8 * 0.1, 0.1, whole=True))  # a fast link, freshly measured
        await frame("d")
        stats = s.stats
    assert modes == ["full", "model_image", "model_image", "full"]
    sw = [(w["from"], w["to"], w["why"]) for w in s.uplink_switches]
    assert sw[0][0] == "full" and sw[0][2] == "leave" and sw[-1] == ("model_image", "full", "climb")
    assert s.uplink_switches[0]["up_mbit_s"] == pytest.approx(2.0)
    assert stats["modes"] == {"full": 2, "lean_depth": 0, "model_image": 2, "edge_fusion": 0}
    assert stats["switches"] == len(sw)
    sent = {h["frame_id"]: b for h, b in service.frames}
    for fid in "abcd":
        depth = sent[fid]["depth"]
        units = (codecs.decode_units_jxl if depth.startswith(codecs.JXL_MAGICS) else
                 codecs.decode_npy if depth.startswith(codecs.ZSTD_MAGIC) else codecs.decode_units_png16)(depth)
        np.testing.assert_array_equal(np.asarray(units, np.float64), depth_mm())  # lossless in every rung
    small = np.asarray(codecs.decode_image(sent["b"]["image"]))
    assert small.shape == (12, 16, 3) and sent["b"]["image"][:2] == b"\xff\xd8"
    want_full, _, _ = _in.encode_image(RGB, image_encoding="jpeg", jpeg_quality=70)
    assert sent["a"]["image"] == sent["d"]["image"] == want_full  # the user's JPEG quality, as given


def test_the_sync_stream_reports_the_modes_and_the_uplink(service):
    ready_with_size(service)
    with Stream(service.url, depth_units="mm") as s:
        s.send(RGB, depth_mm())
        ev = s.get(timeout=10)
        st = s.stats
        assert ev.mode == "full" and st["modes"]["full"] == 1 and st["modes"] is not s.stream.stats["modes"]
        assert s.uplink["setting"] == "auto" and set(s.uplink["costs_ms"]) == set(up.MODES)


async def test_fixed_streams_say_their_mode_too(service):
    ready_with_size(service)
    async with AsyncStream(service.url, image_size="model", depth_units="mm") as s:
        s.send(RGB, depth_mm())
        ev = await next_event(s)
    assert ev.mode == "model_image" and s.uplink["setting"] == "fixed" and s.uplink["mode"] == "model_image"
    assert service.frames[0][1]["depth"].startswith(codecs.PNG_MAGIC)  # fixed: the configured encoding


def switch_to(s: AsyncStream, mode: str) -> None:
    """As :func:`on_rung`, through a recorded switch (as the policy's own)."""
    def decide(_possible):
        if s.policy.mode != mode:
            s.policy._switch(mode, s.policy.clock(), "leave")
        return mode

    s.policy.decide = decide


async def test_frames_still_on_their_way_in_an_old_rung_do_not_hold_the_new_ones(service):
    """Two full frames held: at the service they hold the window across a switch of rung (it has them to
    compute); still in their socket (on a link that just got slow they would take seconds to arrive: here
    marked so), they do not, and the next frame goes at once."""
    import asyncio

    ready_with_size(service)
    service.script = ["hold", "hold"]
    async with AsyncStream(service.url, depth_units="mm") as s:
        switch_to(s, "full")
        for i, fid in enumerate(("a", "b")):
            s.send(RGB, depth_mm(), frame_id=fid)
            await until(lambda: len(service.frames) == i + 1)
        if s._main.meter is None:
            pytest.skip("no TCP_INFO here: every frame counts")
        await until(lambda: all(p.acked is not None for p in s._inflight.values()), "both acknowledged")
        s.send(RGB, depth_mm(), frame_id="c")
        waited = asyncio.ensure_future(until(lambda: len(service.frames) == 3))
        switch_to(s, "model_image")
        s._wake.set()
        done, _ = await asyncio.wait({waited}, timeout=0.3)
        assert not done and s.in_flight == 2  # the service has both: the window is full, switch or not
        for p in s._inflight.values():
            p.acked = None  # as if they were still in the socket
        s._wake.set()
        await waited
        ev = await next_event(s)
        assert (ev.frame_id, ev.mode) == ("c", "model_image") and s.in_flight == 2 and s.stats["switches"] == 1
        await asyncio.to_thread(service.release)
        got = sorted([(await next_event(s)).frame_id for _ in range(2)])
    assert got == ["a", "b"]


# --- edges found in review: no stall, no re-encoded file, no reconnect storm, a prompt close ------------

async def test_an_answer_with_no_service_time_does_not_stall_the_stream(monkeypatch):
    """An answer whose timings say the service spent nothing of its own (total == queue) made the service time
    0; the policy's shares divided by it and the sender task died, so later frames went unanswered."""
    import test_stream_unit as tsu

    from silica_protocol import wire

    plain = tsu.result_body

    def no_work(header, blobs, flat=False):
        h, b = wire.unpack(plain(header, blobs, flat))
        h["timings_ms"] = {"compute": 0.0, "queue": 3.0, "total": 3.0}
        return wire.pack(h, b)

    monkeypatch.setattr(tsu, "result_body", no_work)
    with FakeService() as srv:
        async with AsyncStream(srv.url, depth_units="mm") as s:
            s.estimator.rate_up = lambda now=None: 50e6 / 8  # noqa: ARG005 (its signature); as if the kernel had measured 50 Mbit/s
            for fid in ("a", "b", "c"):
                s.send(RGB, depth_mm(), frame_id=fid)
                ev = await next_event(s)
                assert ev.kind == "result" and ev.frame_id == fid, ev


async def test_an_image_file_goes_as_its_own_bytes_in_full_frames():
    """With the model's size known, the frames that measure every rung's size decoded an image file and sent it
    re-encoded as JPEG in the full rung too: a file's bytes go untouched there, as with uplink='fixed'."""
    png = codecs.encode_png_rgb(RGB)
    with FakeService() as srv:
        srv.hellos = [READY]  # the model's size known: the measuring frames decode the file
        async with AsyncStream(srv.url, depth_units="mm") as s:
            for i in range(2):
                s.send(png, depth_mm(), frame_id=f"f{i}")
                ev = await next_event(s)
                assert ev.kind == "result" and ev.mode == "full", ev
        assert [b["image"] for _, b in srv.frames] == [png, png]


async def test_a_refused_edge_session_is_not_reopened_with_every_frame_without_reconnect():
    """reconnect=False: a refused edge fusion session ended without an exception and was opened again for the
    next frame, and the next: now it waits EDGE_RETRY_S like a failed one."""
    refused = {"type": "error", "error": {"code": "too_many_streams", "message": "full", "retryable": True}}
    with FakeService() as srv:
        srv.auto_edge, srv.info = True, MAPS_INFO
        srv.hellos = [READY] + [refused] * 100
        async with AsyncStream(srv.url, depth_units="mm", reconnect=False) as s:
            on_rung(s, "edge_fusion")
            for _ in range(10):
                s.send(RGB, depth_mm())
                await next_event(s)
                await asyncio.sleep(0.02)
        assert srv.connections <= 3, f"{srv.connections} sessions opened for 10 frames"


async def test_close_does_not_wait_for_an_edge_session_still_opening():
    """close() while edge fusion's session waited for its `ready` sat out the 5 s drain of a socket that was
    not there yet."""
    import time

    with FakeService() as srv:
        srv.auto_edge, srv.info = True, MAPS_INFO
        srv.hellos = [READY, {"type": "silent"}]
        s = AsyncStream(srv.url, depth_units="mm")
        await s.start()
        on_rung(s, "edge_fusion")
        s.send(RGB, depth_mm())
        await next_event(s)
        await until(lambda: srv.connections == 2)
        t0 = time.monotonic()
        await s.close()
        assert time.monotonic() - t0 < 1.0
