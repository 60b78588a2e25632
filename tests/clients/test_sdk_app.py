"""The SDK against the real app (in-process ASGI; a loopback uvicorn where a socket matters)."""

from __future__ import annotations

import asyncio
import dataclasses
import time

import httpx
import numpy as np
import pytest
from client_helpers import BOUND_S, async_wait_until, make_app
from expected_depth import K, check, expected, glass_scene

from silica_client import AsyncSilicaClient, AuthError, BadRequestError, RetryPolicy, ServiceUnavailable, SilicaClient
from silica_client.asgi import SyncASGITransport, lifespan
from silica_harness.pipeline_proxy import ProxyPipeline
from silica_protocol.wire.io import read_depth, read_image

TUM_K = (525.0, 525.0, 319.5, 239.5)


@pytest.fixture(scope="module")
def client(small_pipeline):
    t = SyncASGITransport(make_app(small_pipeline))
    with SilicaClient("http://silica", transport=t) as c:
        c.wait_ready(30)
        yield c


def test_predict_rgbd_decodes_every_output_to_documented_types(client, data_dir, small_pipeline):
    rgb = data_dir / "rgbd" / "tum_color.png"
    depth = data_dir / "rgbd" / "tum_depth_x5000.png"
    r = client.predict(rgb, depth=depth, depth_scale=5000, intrinsics=TUM_K,
                       outputs=["mask", "glass_prob", "disparity", "aligned_depth", "fused_depth", "points"],
                       frame_id="tum", seq=5, stamp=1765620000.5)
    assert (r.height, r.width) == (480, 640) and r.model == small_pipeline.config.name
    assert r.mask.dtype == bool and r.mask.shape == (480, 640)
    for name in ("glass_prob", "disparity", "aligned_depth", "fused_depth"):
        assert r.outputs[name].dtype == np.float32 and r.outputs[name].shape == (480, 640)
    assert r.points.dtype == np.float32 and r.points.ndim == 2 and r.points.shape[1] == 3
    assert (r.frame.frame_id, r.frame.seq, r.frame.stamp) == ("tum", 5, 1765620000.5)
    # outside the mask, the fused depth is the sensor's (millimetre PNG on the way back)
    sensor = read_depth(depth, 5000)
    keep = ~r.mask & np.isfinite(sensor)
    np.testing.assert_allclose(r.fused_depth[keep], sensor[keep], atol=6e-4)
    assert np.isnan(r.fused_depth[~np.isfinite(sensor) & ~r.mask]).all()
    # the fit is numpy's least squares over the background readings (from the float16 map: to 1e-2)
    e = expected(r.disparity, r.mask, sensor, TUM_K)
    assert r.alignment is not None and r.alignment.points_used == e["points_used"] > 100
    assert r.alignment.ok is e["ok"] and (r.alignment.reason is None) is e["ok"]
    assert r.alignment.scale == pytest.approx(e["scale"], rel=1e-2)  # refused or not, the fitted scale is told
    if not e["ok"]:  # refused (the toy model's map runs against this scene's depth): no metric depth from it
        assert np.isnan(r.aligned_depth).all() and "non-positive scale" in r.alignment.reason
    # the points are the fused depth back-projected through TUM's intrinsics (its millimetres: within 1 mm)
    v, u = np.nonzero(np.isfinite(r.fused_depth))
    z = r.fused_depth[v, u]
    fx, fy, cx, cy = TUM_K
    np.testing.assert_allclose(r.points, np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], 1), atol=1e-3)
    assert r.timings.compute > 0 and r.timings.queue >= 0 and r.timings.total >= r.timings.compute
    assert r.format == "binary" and r.attempts == 1


@pytest.mark.parametrize("fusion", ["replace", "fill"])
def test_depth_and_points_inside_glass_match_an_independent_fit(client, fusion):
    """Through the SDK (arrays in, float32 metres out): the alignment, aligned and fused depth and the point
    cloud equal numpy's least squares and the pinhole model from the returned map and mask."""
    rgb, sensor = glass_scene()
    r = client.predict(rgb, depth=sensor, depth_units="m", depth_encoding="npy", intrinsics=K, fusion=fusion,
                       outputs=["mask", "depth_map", "aligned_depth", "fused_depth", "points"],
                       formats={"depth_map": "f32.zst", "aligned_depth": "f32.zst", "fused_depth": "f32.zst"})
    al = dataclasses.asdict(r.alignment)
    check(al, r.fusion, r.outputs, sensor, mode=fusion)
    assert r.depth_kind == "disparity" and r.glass_fraction == pytest.approx(float(r.mask.mean()))


def test_array_inputs_and_units(client, data_dir):
    rgb = read_image(data_dir / "rgbd" / "tum_color.png")
    metres = read_depth(data_dir / "rgbd" / "tum_depth_x5000.png", 5000)
    a = client.predict(rgb, depth=metres, depth_units="m", outputs=["mask", "fused_depth"],
                       formats={"fused_depth": "f32.zst"})
    b = client.predict(rgb, depth=metres * 1000.0, depth_units="mm", outputs=["mask", "fused_depth"],
                       formats={"fused_depth": "f32.zst"})
    c = client.predict(rgb, depth=metres, depth_units="m", depth_encoding="npy", outputs=["mask", "fused_depth"],
                       formats={"fused_depth": "f32.zst"})
    keep = ~a.mask & np.isfinite(metres)
    for r in (a, b, c):
        np.testing.assert_allclose(r.fused_depth[keep], metres[keep], atol=6e-4)
    np.testing.assert_array_equal(c.fused_depth[keep], metres[keep])  # npy: bit exact


def test_formats_json_msgpack_binary_agree(client, data_dir):
    rgb = data_dir / "glass_gt" / "cleargrasp_080_rgb.jpg"
    res = {f: client.predict(rgb, formats={"mask": "rle"}, response_format=f) for f in ("binary", "json", "msgpack")}
    assert {r.format for r in res.values()} == {"binary", "json", "msgpack"}
    for f in ("json", "msgpack"):
        np.testing.assert_array_equal(res[f].mask, res["binary"].mask)
        np.testing.assert_allclose(res[f].disparity, res["binary"].disparity, atol=1e-3)
    assert res["json"].nbytes > res["binary"].nbytes


def test_4xx_from_the_app_is_typed_and_not_retried(client, data_dir):
    with pytest.raises(BadRequestError) as ei:
        client.predict(data_dir / "rgbd" / "tum_color.png", outputs=["fused_depth"])
    assert ei.value.status == 422 and ei.value.code == "depth_required" and ei.value.attempts == 1
    assert ei.value.request_id
    with pytest.raises(BadRequestError) as ei:
        client.predict(b"not an image at all")
    assert ei.value.status in (400, 415) and ei.value.attempts == 1


def test_api_key(small_pipeline, data_dir):
    t = SyncASGITransport(make_app(small_pipeline, api_keys="s3cret"))
    img = data_dir / "nyu" / "nyu_bookstore_160x120_rgb.jpg"
    with SilicaClient("http://silica", transport=t) as anon:
        anon.wait_ready(30)
        with pytest.raises(AuthError):
            anon.predict(img)
    with SilicaClient("http://silica", transport=SyncASGITransport(make_app(small_pipeline, api_keys="s3cret")),
                      api_key="s3cret") as c:
        c.wait_ready(30)
        assert c.predict(img).mask.shape == (120, 160)


class _Recording(httpx.ASGITransport):
    """The in-process transport, keeping the status of every /v1/predict answer it carried."""

    def __init__(self, app):
        super().__init__(app)
        self.statuses: list[int] = []

    async def handle_async_request(self, request):
        response = await super().handle_async_request(request)
        if request.url.path == "/v1/predict":
            self.statuses.append(response.status_code)
        return response


async def test_async_client_queue_full_503_then_retries(small_pipeline, data_dir):
    """One frame held inside the model (a gate, not a delay) and one queued: the next requests are refused
    503 queue_full at once, while the model is still held; clients with a retry policy that met the full
    queue come back after the model is let go and are answered."""
    proxy = ProxyPipeline(small_pipeline, hold=True, gate_timeout=BOUND_S)
    app = make_app(proxy, max_queue=1, max_batch_size=1, retry_after_s=0)
    img = (data_dir / "rgbd" / "tum_color.png").read_bytes()
    policy = RetryPolicy(max_retries=200, backoff_base=0.02, backoff_max=0.2)
    tasks: list[asyncio.Task] = []
    async with lifespan(app):
        scheduler = app.state.runtime.service.scheduler
        tr = _Recording(app)
        retry_trs = [_Recording(app) for _ in range(3)]
        try:
            async with AsyncSilicaClient("http://silica", transport=tr, retry=0) as c:
                end = time.monotonic() + BOUND_S
                while not await c.ready():
                    assert time.monotonic() < end, "the app never got ready"
                    await asyncio.sleep(0.02)
                tasks.append(asyncio.create_task(c.predict(img)))
                await async_wait_until(lambda: len(proxy.calls) == 1, "one frame in the model")
                tasks.append(asyncio.create_task(c.predict(img)))
                await async_wait_until(lambda: scheduler.depth == 1, "one frame queued")
                full = await asyncio.gather(*(c.predict(img) for _ in range(4)), return_exceptions=True)
                assert proxy.held and scheduler.depth == 1 and len(proxy.calls) == 1  # refused while held
                for g in full:
                    assert isinstance(g, ServiceUnavailable), g
                    assert g.code == "queue_full" and g.retry_after == 0 and g.attempts == 1
                clients = [AsyncSilicaClient("http://silica", transport=t, retry=policy) for t in retry_trs]
                try:
                    tasks += [asyncio.create_task(rc.predict(img, outputs="mask")) for rc in clients]
                    # every retrying client has met the full queue at least once before the model is let go
                    await async_wait_until(lambda: all(503 in t.statuses for t in retry_trs),
                                           "each retrying client refused once")
                    assert proxy.held
                    proxy.release()
                    got = await asyncio.wait_for(asyncio.gather(*tasks), BOUND_S)
                finally:
                    for rc in clients:
                        await rc.aclose()
        finally:
            proxy.release()  # a failing test never leaves the model thread waiting on the gate
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
    first, queued, *retried = got
    assert first.attempts == queued.attempts == 1 and tr.statuses == [503, 503, 503, 503, 200, 200]
    assert all(r.mask.shape == (480, 640) for r in got)
    for r, t in zip(retried, retry_trs):
        assert r.attempts == len(t.statuses) > 1 and t.statuses[-1] == 200 and set(t.statuses[:-1]) == {503}
    assert len(proxy.calls) == 5  # the held one, the queued one and the three that came back


def test_keep_alive_reuses_one_connection(served, data_dir):
    img = (data_dir / "nyu" / "nyu_bookstore_160x120_rgb.jpg").read_bytes()
    with SilicaClient(served.url) as c:
        for _ in range(4):
            c.predict(img, outputs="mask")
        pool = c._http._transport._pool
        assert len(pool.connections) == 1
