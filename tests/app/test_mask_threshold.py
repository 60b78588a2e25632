"""The per-call `mask_threshold` (one field in silica_protocol.wire.options): over the HTTP form, the query
string and the stream config, the mask is `glass_prob > mask_threshold` with the threshold asked for (the
checkpoint's when none is), `maps.mask_threshold` says the one used, and a bad value is 422 bad_parameter."""

from __future__ import annotations

import numpy as np
import orjson
import pytest

from silica_protocol import wire

FIELDS = {"outputs": "mask,glass_prob", "formats": "glass_prob:f32.zst"}  # glass_prob exact: the mask is checkable


def predict(client, image, **fields):
    r = client.post("/v1/predict", files={"image": ("image.jpg", image, "image/jpeg")}, data=fields,
                    headers={"accept": wire.MEDIA_TYPES["binary"]})
    assert r.status_code == 200, r.text
    header, blobs = wire.decode_result(r.content)
    return header, wire.decode_outputs(header, blobs)


@pytest.fixture(scope="module")
def thresholds(client, small_jpeg):
    """Two thresholds that cut this frame's glass probability in different places (the toy model's maps
    are not at 0 / 1), and the checkpoint's own."""
    _, out = predict(client, small_jpeg, **FIELDS)
    lo, hi = np.quantile(out["glass_prob"], [0.3, 0.7])
    assert 0 < lo < hi < 1
    return float(lo), float(hi), client.get("/v1/info").json()["model"]["mask_threshold"]


def test_the_mask_is_cut_at_the_threshold_asked_for(client, small_jpeg, thresholds):
    lo, hi, default = thresholds
    masks = {}
    for t in (lo, hi, None):
        header, out = predict(client, small_jpeg, **FIELDS, **({"mask_threshold": repr(t)} if t is not None else {}))
        np.testing.assert_array_equal(out["mask"], out["glass_prob"] > (default if t is None else t))
        assert header["glass_fraction"] == pytest.approx(out["mask"].mean())
        masks[t] = out["mask"]
    assert masks[lo].sum() > masks[hi].sum()  # it took effect: more glass at the lower threshold


def test_as_a_query_parameter_with_a_raw_body(client, small_jpeg, thresholds):
    lo, _, _ = thresholds
    r = client.post("/v1/predict", content=small_jpeg, params={**FIELDS, "mask_threshold": repr(lo)},
                    headers={"content-type": "image/jpeg", "accept": wire.MEDIA_TYPES["binary"]})
    header, blobs = wire.decode_result(r.content)
    out = wire.decode_outputs(header, blobs)
    np.testing.assert_array_equal(out["mask"], out["glass_prob"] > lo)


def test_at_the_models_resolution_maps_say_the_threshold_used(client, small_jpeg, thresholds):
    lo, _, default = thresholds
    fields = {"outputs": "glass_prob,depth_map", "resolution": "model"}
    assert predict(client, small_jpeg, **fields)[0]["maps"]["mask_threshold"] == default
    header, out = predict(client, small_jpeg, **fields, mask_threshold=repr(lo))
    assert header["maps"]["mask_threshold"] == lo
    # ... and the mask at the model's size is cut with it too
    header, out = predict(client, small_jpeg, outputs="mask,glass_prob", formats="glass_prob:f32.zst",
                          resolution="model", mask_threshold=repr(lo))
    np.testing.assert_array_equal(out["mask"], out["glass_prob"] > lo)


@pytest.mark.parametrize("bad", ["0", "1", "-0.2", "1.5", "nan", "inf", "half", "0_5", ""])
def test_a_bad_threshold_is_422_bad_parameter(client, small_jpeg, bad):
    r = client.post("/v1/predict", files={"image": ("image.jpg", small_jpeg, "image/jpeg")},
                    data={"mask_threshold": bad})  # (an empty one too, as for seq and stamp: not a number)
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "bad_parameter" and "mask_threshold" in err["message"]


def test_in_the_stream_config(client, small_jpeg, thresholds):
    lo, _, _ = thresholds
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_text(orjson.dumps({"outputs": ["mask", "glass_prob"], "formats": {"glass_prob": "f32.zst"},
                                   "mask_threshold": lo}).decode())
        ready = orjson.loads(ws.receive_text())
        assert ready["type"] == "ready" and ready["config"]["mask_threshold"] == lo
        ws.send_bytes(wire.pack({"seq": 1}, {"image": small_jpeg}, magic=wire.FRAME_MAGIC))
        header, blobs = wire.decode_result(ws.receive()["bytes"])
    out = wire.decode_outputs(header, blobs)
    np.testing.assert_array_equal(out["mask"], out["glass_prob"] > lo)
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_text(orjson.dumps({"mask_threshold": 1.0}).decode())
        msg = orjson.loads(ws.receive_text())
        assert msg["type"] == "error" and msg["error"]["code"] == "bad_parameter"
