import json

import numpy as np
from PIL import Image

from silica_core.cli import main


def test_predict_on_real_cleargrasp_frame_writes_everything(tmp_path, shared_data, manifest):
    f = manifest["glass_gt"]["frames"]["080"]
    k = manifest["glass_gt"]["intrinsics"]
    rc = main(["predict", str(shared_data / f["rgb"]), "--depth", str(shared_data / f["depth_sensor"]),
               "--intrinsics", f"{k['fx']},{k['fy']},{k['cx']},{k['cy']}", "--out", str(tmp_path)])
    assert rc == 0
    summary = json.loads((tmp_path / "cleargrasp_080_rgb.json").read_text())
    assert summary["size"] == {"height": 720, "width": 1280}
    assert set(summary["files"]) >= {"mask", "disparity", "overlay", "aligned_depth", "fused_depth", "points"}
    for name in summary["files"].values():
        assert (tmp_path / name).stat().st_size > 0
    mask = Image.open(tmp_path / summary["files"]["mask"])
    assert mask.mode == "1" and mask.size == (1280, 720)
    fused = np.asarray(Image.open(tmp_path / summary["files"]["fused_depth"]))
    assert fused.dtype == np.uint16 and fused.shape == (720, 1280)
    al = summary["alignment"]
    assert set(al) == {"scale", "shift", "points_used", "residual_rms", "ok", "reason", "space"} and al["space"] == "disparity"
    ply = (tmp_path / summary["files"]["points"]).read_bytes()
    assert ply.startswith(b"ply\nformat binary_little_endian 1.0\n")
    assert f"element vertex {summary['points']}".encode() in ply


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
    assert "family silica, tasks segmentation, depth" in out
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
