"""Fusion never loses sensor data silently: the `fusion` option and its pixel counts, end to end on a
real ClearGrasp frame, checked against the sensor depth decoded here and the fused depth returned."""

from __future__ import annotations

import numpy as np
import pytest

from silica_protocol import wire
from silica_protocol.wire import codecs


@pytest.fixture(scope="module")
def frame130(data):
    g = data / "glass_gt"
    return {"image": (g / "cleargrasp_130_rgb.jpg").read_bytes(),
            "depth": (g / "cleargrasp_130_depth_sensor_mm.png").read_bytes()}


def _post(client, frame, **fields):
    r = client.post("/v1/predict", files={"image": ("a.jpg", frame["image"], "image/jpeg"),
                                          "depth": ("d.png", frame["depth"], "image/png")},
                    data={"outputs": "mask,fused_depth", "formats": "fused_depth:f32.zst", **fields},
                    headers={"accept": wire.MEDIA_TYPES["binary"]})
    assert r.status_code == 200, r.text
    doc, blobs = wire.decode_result(r.content)
    return doc, wire.decode_outputs(doc, blobs)


@pytest.mark.parametrize("mode", ["replace", "fill"])
def test_counts_match_an_independent_tally(client, frame130, mode):
    doc, arrays = _post(client, frame130, fusion=mode)
    sensor = codecs.decode_depth_png16(frame130["depth"], 1000.0)
    fused, mask = arrays["fused_depth"], arrays["mask"]
    sv, fv = np.isfinite(sensor) & (sensor > 0), np.isfinite(fused) & (fused > 0)
    c = doc["fusion"]
    assert c["mode"] == mode
    assert c["kept"] == int((sv & fv & (fused == sensor)).sum())
    assert c["replaced"] == int((sv & fv & (fused != sensor)).sum())
    assert c["filled"] == int((~sv & fv).sum()) and c["invalidated"] == int((sv & ~fv).sum())
    np.testing.assert_array_equal(fused[~mask & sv], sensor[~mask & sv])  # outside glass: the sensor, always
    if mode == "fill":  # every reading kept, inside the glass too
        assert c["invalidated"] == 0 and c["replaced"] == 0
        np.testing.assert_array_equal(fused[mask & sv], sensor[mask & sv])
    else:  # the paper's rule: inside glass no sensor reading survives
        assert not (mask & sv & fv & (fused == sensor)).any()
        assert c["replaced"] + c["invalidated"] == int((mask & sv).sum())


def test_fill_keeps_more_of_the_sensor_than_replace(client, frame130):
    rep, _ = _post(client, frame130)
    fill, _ = _post(client, frame130, fusion="fill")
    assert rep["fusion"]["mode"] == "replace"  # the default
    assert fill["fusion"]["kept"] >= rep["fusion"]["kept"] + rep["fusion"]["invalidated"]


def test_a_bad_fusion_mode_is_refused(client, frame130):
    r = client.post("/v1/predict", files={"image": ("a.jpg", frame130["image"], "image/jpeg")},
                    data={"fusion": "average"})
    assert r.status_code == 422 and r.json()["error"]["code"] == "bad_parameter"
    with client.websocket_connect("/v1/stream") as ws:
        import orjson

        ws.send_text(orjson.dumps({"fusion": "fill"}).decode())
        ready = orjson.loads(ws.receive_text())
        assert ready["type"] == "ready" and ready["config"]["fusion"] == "fill"


@pytest.mark.parametrize("scale", ["1e-300", "1e-3", "1e9"])
def test_a_depth_scale_off_by_orders_of_magnitude_is_refused_before_compute(client, frame130, scale):
    """1e-300 used to answer 200 with an all-invalid fused depth and 1e9 a fit marked ok with 0 m
    everywhere; like 1e-3 (readings past 100 m) they are 422 bad_depth now."""
    r = client.post("/v1/predict", files={"image": ("a.jpg", frame130["image"], "image/jpeg"),
                                          "depth": ("d.png", frame130["depth"], "image/png")},
                    data={"depth_scale": scale, "outputs": "fused_depth"})
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "bad_depth" and "depth_scale" in err["message"]
    ok = client.post("/v1/predict", files={"image": ("a.jpg", frame130["image"], "image/jpeg"),
                                           "depth": ("d.png", frame130["depth"], "image/png")},
                     data={"depth_scale": "1000", "outputs": "fused_depth"})
    assert ok.status_code == 200
