"""SDK request building, result decoding and retry policy against a small real ASGI server."""

from __future__ import annotations

import socket
import time

import httpx
import numpy as np
import pytest
from PIL import Image

from silica_client import (
    AsyncSilicaClient,
    AuthError,
    BadRequestError,
    ConnectionFailed,
    RetryPolicy,
    ServiceUnavailable,
    SilicaClient,
)
from silica_client.asgi import SyncASGITransport
from silica_client.retry import parse_retry_after
from silica_protocol.wire import codecs

RNG = np.random.default_rng(0)
IMG = RNG.integers(0, 256, size=(48, 64, 3), dtype=np.uint8)


@pytest.fixture
def server(contract_server):
    return contract_server


def sync_client(server, **kw):
    sleeps: list[float] = []
    c = SilicaClient("http://testserver", transport=SyncASGITransport(server.app, run_lifespan=False),
                     sleep=sleeps.append, **kw)
    return c, sleeps


def test_numpy_image_is_sent_losslessly_and_outputs_decode_to_documented_types(server):
    c, _ = sync_client(server)
    r = c.predict(IMG, frame_id="f1", seq=7, stamp=12.5)
    assert server.calls[0]["headers"]["accept"] == "application/x-silica"
    assert r.format == "binary"
    assert r.mask.dtype == bool and r.mask.shape == (48, 64)
    np.testing.assert_array_equal(r.mask, IMG[..., 0] > 127)  # the PNG the SDK made is lossless
    assert r.disparity.dtype == np.float32
    np.testing.assert_allclose(r.disparity, IMG[..., 1] / 255.0, atol=1e-3)  # f16.zst
    assert (r.frame.frame_id, r.frame.seq, r.frame.stamp) == ("f1", 7, 12.5)
    assert r.timings.queue == 2.0 and r.timings.compute == 3.0 and r.timings.round_trip > 0
    assert r.attempts == 1 and r.nbytes > 0 and r.fused_depth is None


def test_image_inputs_path_bytes_pil_all_arrive(server, tmp_path):
    c, _ = sync_client(server)
    jpg = codecs.encode_jpeg(IMG)
    p = tmp_path / "x.jpg"
    p.write_bytes(jpg)
    c.predict(str(p))
    c.predict(jpg)
    c.predict(Image.fromarray(IMG))
    c.predict(IMG[..., 0])  # grey array
    sent = [call["files"]["image"] for call in server.calls]
    assert sent[0] == jpg and sent[1] == jpg  # files and bytes go untouched
    np.testing.assert_array_equal(codecs.decode_image(sent[2]), IMG)
    assert codecs.decode_image(sent[3]).shape == (48, 64, 3)
    with pytest.raises(TypeError):
        c.predict(123)


def test_depth_units_metres_millimetres_npy_and_scale(server):
    c, _ = sync_client(server)
    metres = RNG.uniform(0.3, 4.0, size=(48, 64)).astype(np.float32)
    metres[0, :5] = np.nan
    r = c.predict(IMG, depth=metres, depth_units="m")
    assert float(server.calls[-1]["fields"]["depth_scale"]) == 1000.0
    assert np.isnan(r.fused_depth[0, :5]).all()
    np.testing.assert_allclose(r.fused_depth[1:], metres[1:], atol=5.1e-4)  # millimetre PNG
    mm = np.rint(metres[1:] * 1000).astype(np.uint16)
    r = c.predict(IMG[1:], depth=mm, depth_units="mm", formats={"fused_depth": "f32.zst"})
    np.testing.assert_allclose(r.fused_depth, mm / 1000.0, rtol=1e-6)
    r = c.predict(IMG, depth=metres, depth_units="m", depth_encoding="npy", formats="fused_depth:f32.zst")
    np.testing.assert_array_equal(r.fused_depth[1:], metres[1:])  # npy keeps every bit
    tum = np.full((48, 64), 5000, np.uint16)  # TUM: 5000 units per metre
    r = c.predict(IMG, depth=codecs.encode_depth_png16(tum.astype(float), 1.0), depth_scale=5000)
    assert float(server.calls[-1]["fields"]["depth_scale"]) == 5000.0
    np.testing.assert_allclose(r.fused_depth, 1.0)
    with pytest.raises(ValueError, match="units"):
        c.predict(IMG, depth=metres)  # an array with no stated units is refused, not guessed
    with pytest.raises(ValueError):
        c.predict(IMG, depth=metres, depth_units="inch")


def test_fields_intrinsics_outputs_formats_timeout(server):
    c, _ = sync_client(server, api_key="k123")
    c.predict(IMG, intrinsics=(500, 501.5, 32, 24), outputs=["mask", "disparity"], formats={"mask": "rle"},
              timeout=2.0)
    f = server.calls[0]["fields"]
    assert f["intrinsics"] == "500.0,501.5,32.0,24.0"
    assert f["outputs"] == "mask,disparity" and f["formats"] == "mask:rle"
    assert 1900 <= int(f["timeout_ms"]) <= 2000
    assert server.calls[0]["headers"]["authorization"] == "Bearer k123"
    c.predict(IMG, intrinsics={"fx": 1, "fy": 2, "cx": 3, "cy": 4})
    assert server.calls[1]["fields"]["intrinsics"] == "1.0,2.0,3.0,4.0"
    with pytest.raises(ValueError):
        c.predict(IMG, intrinsics=(1, 2, 3))


def test_json_format_only_when_asked_and_matches_binary(server):
    c, _ = sync_client(server)
    b = c.predict(IMG, formats={"mask": "rle"})
    j = c.predict(IMG, formats={"mask": "rle"}, response_format="json")
    assert server.calls[1]["headers"]["accept"] == "application/json"
    assert j.format == "json" and b.format == "binary"
    np.testing.assert_array_equal(j.mask, b.mask)
    np.testing.assert_array_equal(j.disparity, b.disparity)
    assert j.nbytes > b.nbytes  # base64 costs bytes


def test_503_is_retried_with_retry_after_plus_jitter_then_succeeds(server):
    server.script = [(503, {"Retry-After": "2"}, {"code": "queue_full", "message": "full"}),
                     (503, {"Retry-After": "1"}, {"code": "queue_full", "message": "full"})]
    c, sleeps = sync_client(server, retry=RetryPolicy(max_retries=3, backoff_base=0.1))
    r = c.predict(IMG)
    assert r.attempts == 3 and len(server.calls) == 3
    assert 2.0 <= sleeps[0] < 2.1 and 1.0 <= sleeps[1] < 1.2  # Retry-After is a floor; jitter < backoff


def test_503_gives_up_after_bounded_retries(server):
    server.script = [(503, {}, {"code": "queue_full", "message": "full"})] * 10
    c, sleeps = sync_client(server, retry=2)
    with pytest.raises(ServiceUnavailable) as ei:
        c.predict(IMG)
    assert ei.value.attempts == 3 and ei.value.code == "queue_full" and len(server.calls) == 3
    assert len(sleeps) == 2 and all(0 < s < 1 for s in sleeps)


def test_4xx_is_never_retried(server):
    for status, exc in ((422, BadRequestError), (401, AuthError), (413, BadRequestError), (429, BadRequestError)):
        server.calls.clear()
        server.script = [(status, {"Retry-After": "0"}, {"code": f"c{status}", "message": "no"})]
        c, sleeps = sync_client(server, retry=5)
        with pytest.raises(exc) as ei:
            c.predict(IMG)
        assert ei.value.status == status and ei.value.code == f"c{status}" and ei.value.request_id == "r1"
        assert len(server.calls) == 1 and sleeps == []


def test_retry_never_waits_past_the_call_timeout(server):
    server.script = [(503, {"Retry-After": "5"}, {"code": "not_ready", "message": "warming"})]
    c, sleeps = sync_client(server, retry=3)
    with pytest.raises(ServiceUnavailable):
        c.predict(IMG, timeout=1.0)
    assert sleeps == [] and len(server.calls) == 1


def test_retry_sends_only_what_is_left_of_the_deadline(server):
    server.script = [(503, {"Retry-After": "0"}, {"code": "queue_full", "message": "full"})]
    c, _ = sync_client(server, retry=RetryPolicy(max_retries=1, backoff_base=0.01),
                       )
    c._sleep = time.sleep  # a real wait, so the deadline shrinks
    c.predict(IMG, timeout=5.0)
    first, second = (int(call["fields"]["timeout_ms"]) for call in server.calls)
    assert second < first


def test_connection_refused_is_retried_then_reported():
    with socket.socket() as s:  # bound, never listening: connections are refused, and no other test can take it
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        sleeps = []
        with SilicaClient(f"http://127.0.0.1:{port}", retry=2, sleep=sleeps.append) as c:
            with pytest.raises(ConnectionFailed):
                c.predict(IMG)
    assert len(sleeps) == 2


def test_retry_policy_delays_and_retry_after_parsing():
    p = RetryPolicy(max_retries=3, backoff_base=0.2, backoff_max=1.0)
    for k in range(6):
        b = min(1.0, 0.2 * 2 ** k)
        d = p.delay(k)
        assert b / 2 <= d < b
        assert 3.0 <= p.delay(k, 3.0) < 3.0 + b
    assert p.delay(0, 1000.0) < p.retry_after_max + 0.2
    assert p.should_retry(503, 2) and not p.should_retry(503, 3) and not p.should_retry(504, 0)
    assert not p.should_retry(400, 0)
    assert parse_retry_after("3") == 3.0 and parse_retry_after(None) is None and parse_retry_after("soon") is None
    assert 9 <= parse_retry_after("Wed, 21 Oct 2015 07:28:10 GMT", now=1445412480.0) <= 11


async def test_async_client_same_contract(server):
    server.script = [(503, {"Retry-After": "0"}, {"code": "queue_full", "message": "full"}),
                     (422, {}, {"code": "depth_required", "message": "send depth"})]
    sleeps = []

    async def fake_sleep(d):
        sleeps.append(d)

    async with AsyncSilicaClient("http://t", transport=httpx.ASGITransport(server.app), sleep=fake_sleep) as c:
        with pytest.raises(BadRequestError) as ei:
            await c.predict(IMG)
        assert ei.value.code == "depth_required" and len(server.calls) == 2 and len(sleeps) == 1
        r = await c.predict(IMG, depth=np.ones((48, 64), np.float32), depth_units="m", seq=3)
        np.testing.assert_allclose(r.fused_depth, 1.0)
        np.testing.assert_array_equal(r.mask, IMG[..., 0] > 127)
        assert r.frame.seq == 3


def test_the_sdk_imports_without_torch_diffusers_or_app(tmp_path):
    import subprocess
    import sys

    code = ("import sys, silica_client, silica_client.stream, silica_client.load, silica_client.asgi, silica_client.results; "
            "bad = [m for m in ('torch', 'diffusers', 'transformers', 'app', 'fastapi') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    # from another folder: what is importable is what is installed, not the checkout
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr


def test_wait_ready_stops_when_the_server_process_exits():
    import subprocess
    import sys

    from silica_client import SilicaClient, SilicaClientError

    proc = subprocess.Popen([sys.executable, "-c", "import sys; sys.exit(3)"])
    t0 = time.monotonic()
    with socket.socket() as s:  # a port bound and never listening: nothing else can answer on it meanwhile
        s.bind(("127.0.0.1", 0))
        with SilicaClient(f"http://127.0.0.1:{s.getsockname()[1]}", timeout=1) as c:
            with pytest.raises(SilicaClientError, match="exited with 3"):
                c.wait_ready(60, 0.05, process=proc)
    assert time.monotonic() - t0 < 20  # not the 60 s timeout


def test_retryable_comes_from_the_server_flag_else_the_status():
    from silica_client.sdk import _error_from_response
    from silica_client.stream import _is_transient

    def resp(status, err):
        return httpx.Response(status, json={"error": err}, request=httpx.Request("POST", "http://x/v1/predict"))

    assert _error_from_response(resp(503, {"code": "queue_full", "message": "m", "retryable": True}), 1).retryable
    assert not _error_from_response(resp(422, {"code": "bad_depth", "message": "m", "retryable": False}), 1).retryable
    assert _error_from_response(resp(503, {"code": "queue_full", "message": "m"}), 1).retryable  # older server
    assert _is_transient({"code": "too_many_streams", "retryable": True})
    assert not _is_transient({"code": "too_many_streams", "retryable": False})  # the flag wins
    assert _is_transient({"code": "not_ready"}) and not _is_transient({"code": "unauthorized"})


@pytest.mark.parametrize("dropped", [httpx.RemoteProtocolError("peer closed connection without sending complete "
                                                               "message body"), httpx.ReadError("reset")])
def test_a_connection_dropped_mid_answer_is_retried(dropped):
    """A replica killed behind nginx can cut a response short: predict is idempotent, so the SDK tries
    again (it used to raise httpx's error straight to the caller)."""
    from silica_protocol import wire

    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request.url.path)
        if len(calls) == 1:
            raise dropped
        body = wire.encode_result(wire.ResultDocument(request_id="r", model="m", image={"height": 2, "width": 2},
                                                      outputs={}), {})
        return httpx.Response(200, content=body, headers={"content-type": wire.MEDIA_TYPES["binary"]})

    from silica_client.retry import RetryPolicy

    c = SilicaClient("http://test", transport=httpx.MockTransport(handler),
                     retry=RetryPolicy(max_retries=2, backoff_base=0.01, backoff_max=0.02))
    r = c.predict(np.zeros((2, 2, 3), np.uint8))
    assert r.attempts == 2 and calls == ["/v1/predict", "/v1/predict"]
    c2 = SilicaClient("http://test", transport=httpx.MockTransport(lambda _req: (_ for _ in ()).throw(dropped)),
                      retry=RetryPolicy(max_retries=1, backoff_base=0.01, backoff_max=0.02))
    with pytest.raises(ConnectionFailed, match="dropped the connection"):
        c2.predict(np.zeros((2, 2, 3), np.uint8))


def test_the_sdks_keywords_are_the_request_fields():
    """predict(**options) and stream(**options) list no option by hand: they are the service's fields, a
    typo is a TypeError that names them, and each is in the docstring with the field's own description."""
    from silica_client import sdk, stream
    from silica_protocol.wire.options import PredictFields, StreamConfig

    assert set(sdk.OPTIONS) == set(PredictFields.model_fields) - {"intrinsics", "depth_scale", "timeout_ms"}
    assert set(stream.OPTIONS) == set(StreamConfig.model_fields) - {"type", "depth_scale"}
    with pytest.raises(TypeError, match=r"unexpected keyword arguments \['fusoin'\]; the request options are: .*fusion"):
        sdk.build_predict_request(np.zeros((2, 2, 3), np.uint8), fusoin="fill")
    with pytest.raises(TypeError, match=r"\['outptus'\]"):
        stream.AsyncStream("http://x", outptus=["mask"])
    for name in sdk.OPTIONS:
        assert f"{name}: {PredictFields.model_fields[name].description}" in SilicaClient.predict.__doc__
    for name in stream.OPTIONS:
        assert f"{name}: {StreamConfig.model_fields[name].description}" in stream.AsyncStream.__doc__
