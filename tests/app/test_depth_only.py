"""A depth-only checkpoint (Marigold's layout, saved by diffusers) behind the real app: the service
says what it has, refuses what it has not with a stable code, and aligns in the model's own space."""

from __future__ import annotations

import numpy as np
import orjson
import pytest
from fastapi.testclient import TestClient
from service_helpers import make_settings, wait_ready

from app.main import create_app
from silica_core.model.factory import build_marigold_checkpoint
from silica_core.model.pipeline import SilicaPipeline
from silica_protocol import wire
from silica_protocol.wire import codecs


@pytest.fixture(scope="module")
def depth_client(tmp_path_factory):
    path = build_marigold_checkpoint(tmp_path_factory.mktemp("marigold") / "m", prediction_type="depth")
    pipe = SilicaPipeline.from_pretrained(path, device="cpu", processing_resolution=64)
    with TestClient(create_app(make_settings(), pipeline=pipe)) as c:
        wait_ready(c)
        yield c


def _post(client, image, depth=None, **fields):
    files = {"image": ("image.jpg", image, "image/jpeg")}
    if depth is not None:
        files["depth"] = ("depth.png", depth, "application/octet-stream")
    return client.post("/v1/predict", files=files, data=fields, headers={"accept": wire.MEDIA_TYPES["binary"]})


def test_info_lists_only_the_outputs_the_model_has(depth_client):
    info = depth_client.get("/v1/info").json()
    assert info["model"]["family"] == "marigold" and info["model"]["tasks"] == ["depth"]
    assert info["model"]["depth_kind"] == "depth" and info["model"]["mask_threshold"] is None
    assert set(info["outputs"]) == {"depth_map", "aligned_depth", "fused_depth", "points"}
    assert info["default_outputs"].startswith("depth_map ")


@pytest.mark.parametrize("outputs", ["mask", "glass_prob", "disparity,fused_depth"])
def test_asking_for_what_it_has_not_is_a_422_with_a_stable_code(depth_client, small_jpeg, outputs):
    r = _post(depth_client, small_jpeg, outputs=outputs)
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "output_unavailable" and "available: depth_map" in err["message"]
    with depth_client.websocket_connect("/v1/stream") as ws:
        ws.send_text(orjson.dumps({"outputs": outputs.split(",")}).decode())
        doc = orjson.loads(ws.receive_text())
        assert doc["type"] == "error" and doc["error"]["code"] == "output_unavailable"


def test_fusion_fits_depth_to_metres_and_fills_only_holes(depth_client, small_jpeg):
    r = _post(depth_client, small_jpeg, formats="depth_map:f32.zst", outputs="depth_map")
    doc, blobs = wire.unpack(r.content)
    d = wire.decode_output("depth_map", doc["outputs"]["depth_map"], blobs["depth_map"])
    assert doc["depth_kind"] == "depth" and doc["glass_fraction"] is None and doc["alignment"] is None
    # a sensor that sees the scene as 2.5 * d + 0.4 metres, blind in a band and a corner
    sensor = (2.5 * d.astype(np.float64) + 0.4).astype(np.float32)
    sensor[40:50] = np.nan
    sensor[:8, :8] = 0.0
    valid = np.isfinite(sensor) & (sensor > 0)
    r = _post(depth_client, small_jpeg, codecs.encode_npy(sensor, dtype="float32"),
              formats="fused_depth:f32.zst,aligned_depth:f32.zst", outputs="aligned_depth,fused_depth")
    assert r.status_code == 200, r.text
    doc, blobs = wire.unpack(r.content)
    al = doc["alignment"]
    assert al["ok"] and al["space"] == "depth" and al["points_used"] == int(valid.sum())
    assert al["scale"] == pytest.approx(2.5, rel=1e-4) and al["shift"] == pytest.approx(0.4, abs=1e-4)
    aligned = wire.decode_output("aligned_depth", doc["outputs"]["aligned_depth"], blobs["aligned_depth"])
    fused = wire.decode_output("fused_depth", doc["outputs"]["fused_depth"], blobs["fused_depth"])
    np.testing.assert_allclose(aligned, 2.5 * d + 0.4, rtol=1e-4)  # depth space: no inversion
    np.testing.assert_array_equal(fused[valid], sensor[valid])  # no reading replaced: nothing says glass
    np.testing.assert_allclose(fused[~valid], (2.5 * d + 0.4)[~valid], rtol=1e-4)  # holes filled by the model


def test_the_releases_alignment_rule_is_for_disparity_models(depth_client, small_jpeg, small_depth_png):
    r = _post(depth_client, small_jpeg, small_depth_png, alignment="release")
    assert r.status_code == 422, r.text
    assert r.json()["error"]["code"] == "bad_parameter" and "disparity" in r.json()["error"]["message"]
