"""POST /v1/predict, /v1/info, /metrics, health, errors and API keys, through the real app (lifespan runs)."""

from __future__ import annotations

import io

import msgpack
import numpy as np
import orjson
import pytest
from expected_depth import K, check, expected, glass_scene, npy_bytes
from fastapi.testclient import TestClient
from service_helpers import ProxyPipeline, make_settings, wait_ready

from app.main import create_app
from silica_protocol import wire
from silica_protocol.wire import codecs


def post(client, image, depth=None, headers=None, **fields):
    files = {"image": ("image.jpg", image, "image/jpeg")}
    if depth is not None:
        files["depth"] = ("depth.png", depth, "application/octet-stream")
    return client.post("/v1/predict", files=files, data={k: str(v) for k, v in fields.items()}, headers=headers or {})


def assert_error(resp, status: int, code: str):
    assert resp.status_code == status, resp.text
    body = resp.json()
    assert set(body) == {"error"} and body["error"]["code"] == code, body
    assert body["error"]["message"] and body["error"]["request_id"] == resp.headers["x-request-id"]
    assert body["error"]["retryable"] is (status == 503), body  # the 503 family only
    return body["error"]


# ----------------------------------------------------------------------------------------------
# health and info


def test_health_info_openapi(client, small_pipeline):
    assert client.get("/healthz").json() == {"status": "alive"}
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["status"] == "ready"
    info = client.get("/v1/info").json()
    assert info["model"]["name"] == small_pipeline.config.name and info["device"] == "cpu" and info["dtype"] == "float32"
    assert info["processing_resolution"] == 64
    assert info["batch"]["max_batch_size"] == 4 and info["outputs"]["mask"]["encodings"] == ["png1", "rle", "u8.zst"]
    assert info["limits"]["image_formats"] == ["JPEG", "PNG", "WEBP"]
    schema = client.get("/openapi.json").json()
    ops = {op["operationId"] for path in schema["paths"].values() for op in path.values()}
    assert ops == {"healthz", "readyz", "metrics", "info", "predict", "web_demo"}
    body = schema["paths"]["/v1/predict"]["post"]["requestBody"]["content"]
    assert {"multipart/form-data", "image/jpeg", "image/png", "image/webp"} <= set(body)
    assert client.get("/docs").status_code == 200
    assert "SILICA" in client.get("/").text


def test_readyz_is_503_until_the_model_is_loaded_and_warmed(small_pipeline):
    """The lifespan loads the model and warms it up in the background; until then /readyz and predict
    answer 503 at once and say why. The model is held in its first (warm-up) call, so the not-ready
    state is observed for sure, however fast the machine."""
    proxy = ProxyPipeline(small_pipeline, hold=True)
    app = create_app(make_settings(warmup=True), pipeline=proxy)
    with TestClient(app) as c:
        proxy.wait_entered()  # warming up: a warm-up frame is in the model
        first = c.get("/readyz")
        assert c.get("/healthz").status_code == 200
        assert first.status_code == 503 and first.json()["status"] == "warming", first.text
        assert first.headers["retry-after"] == "1"
        err = assert_error(post(c, b"x"), 503, "not_ready")
        assert err["message"] == "the model is not ready yet: warming"
        proxy.release()
        wait_ready(c)
        assert c.get("/readyz").json()["warmup_s"] > 0 and len(proxy.calls) >= 2  # alone, then a full batch
        assert c.get("/v1/info").json()["model"]["name"] == small_pipeline.config.name


def test_readyz_while_the_embedded_model_loads():
    """No injected pipeline: the lifespan loads the embedded default itself, then answers ready."""
    with TestClient(create_app(make_settings())) as c:
        wait_ready(c)
        info = c.get("/v1/info").json()
        assert info["model"]["source"] == "default" and info["model"]["processing_resolution"] == 256


# ----------------------------------------------------------------------------------------------
# predict


def test_predict_cleargrasp_multipart_json(client, cleargrasp):
    r = post(client, cleargrasp["image"], cleargrasp["depth"], intrinsics=cleargrasp["intrinsics"],
             frame_id="cam0/42", seq=42, stamp=1765620000.5)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/json"
    doc = r.json()
    assert doc["image"] == {"height": 720, "width": 1280}
    assert doc["frame"] == {"frame_id": "cam0/42", "seq": 42, "stamp": 1765620000.5}
    assert doc["request_id"] == r.headers["x-request-id"]
    assert set(doc["outputs"]) == {"mask", "disparity", "fused_depth", "points"}  # the default with depth + K
    arrays = {n: wire.decode_output(n, *wire.output_from_json(item)) for n, item in doc["outputs"].items()}
    assert arrays["mask"].shape == (720, 1280) and arrays["mask"].dtype == bool
    assert arrays["disparity"].shape == (720, 1280) and 0 <= np.nanmin(arrays["disparity"]) <= 1
    fused = arrays["fused_depth"]
    sensor = codecs.decode_depth_png16(cleargrasp["depth"])
    outside = ~arrays["mask"] & np.isfinite(sensor)
    np.testing.assert_allclose(fused[outside], sensor[outside], atol=1e-3)  # sensor kept outside glass
    assert arrays["points"].shape[1] == 3 and len(arrays["points"]) == np.isfinite(fused).sum()
    # the points are the fused depth back-projected (here from its millimetre PNG: within 1 mm)
    v, u = np.nonzero(np.isfinite(fused))
    z = fused[v, u]
    np.testing.assert_allclose(arrays["points"], np.stack([(u - 642) * z / 921, (v - 359) * z / 921, z], 1), atol=1e-3)
    al = doc["alignment"]
    assert set(al) == {"scale", "shift", "points_used", "residual_rms", "ok", "reason", "space"}
    # the fit is numpy's least squares over the background readings (from the float16 map: to 1e-2)
    e = expected(arrays["disparity"], arrays["mask"], sensor)
    assert al["space"] == "disparity" and al["points_used"] == e["points_used"] > 1000
    assert al["ok"] is e["ok"] and (al["reason"] is None) is e["ok"]
    if e["ok"]:
        assert al["scale"] == pytest.approx(e["scale"], rel=1e-2) and al["shift"] == pytest.approx(e["shift"], rel=1e-2)
    assert set(doc["timings_ms"]) == {"decode", "queue", "compute", "postprocess", "encode", "total"}
    assert doc["timings_ms"]["compute"] > 0 and doc["timings_ms"]["total"] >= doc["timings_ms"]["compute"]
    assert 0 <= doc["glass_fraction"] <= 1 and doc["outputs"]["fused_depth"]["units"] == "mm"


def test_predict_raw_body_curl_style(client, small_jpeg):
    r = client.post("/v1/predict?frame_id=x&seq=3", content=small_jpeg, headers={"Content-Type": "image/jpeg"})
    assert r.status_code == 200, r.text
    doc = r.json()
    assert set(doc["outputs"]) == {"mask", "disparity"} and doc["alignment"] is None
    assert doc["frame"]["frame_id"] == "x" and doc["frame"]["seq"] == 3


def test_png_and_webp_images(client, small_jpeg, small_pipeline):
    """Lossless PNG and WebP uploads are decoded to the very pixels sent: the answers are the model's
    own outputs for those pixels (the pipeline called directly)."""
    from PIL import Image

    rgb = codecs.decode_image(small_jpeg)
    want = small_pipeline(rgb)[0]
    for fmt, ctype, opts in (("PNG", "image/png", {}), ("WEBP", "image/webp", {"lossless": True})):
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format=fmt, **opts)
        r = client.post("/v1/predict?outputs=mask,disparity,glass_prob&formats=disparity:f32.zst,glass_prob:f32.zst",
                        content=buf.getvalue(), headers={"Content-Type": ctype})
        assert r.status_code == 200 and r.json()["image"] == {"height": 120, "width": 160}, r.text
        got = {n: wire.decode_output(n, *wire.output_from_json(it)) for n, it in r.json()["outputs"].items()}
        np.testing.assert_array_equal(got["mask"], want.mask, err_msg=fmt)
        np.testing.assert_allclose(got["disparity"], want.disparity, atol=1e-5, err_msg=fmt)
        np.testing.assert_allclose(got["glass_prob"], want.glass_prob, atol=1e-5, err_msg=fmt)
        assert r.json()["glass_fraction"] == pytest.approx(float(want.mask.mean()))


def test_binary_and_msgpack_responses_match_json(client, small_jpeg, small_depth_png):
    fields = {"outputs": "mask,fused_depth,glass_prob", "formats": "mask:rle,fused_depth:f32.zst"}
    j = post(client, small_jpeg, small_depth_png, **fields)
    b = post(client, small_jpeg, small_depth_png, headers={"Accept": wire.MEDIA_TYPES["binary"]}, **fields)
    m = post(client, small_jpeg, small_depth_png, headers={"Accept": "application/msgpack"}, **fields)
    assert j.status_code == b.status_code == m.status_code == 200
    assert b.headers["content-type"] == wire.MEDIA_TYPES["binary"] and b.content[:4] == wire.RESULT_MAGIC
    header, blobs = wire.unpack(b.content)
    from_bin = wire.decode_outputs(header, blobs)
    jd = j.json()
    from_json = {n: wire.decode_output(n, *wire.output_from_json(it)) for n, it in jd["outputs"].items()}
    md = msgpack.unpackb(m.content, raw=False)
    from_mp = {n: wire.decode_output(n, {k: v for k, v in it.items() if k != "data"}, it["data"])
               for n, it in md["outputs"].items()}
    assert header["outputs"]["mask"]["encoding"] == "rle" and header["outputs"]["fused_depth"]["encoding"] == "f32.zst"
    for name in ("mask", "fused_depth", "glass_prob"):
        np.testing.assert_array_equal(from_bin[name], from_json[name])
        np.testing.assert_array_equal(from_mp[name], from_json[name])
    assert "data" not in header["outputs"]["mask"] and header["alignment"] == jd["alignment"]
    assert len(b.content) < len(j.content)  # no base64


def test_accept_negotiation(client, small_jpeg):
    r = client.post("/v1/predict", content=small_jpeg,
                    headers={"Content-Type": "image/jpeg", "Accept": "application/json;q=0.5, application/x-silica"})
    assert r.headers["content-type"] == wire.MEDIA_TYPES["binary"]
    r = client.post("/v1/predict", content=small_jpeg, headers={"Content-Type": "image/jpeg", "Accept": "*/*"})
    assert r.headers["content-type"] == "application/json"
    r = client.post("/v1/predict", content=small_jpeg, headers={"Content-Type": "image/jpeg", "Accept": "text/csv"})
    assert_error(r, 406, "not_acceptable")


def test_npy_depth_in_metres(client, small_jpeg, small_depth_png):
    """Float metres in a .npy (plain or zstd) arrive bit for bit: outside the (predicted) glass the fused
    depth is the sent depth exactly, NaN where it had no reading; zstd and plain give the same answer."""
    d = codecs.decode_depth_png16(small_depth_png)
    d[40:60, 50:90] = np.nan  # a hole
    d[0, :5] = 0.0  # zeros mean "no reading" too
    buf = io.BytesIO()
    np.save(buf, d.astype(np.float32))
    fields = {"outputs": "mask,fused_depth", "formats": "fused_depth:f32.zst"}
    r = post(client, small_jpeg, buf.getvalue(), **fields)
    assert r.status_code == 200, r.text
    got = {n: wire.decode_output(n, *wire.output_from_json(it)) for n, it in r.json()["outputs"].items()}
    fused, mask = got["fused_depth"], got["mask"]
    has = np.isfinite(d) & (d > 0)
    np.testing.assert_array_equal(fused[~mask & has], d[~mask & has])
    assert np.isnan(fused[~mask & ~has]).all() and (~mask & ~has).sum() >= 20 * 40 + 5
    # zstd-compressed .npy works too, with the same answer
    r2 = post(client, small_jpeg, codecs.encode_npy(d), **fields)
    assert r2.status_code == 200, r2.text
    fused2 = wire.decode_output("fused_depth", *wire.output_from_json(r2.json()["outputs"]["fused_depth"]))
    np.testing.assert_array_equal(fused2, fused)
    assert r2.json()["alignment"] == r.json()["alignment"] and r2.json()["fusion"] == r.json()["fusion"]


@pytest.mark.parametrize("fusion", ["replace", "fill"])
def test_aligned_and_fused_depth_and_points_inside_glass_match_an_independent_fit(client, fusion):
    """A glass scene with sensor depth: the alignment, the aligned and fused depth and the point cloud are
    what numpy's least squares and the pinhole model give from the returned map and mask
    (tests/expected_depth.py); the default millimetre PNGs hold the same values rounded to 1 mm."""
    rgb, sensor = glass_scene()
    files = {"image": ("scene.png", codecs.encode_png_rgb(rgb), "image/png"),
             "depth": ("depth.npy", npy_bytes(sensor), "application/octet-stream")}
    base = {"intrinsics": ",".join(repr(v) for v in K), "fusion": fusion}
    r = client.post("/v1/predict", files=files, data={
        **base, "outputs": "mask,depth_map,aligned_depth,fused_depth,points",
        "formats": "depth_map:f32.zst,aligned_depth:f32.zst,fused_depth:f32.zst"})
    assert r.status_code == 200, r.text
    doc = r.json()
    arrays = {n: wire.decode_output(n, *wire.output_from_json(it)) for n, it in doc["outputs"].items()}
    e = check(doc["alignment"], doc["fusion"], arrays, sensor, mode=fusion)
    assert doc["depth_kind"] == "disparity" and doc["glass_fraction"] == pytest.approx(float(arrays["mask"].mean()))
    # the same frame with the default encodings: millimetre PNGs of the same depths
    r = client.post("/v1/predict", files=files, data={**base, "outputs": "aligned_depth,fused_depth"})
    mm = {n: wire.decode_output(n, *wire.output_from_json(it)) for n, it in r.json()["outputs"].items()}
    for name in ("aligned_depth", "fused_depth"):
        want = e[name]
        fits = np.isfinite(want) & (want * 1000 < 65535.5)  # a 16-bit PNG holds up to 65.535 m
        np.testing.assert_allclose(mm[name][fits], want[fits], atol=5e-4 + 1e-6, err_msg=name)
        assert np.isnan(mm[name][~fits]).all()


def test_refused_alignment_is_reported_not_silent(client, small_jpeg):
    empty = codecs.encode_depth_png16(np.zeros((120, 160), np.float32))  # all invalid
    r = post(client, small_jpeg, empty, outputs="aligned_depth,fused_depth", formats="aligned_depth:f32.zst")
    assert r.status_code == 200
    al = r.json()["alignment"]
    assert al["ok"] is False and "too few" in al["reason"] and al["scale"] is None


# ----------------------------------------------------------------------------------------------
# bad input: always a JSON 4xx


@pytest.mark.parametrize("case", [
    "garbage", "empty", "truncated", "mismatch", "bad_intrinsics", "pp_outside", "depth_required",
    "intrinsics_required", "unknown_output", "bad_format", "bad_timeout", "unknown_field", "missing_image",
    "media_type", "pickle", "absurd_npy_depth", "absurd_depth", "bad_depth_scale", "depth_format", "npy_bomb",
    "bad_seq", "image_as_text",
])
def test_bad_input_is_4xx_json(client, small_jpeg, small_depth_png, case):
    j, d = small_jpeg, small_depth_png
    big_depth = codecs.encode_depth_png16(np.ones((100, 100), np.float32))
    neg = io.BytesIO()
    np.save(neg, np.full((120, 160), 250.0, np.float32))  # metres: absurd
    pickled = io.BytesIO()
    np.save(pickled, np.array([{"a": 1}], dtype=object), **{"allow_pickle": True})
    bomb = io.BytesIO()
    np.save(bomb, np.ones((2, 2), np.float32))
    bomb_bytes = bomb.getvalue().replace(b"(2, 2)", b"(99999, 99999)".ljust(6))
    cases = {
        "garbage": (lambda: post(client, b"this is not an image"), 415, "unsupported_format"),
        "empty": (lambda: post(client, b""), 400, "empty_payload"),
        "truncated": (lambda: post(client, j[: len(j) // 3]), 400, "decode_error"),
        "mismatch": (lambda: post(client, j, big_depth), 422, "shape_mismatch"),
        "bad_intrinsics": (lambda: post(client, j, d, intrinsics="1,2,3"), 422, "bad_intrinsics"),
        "pp_outside": (lambda: post(client, j, d, intrinsics="500,500,900,60"), 422, "bad_intrinsics"),
        "depth_required": (lambda: post(client, j, outputs="fused_depth"), 422, "depth_required"),
        "intrinsics_required": (lambda: post(client, j, d, outputs="points"), 422, "intrinsics_required"),
        "unknown_output": (lambda: post(client, j, outputs="mask,normals"), 422, "bad_outputs"),
        "bad_format": (lambda: post(client, j, formats="mask:jpeg"), 422, "bad_format"),
        "bad_timeout": (lambda: post(client, j, timeout_ms="-5"), 422, "bad_timeout"),
        "unknown_field": (lambda: post(client, j, output="mask"), 400, "unknown_field"),
        "missing_image": (lambda: client.post("/v1/predict", files={"depth": ("d.png", d)}), 400, "missing_image"),
        "media_type": (lambda: client.post("/v1/predict", content=b"{}", headers={"Content-Type": "application/json"}),
                       415, "unsupported_media_type"),
        "pickle": (lambda: post(client, j, pickled.getvalue()), 400, "pickle_refused"),
        "absurd_npy_depth": (lambda: post(client, j, neg.getvalue()), 422, "bad_depth"),
        "absurd_depth": (lambda: post(client, j, d, depth_scale="1"), 422, "bad_depth"),
        "bad_depth_scale": (lambda: post(client, j, d, depth_scale="0"), 422, "bad_depth_scale"),
        "depth_format": (lambda: post(client, j, j), 415, "unsupported_format"),
        "npy_bomb": (lambda: post(client, j, bomb_bytes), 400, "decode_error"),
        "bad_seq": (lambda: post(client, j, seq="seven"), 422, "bad_parameter"),
        "image_as_text": (lambda: client.post("/v1/predict", data={"image": "abc"}, files={"depth": ("d.png", d)}),
                          400, "missing_image"),
    }
    call, status, code = cases[case]
    assert_error(call(), status, code)


def test_unknown_route_and_method_are_json(client):
    assert_error(client.get("/v2/nothing"), 404, "not_found")
    assert_error(client.get("/v1/predict"), 405, "method_not_allowed")


def test_limits_upload_size_pixels_and_formats(small_pipeline):
    from PIL import Image

    settings = make_settings(max_upload_bytes=4096, max_pixels=10_000, image_formats="JPEG")
    with TestClient(create_app(settings, pipeline=small_pipeline)) as c:
        wait_ready(c)
        assert_error(c.post("/v1/predict", content=b"\xff" * 5000, headers={"Content-Type": "image/jpeg"}),
                     413, "too_large")

        def chunks():  # no Content-Length: the limit holds while streaming too
            for _ in range(10):
                yield b"\xff" * 1000

        assert_error(c.post("/v1/predict", content=chunks(), headers={"Content-Type": "image/jpeg"}), 413, "too_large")
        huge = io.BytesIO()
        Image.new("L", (200, 100)).save(huge, format="JPEG")  # 20 000 pixels > 10 000, small file
        err = assert_error(c.post("/v1/predict", content=huge.getvalue(), headers={"Content-Type": "image/jpeg"}),
                           413, "too_large")
        assert "pixels" in err["message"]
        png = io.BytesIO()
        Image.new("RGB", (50, 40)).save(png, format="PNG")
        assert_error(c.post("/v1/predict", content=png.getvalue(), headers={"Content-Type": "image/png"}),
                     415, "unsupported_format")
        ok = io.BytesIO()
        Image.new("RGB", (50, 40), (200, 30, 30)).save(ok, format="JPEG")
        assert c.post("/v1/predict", content=ok.getvalue(), headers={"Content-Type": "image/jpeg"}).status_code == 200


# ----------------------------------------------------------------------------------------------
# API keys and CORS


def test_api_keys(small_pipeline, small_jpeg):
    with TestClient(create_app(make_settings(api_keys="k-one,k-two"), pipeline=small_pipeline)) as c:
        wait_ready(c)
        raw = {"Content-Type": "image/jpeg"}
        err = assert_error(c.post("/v1/predict", content=small_jpeg, headers=raw), 401, "unauthorized")
        assert "Bearer" in err["message"]
        assert_error(c.post("/v1/predict", content=small_jpeg, headers={**raw, "Authorization": "Bearer nope"}),
                     401, "unauthorized")
        assert c.post("/v1/predict", content=small_jpeg, headers={**raw, "Authorization": "Bearer k-two"}).status_code == 200
        assert c.post("/v1/predict", content=small_jpeg, headers={**raw, "X-API-Key": "k-one"}).status_code == 200
        assert_error(c.get("/v1/info"), 401, "unauthorized")
        assert c.get("/v1/info", headers={"X-API-Key": "k-one"}).json()["auth"]["api_keys"] is True
        for open_path in ("/healthz", "/readyz", "/metrics", "/", "/static/app.js", "/openapi.json"):
            assert c.get(open_path).status_code == 200, open_path


def test_cors_off_by_default_and_on_when_configured(client, small_pipeline):
    pre = {"Origin": "https://demo.example", "Access-Control-Request-Method": "POST"}
    assert "access-control-allow-origin" not in client.options("/v1/predict", headers=pre).headers
    with TestClient(create_app(make_settings(cors_origins="https://demo.example"), pipeline=small_pipeline)) as c:
        r = c.options("/v1/predict", headers=pre)
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "https://demo.example"
        r = c.options("/v1/predict", headers={**pre, "Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in r.headers


# ----------------------------------------------------------------------------------------------
# metrics


def test_metrics_count_requests_and_stages(client, small_jpeg):
    client.post("/v1/predict", content=small_jpeg, headers={"Content-Type": "image/jpeg"})
    client.post("/v1/predict", content=b"nope", headers={"Content-Type": "image/jpeg"})
    text = client.get("/metrics").text
    assert 'silica_requests_total{method="POST",route="/v1/predict",status="200"}' in text
    assert 'silica_requests_total{method="POST",route="/v1/predict",status="415"}' in text
    for name in ("silica_queue_depth", "silica_batch_size_bucket", "silica_queue_seconds_bucket",
                 "silica_compute_seconds_bucket", "silica_encode_seconds_bucket", "silica_rejected_total",
                 "silica_expired_total", "silica_cancelled_total", "silica_superseded_total", "silica_ready 1.0"):
        assert name in text, name


# ----------------------------------------------------------------------------------------------
# failures inside the model


def test_batch_failure_answers_500_with_request_id_and_spares_neighbours(small_pipeline, small_jpeg, loopback):
    import asyncio

    import httpx
    from PIL import Image

    poison = io.BytesIO()
    Image.new("RGB", (77, 77), (10, 200, 10)).save(poison, format="JPEG")
    proxy = ProxyPipeline(small_pipeline, delay=0.2, poison_size=(77, 77))
    srv = loopback(create_app(make_settings(max_batch_size=4, max_batch_delay_ms=50), pipeline=proxy))

    async def go():
        async with httpx.AsyncClient(base_url=srv.url, timeout=30) as c:
            h = {"Content-Type": "image/jpeg"}
            bad = c.post("/v1/predict", content=poison.getvalue(), headers=h)
            good = [c.post("/v1/predict", content=small_jpeg, headers=h) for _ in range(2)]
            return await asyncio.gather(bad, *good)

    bad, *good = asyncio.run(go())
    err = assert_error(bad, 500, "internal_error")
    assert err["request_id"] in err["message"] and "poison" not in err["message"]  # details stay in the log
    assert [g.status_code for g in good] == [200, 200]
    assert any(len(call) > 1 for call in proxy.calls)  # they did share a batch before the rerun
    assert httpx.post(srv.url + "/v1/predict", content=small_jpeg, headers={"Content-Type": "image/jpeg"}).status_code == 200


def test_out_of_memory_for_one_frame_is_503(small_pipeline, small_jpeg):
    proxy = ProxyPipeline(small_pipeline, exhausted=True)
    with TestClient(create_app(make_settings(), pipeline=proxy)) as c:
        r = c.post("/v1/predict", content=small_jpeg, headers={"Content-Type": "image/jpeg"})
        assert_error(r, 503, "resource_exhausted")
        assert r.headers["retry-after"] == "1"
        assert c.get("/healthz").status_code == 200


def test_json_body_is_plain_json(client, small_pipeline):
    """The JSON answer is strict JSON (no NaN / Infinity: a refused fit's numbers are null), the same document
    for orjson and the standard library, and its outputs are the model's for the image sent."""
    import json

    from PIL import Image

    rgb, _ = glass_scene()
    empty = codecs.encode_depth_png16(np.zeros(rgb.shape[:2], np.float32))  # no readings: the fit is refused
    r = post(client, codecs.encode_png_rgb(rgb), empty, outputs="mask,glass_prob,aligned_depth",
             formats="glass_prob:f32.zst")
    assert r.status_code == 200, r.text

    def no_constants(name):
        raise AssertionError(f"{name} in a JSON answer")

    doc = json.loads(r.content, parse_constant=no_constants)
    assert doc == orjson.loads(r.content) and doc["model"] == small_pipeline.config.name
    assert doc["alignment"]["scale"] is None and doc["alignment"]["shift"] is None and doc["alignment"]["ok"] is False
    want = small_pipeline(np.asarray(Image.fromarray(rgb)))[0]
    got = {n: wire.decode_output(n, *wire.output_from_json(it)) for n, it in doc["outputs"].items()}
    np.testing.assert_array_equal(got["mask"], want.mask)
    np.testing.assert_allclose(got["glass_prob"], want.glass_prob, atol=1e-5)
    assert np.isnan(got["aligned_depth"]).all()  # no fit, no metric depth
