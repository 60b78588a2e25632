import json

import numpy as np
import pytest
from PIL import Image

from silica_core.cli import main


def _read_ply(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """A binary little-endian PLY of float x, y, z and uchar red, green, blue: ``(points, colours)``."""
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").split("\n")
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    assert [h for h in header if h.startswith("property")] == [
        "property float x", "property float y", "property float z",
        "property uchar red", "property uchar green", "property uchar blue"]
    n = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
    rec = np.frombuffer(data, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")],
                        count=n, offset=end)
    assert len(data) == end + n * 15
    return np.stack([rec["x"], rec["y"], rec["z"]], 1), np.stack([rec["r"], rec["g"], rec["b"]], 1)


def test_predict_on_real_cleargrasp_frame_writes_everything(tmp_path, shared_data, manifest, pipeline):
    """Every file ``silica predict`` writes holds what it should: the model's mask, the depth aligned by
    numpy's least squares (computed here from the model's map), the sensor's millimetres outside the
    glass, and the point cloud of the fused depth with the image's colours."""
    from expected_depth import expected

    from silica_protocol.wire import codecs

    f = manifest["glass_gt"]["frames"]["080"]
    k = manifest["glass_gt"]["intrinsics"]
    K = (k["fx"], k["fy"], k["cx"], k["cy"])
    rc = main(["predict", str(shared_data / f["rgb"]), "--depth", str(shared_data / f["depth_sensor"]),
               "--intrinsics", ",".join(str(v) for v in K), "--out", str(tmp_path)])
    assert rc == 0
    summary = json.loads((tmp_path / "cleargrasp_080_rgb.json").read_text())
    assert summary["size"] == {"height": 720, "width": 1280}
    assert set(summary["files"]) >= {"mask", "disparity", "overlay", "aligned_depth", "fused_depth", "points"}
    read = lambda name: (tmp_path / summary["files"][name]).read_bytes()  # noqa: E731
    rgb = codecs.decode_image((shared_data / f["rgb"]).read_bytes())
    sensor_mm = np.asarray(Image.open(shared_data / f["depth_sensor"])).astype(np.int64)
    want = pipeline(rgb)[0]  # the same default model, called directly
    mask = Image.open(tmp_path / summary["files"]["mask"])
    assert mask.mode == "1" and mask.size == (1280, 720)
    mask = np.asarray(mask, bool)
    assert (mask != want.mask).mean() < 1e-4  # the model's mask (up to a pixel at the threshold)
    prob = codecs.decode_prob_png8(read("glass_prob"))
    np.testing.assert_allclose(prob, want.glass_prob, atol=0.5 / 255 + 1e-4)
    assert summary["glass_fraction"] == pytest.approx(float(mask.mean()), abs=1e-4)
    # the alignment: least squares of the model's map to 1 / sensor depth over the background readings
    e = expected(want.depth_map, mask, sensor_mm / 1000.0, K)
    al = summary["alignment"]
    assert set(al) == {"scale", "shift", "points_used", "residual_rms", "ok", "reason", "space"} and al["space"] == "disparity"
    assert al["ok"] is e["ok"] is True and al["points_used"] == e["points_used"]
    assert al["scale"] == pytest.approx(e["scale"], rel=1e-3) and al["shift"] == pytest.approx(e["shift"], rel=1e-3)
    aligned = np.asarray(Image.open(tmp_path / summary["files"]["aligned_depth"])).astype(np.int64)
    fused = np.asarray(Image.open(tmp_path / summary["files"]["fused_depth"])).astype(np.int64)
    assert aligned.shape == fused.shape == (720, 1280)
    want_mm = np.where(np.isfinite(e["aligned_depth"]), np.rint(np.nan_to_num(e["aligned_depth"]) * 1000), 0)
    want_mm[want_mm > 65535] = 0
    assert np.abs(aligned - want_mm).max() <= 1  # millimetres, within rounding
    np.testing.assert_array_equal(fused[~mask], sensor_mm[~mask])  # the sensor's readings outside glass
    np.testing.assert_array_equal(fused[mask], aligned[mask])
    # the point cloud: the fused depth back-projected row by row, coloured by the image
    pts, cols = _read_ply(read("points"))
    v, u = np.nonzero(fused > 0)
    z = fused[v, u] / 1000.0
    assert len(pts) == summary["points"] == len(v)
    np.testing.assert_allclose(pts, np.stack([(u - K[2]) * z / K[0], (v - K[3]) * z / K[1], z], 1), atol=1e-5)
    np.testing.assert_array_equal(cols, rgb[v, u])


def test_predict_on_every_shared_rgb_image(tmp_path, shared_data):
    images = [shared_data / p for p in ("glass_wild/translab_demo_2.png", "nyu/nyu_raw_color.ppm",
                                        "nyu/nyu_bookstore_160x120_rgb.jpg", "rgbd/tum_color.png",
                                        "wild/depthanything_demo10_indoor_glass.jpg")]
    assert main(["predict", *map(str, images), "--out", str(tmp_path)]) == 0
    for p in images:
        s = json.loads((tmp_path / f"{p.stem}.json").read_text())
        assert s["alignment"] is None and (tmp_path / s["files"]["overlay"]).exists()


def test_predict_errors_are_reported_not_raised(tmp_path, shared_data, capsys):
    img = str(shared_data / "rgbd/tum_color.png")
    depth = str(shared_data / "glass_gt/cleargrasp_080_depth_sensor_mm.png")  # 1280x720 vs a 640x480 image
    assert main(["predict", img, "--depth", depth, "--out", str(tmp_path)]) == 1
    assert "shape_mismatch" in capsys.readouterr().err
    assert main(["predict", img, "--intrinsics", "1,2,3", "--out", str(tmp_path)]) == 1


def test_inspect_prints_the_profile_with_sources_and_refuses_what_it_would_refuse(tmp_path, capsys):
    from silica_core.model.factory import build_lotus_d_checkpoint, build_marigold_checkpoint

    assert main(["inspect"]) == 0
    out = capsys.readouterr().out
    assert "family silica (this project's layout, silica.json), tasks segmentation, depth" in out
    assert "processing_resolution  256" in out and "silica.json" in out
    assert "UNet2DConditionModel" in out and "2.89 M parameters" in out
    path = build_marigold_checkpoint(tmp_path / "m", prediction_type="disparity", scheduler_prediction="v_prediction")
    assert main(["inspect", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    rows = {r["field"]: r for r in doc["fields"]}
    assert rows["prediction_type"]["value"] == '"v_prediction"'
    assert rows["prediction_type"]["source"] == "scheduler/scheduler_config.json prediction_type"
    assert rows["depth_output"]["value"] == '"disparity"' and doc["outputs"][0] == "depth_map"
    assert doc["modules"]["unet"]["parameters"] > 0 and doc["modules"]["unet"]["dtypes"] == {
        "F32": doc["modules"]["unet"]["parameters"]}
    assert main(["inspect", str(build_lotus_d_checkpoint(tmp_path / "g", generative=True))]) == 1
    assert "Lotus-G" in capsys.readouterr().err


def test_inspect_and_build_model_know_the_papers_release(tmp_path, capsys):
    """The release's tiny layout from ``build-model``; ``inspect`` names it, with each convention's source."""
    assert main(["build-model", str(tmp_path / "r"), "--layout", "silica-release"]) == 0
    capsys.readouterr()
    assert main(["inspect", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert "family silica (the paper authors' release layout), tasks segmentation, depth, depth head predicts " \
           "disparity; outputs: mask, glass_prob" in out
    lines = {line.split()[0]: line for line in out.splitlines() if line.startswith("  ") and line.split()}
    assert "model_index.json _class_name='SILICA'" in lines["family"]
    for field, value in (("conditioning", '"prompt+switcher"'), ("glass_reduce", '"minmax-max"'),
                         ("processing_resolution", "768"), ("fit_select", '"release"')):
        assert value in lines[field] and lines[field].endswith("release default"), lines[field]
    assert "the release samples it" in lines["vae_latent"]
    assert "F16 100%" in out  # its weights are stored in float16


def test_predict_with_a_depth_only_checkpoint(tmp_path, shared_data):
    from silica_core.model.factory import build_marigold_checkpoint

    path = build_marigold_checkpoint(tmp_path / "m", prediction_type="depth")
    g = shared_data / "glass_gt"
    assert main(["predict", str(g / "cleargrasp_080_rgb.jpg"), "--depth", str(g / "cleargrasp_080_depth_sensor_mm.png"),
                 "--model", str(path), "--processing-resolution", "64", "--out", str(tmp_path / "o")]) == 0
    s = json.loads((tmp_path / "o" / "cleargrasp_080_rgb.json").read_text())
    assert s["depth_kind"] == "depth" and s["glass_fraction"] is None and "mask" not in s["files"]
    assert s["model"]["family"] == "marigold" and s["model"]["processing_resolution"] == 64
    assert s["alignment"]["space"] == "depth" and {"depth", "fused_depth"} <= set(s["files"])
