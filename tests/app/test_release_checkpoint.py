"""The paper authors' release layout behind the real app: the service says what it runs, and an RGB-D frame
comes back as the release's own steps (tests/release_reference.py) compute it; edge fusion on the robot
gives the same repair."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image
from release_reference import release_fusion
from service_helpers import make_settings, wait_ready

from app.main import create_app
from silica_client.edge import fuse_locally
from silica_client.results import PredictResult
from silica_core.model.factory import build_release_checkpoint
from silica_core.model.pipeline import SilicaPipeline
from silica_protocol import wire
from silica_protocol.wire import codecs


@pytest.fixture(scope="module")
def release_client(tmp_path_factory):
    path = build_release_checkpoint(tmp_path_factory.mktemp("release") / "silica-v1-0")
    pipe = SilicaPipeline.from_pretrained(path, device="cpu", processing_resolution=96)
    with TestClient(create_app(make_settings(), pipeline=pipe)) as c:
        wait_ready(c)
        yield c


@pytest.fixture(scope="module")
def frame(shared_data):
    """A real ClearGrasp photo, downsized to 320x180 (a tenth of the pixels: the tiny model's forward is cheap,
    the frame's decoding and fusion are not)."""
    im = Image.open(shared_data / "glass_gt" / "cleargrasp_080_rgb.jpg").convert("RGB").resize((320, 180))
    return codecs.encode_jpeg(np.asarray(im))


def _post(client, image, depth=None, **fields):
    files = {"image": ("image.jpg", image, "image/jpeg")}
    if depth is not None:
        files["depth"] = ("depth.png", depth, "image/png")
    r = client.post("/v1/predict", files=files, data=fields, headers={"accept": wire.MEDIA_TYPES["binary"]})
    assert r.status_code == 200, r.text
    doc, blobs = wire.unpack(r.content)
    return doc, {k: wire.decode_output(k, doc["outputs"][k], blobs[k]) for k in doc["outputs"]}, r.content


def test_info_says_the_release_runs_with_its_threshold(release_client):
    info = release_client.get("/v1/info").json()
    m = info["model"]
    assert (m["family"], m["layout"], m["tasks"], m["depth_kind"]) == ("silica", "silica-release",
                                                                        ["segmentation", "depth"], "disparity")
    assert m["mask_threshold"] == 0.5 and m["map_resize"] == "nearest-exact" and m["pad_multiple"] == 1
    assert {"mask", "glass_prob", "fused_depth"} <= set(info["outputs"])


def test_an_rgbd_frame_is_repaired_as_the_release_repairs_it(release_client, frame):
    _, maps, _ = _post(release_client, frame, outputs="mask,glass_prob,depth_map", formats="glass_prob:f32.zst,"
                       "depth_map:f32.zst")
    mask, depth = maps["mask"], maps["depth_map"]
    assert 0 < mask.mean() < 1
    np.testing.assert_array_equal(mask, maps["glass_prob"] > 0.5)
    # a 16-bit sensor frame whose background follows the model's map (a well-posed fit), blind in a band, and
    # seeing through the glass
    rng = np.random.default_rng(0)
    mm = np.round(1000.0 / (0.2 + 1.6 * depth) * (1 + rng.normal(0, 0.003, depth.shape))).astype(np.uint16)
    mm[60:70] = 0
    mm[mask] = 6000
    doc, out, _ = _post(release_client, frame, codecs.encode_depth_png16(mm.astype(np.float32) / 1000.0),
                        outputs="mask,fused_depth", formats="fused_depth:f32.zst")
    np.testing.assert_array_equal(out["mask"], mask)  # the depth does not change the model's answer
    ref, scale, ref_disp = release_fusion(depth, mask, mm.astype(np.float32) / 1000.0)
    assert scale > 0 and doc["alignment"]["ok"]
    posed = ref_disp > 1e-3
    fused = out["fused_depth"]
    both = posed & (ref > 0)
    assert np.abs(fused[both] - ref[both]).max() <= 1e-3
    assert np.isnan(fused[posed & (ref == 0)]).all() and doc["fusion"]["replaced"] == int((mask & (mm > 0)).sum())


def test_edge_fusion_on_the_robot_fits_as_the_service_does(release_client, frame):
    doc, maps, _ = _post(release_client, frame, outputs="mask,depth_map", formats="depth_map:f32.zst")
    depth = maps["depth_map"]
    sensor = (1.0 / (0.3 + 1.2 * depth)).astype(np.float32)
    background = np.flatnonzero(~maps["mask"])
    sensor.reshape(-1)[background[::10]] = 0.001  # 1 mm: left out of the release's fit, in the service and on the robot
    server_doc, server, _ = _post(release_client, frame, codecs.encode_depth_png16(sensor), outputs="fused_depth",
                                  formats="fused_depth:f32.zst")
    _, _, body = _post(release_client, frame, outputs="glass_prob,depth_map", resolution="model",
                       formats="glass_prob:f32.zst,depth_map:f32.zst")
    small = PredictResult.from_binary(body)
    assert small.header["maps"]["fit_select"] == "release" and small.header["maps"]["resize"] == "nearest-exact"
    sensor_m = codecs.decode_depth_png16(codecs.encode_depth_png16(sensor), 1000.0)
    local = fuse_locally(small, sensor_m, outputs=("fused_depth",))
    assert local.alignment.points_used == server_doc["alignment"]["points_used"]
    np.testing.assert_allclose(local.outputs["fused_depth"], server["fused_depth"], rtol=1e-5, equal_nan=True)


def test_the_releases_own_alignment_rule_per_request_and_on_the_edge(release_client, frame):
    """``alignment=release`` on a frame whose sensor runs against the model's map (a negative scale): the service
    gives what the release's steps give, pixel for pixel; the default refuses the fit; edge fusion follows
    ``maps.alignment``."""
    _, maps, _ = _post(release_client, frame, outputs="mask,depth_map", formats="depth_map:f32.zst")
    mask, depth = maps["mask"], maps["depth_map"]
    mm = np.round(1000.0 / (0.2 + 1.6 * (1.0 - depth))).astype(np.uint16)  # nearer where the model says farther
    mm[mask] = 6000
    png = codecs.encode_depth_png16(mm.astype(np.float32) / 1000.0)
    ref, scale, _ = release_fusion(depth, mask, mm.astype(np.float32) / 1000.0)
    assert scale < 0
    checked, out, _ = _post(release_client, frame, png, outputs="fused_depth", formats="fused_depth:f32.zst")
    assert not checked["alignment"]["ok"] and "non-positive scale" in checked["alignment"]["reason"]
    assert np.isnan(out["fused_depth"][mask]).all()
    doc, out, _ = _post(release_client, frame, png, outputs="fused_depth", formats="fused_depth:f32.zst",
                        alignment="release")
    assert doc["alignment"]["ok"] and "used anyway" in doc["alignment"]["reason"]
    np.testing.assert_allclose(np.nan_to_num(out["fused_depth"]), ref, rtol=2e-5, atol=0)
    _, _, body = _post(release_client, frame, outputs="glass_prob,depth_map", resolution="model", alignment="release",
                       formats="glass_prob:f32.zst,depth_map:f32.zst")
    small = PredictResult.from_binary(body)
    assert small.header["maps"]["alignment"] == "release"
    local = fuse_locally(small, codecs.decode_depth_png16(png, 1000.0), outputs=("fused_depth",))
    np.testing.assert_allclose(local.outputs["fused_depth"], out["fused_depth"], rtol=1e-5, equal_nan=True)
    r = release_client.post("/v1/predict", files={"image": ("i.jpg", frame, "image/jpeg")},
                            data={"alignment": "exact"})
    assert r.status_code == 422 and r.json()["error"]["code"] == "bad_parameter"
