"""Evaluation on constructed cases gives exact, independently computed numbers."""

import json

import numpy as np
import pytest

from silica_core.datasets import cleargrasp_records, folder_records, load_item, open_records
from silica_core.evaluation.evaluate import evaluate_records, glass_region_scores
from silica_core.model.pipeline import Prediction, SilicaOutput
from silica_protocol.errors import InputError
from silica_protocol.wire.codecs import encode_depth_png16, encode_mask_png1, encode_png_rgb

H, W = 40, 60


class TablePredictor:
    """Stands in for the model: returns given predictions per image (the evaluation is under test)."""

    def __init__(self, preds):
        self.preds = list(preds)
        self.i = 0

    def __call__(self, rgb):
        p = self.preds[self.i]
        self.i += 1
        assert p.mask.shape == rgb.shape[:2]
        return SilicaOutput([p.glass_prob], [p.mask], [p.disparity])


def scene():
    """Background wall at 4 m with a glass pane at 2 m in columns 20:40; sensor sees the wall."""
    gt = np.full((H, W), 4.0, np.float32)
    gt[:, :10] = 3.0  # some depth variation in the background
    glass = np.zeros((H, W), bool)
    glass[5:35, 20:40] = True
    gt[glass] = 2.0
    sensor = np.where(glass, 4.0, gt).astype(np.float32)
    return gt, glass, sensor


def write_ds(root, items):
    for sub in ("images", "masks", "depth", "sensor_depth"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for name, (gt, mask, sensor) in items.items():
        (root / "images" / f"{name}.png").write_bytes(encode_png_rgb(np.zeros((H, W, 3), np.uint8)))
        (root / "masks" / f"{name}.png").write_bytes(encode_mask_png1(mask))
        (root / "depth" / f"{name}.png").write_bytes(encode_depth_png16(gt))
        (root / "sensor_depth" / f"{name}.png").write_bytes(encode_depth_png16(sensor))
    (root / "intrinsics.json").write_text(json.dumps({"fx": 50, "fy": 50, "cx": 30, "cy": 20}))


def test_perfect_prediction_scores_perfectly(tmp_path):
    gt, glass, sensor = scene()
    write_ds(tmp_path, {"a": (gt, glass, sensor)})
    disp = 0.5 * (1.0 / gt) + 0.1  # any positive affine map of the true disparity
    pred = Prediction(glass.astype(np.float32), glass, disp.astype(np.float32))
    res = evaluate_records(TablePredictor([pred]), folder_records(tmp_path), progress=False)
    assert res.segmentation["glass_iou"] == 1.0 and res.segmentation["miou"] == 1.0
    assert res.depth["abs_rel"] == pytest.approx(0.0, abs=1e-5) and res.depth["delta1"] == 1.0
    g = res.glass_depth
    assert g["mask_filter"]["abs_rel"] == pytest.approx(0.0, abs=1e-5)
    assert g["sensor"]["abs_rel"] == pytest.approx(1.0)  # reads 4 m on 2 m glass: |4-2|/2
    assert g["sensor"]["delta1"] == 0.0 and g["mask_filter"]["coverage"] == 1.0


def test_gt_mask_row_separates_the_depth_from_the_segmentation(tmp_path):
    """A model with perfect disparity but no mask repairs nothing (mask filter row = the sensor's error);
    the ground-truth-mask row (an oracle) shows its depth would have repaired the glass perfectly."""
    gt, glass, sensor = scene()
    write_ds(tmp_path, {"a": (gt, glass, sensor)})
    disp = (0.5 / gt + 0.1).astype(np.float32)
    pred = Prediction(np.zeros((H, W), np.float32), np.zeros((H, W), bool), disp)
    g = evaluate_records(TablePredictor([pred]), folder_records(tmp_path), progress=False).glass_depth
    assert g["mask_filter"]["abs_rel"] == pytest.approx(1.0) == g["sensor"]["abs_rel"]
    assert g["gt_mask_filter"]["abs_rel"] == pytest.approx(0.0, abs=1e-5)
    assert g["gt_mask_filter"]["coverage"] == 1.0


def test_iou_of_a_shifted_mask(tmp_path):
    gt, glass, sensor = scene()
    write_ds(tmp_path, {"a": (gt, glass, sensor), "b": (gt, np.zeros_like(glass), sensor)})
    shifted = np.roll(glass, 5, axis=1)  # 30 x 20 box moved 5 columns: overlap 30 x 15
    preds = [Prediction(shifted.astype(np.float32), shifted, (1 / gt).astype(np.float32)),
             Prediction(np.zeros((H, W), np.float32), np.zeros((H, W), bool), (1 / gt).astype(np.float32))]
    res = evaluate_records(TablePredictor(preds), folder_records(tmp_path), progress=False)
    iou_glass = (30 * 15) / (30 * 25)
    inter_bg = H * W - 30 * 25
    iou_bg = inter_bg / (H * W - 30 * 15)
    # image a: glass IoU and mean over both classes; image b: both empty -> glass IoU 1, mIoU = bg only = 1
    assert res.segmentation["glass_iou"] == pytest.approx((iou_glass + 1.0) / 2)
    assert res.segmentation["miou"] == pytest.approx(((iou_glass + iou_bg) / 2 + 1.0) / 2)
    assert res.glass_depth["n_images"] == 1  # b has no glass: left out of table III


def test_mask_filter_versus_no_filter_matches_a_direct_least_squares():
    gt, glass, sensor = scene()
    disp = (0.5 * (1.0 / gt) + 0.1).astype(np.float32)
    s_f, cov_f, _ = glass_region_scores(disp, glass, sensor, gt, glass, use_mask_filter=True)
    s_n, cov_n, fused = glass_region_scores(disp, glass, sensor, gt, glass, use_mask_filter=False)
    # no filter: the fit uses every pixel, glass included, against the sensor's see-through 1/4 m
    A = np.stack([disp.ravel().astype(np.float64), np.ones(H * W)], 1)
    (s, t), *_ = np.linalg.lstsq(A, 1.0 / sensor.ravel().astype(np.float64), rcond=None)
    expected = 1.0 / (s * disp[glass].astype(np.float64) + t)
    np.testing.assert_allclose(fused[glass], expected, rtol=1e-5)
    assert s_n.abs_rel == pytest.approx(np.mean(np.abs(expected - 2.0) / 2.0), rel=1e-5)
    assert s_f.abs_rel == pytest.approx(0.0, abs=1e-6) and s_n.abs_rel > 0.05
    assert cov_f == cov_n == 1.0


def test_affine_depth_matches_hand_computed_abs_rel(tmp_path):
    gt, glass, sensor = scene()
    write_ds(tmp_path, {"a": (gt, glass, sensor)})
    disp = (1.0 / gt).astype(np.float32)
    disp[:, :10] = 1.0 / 2.0  # wrong on the 3 m strip
    pred = Prediction(glass.astype(np.float32), glass, disp)
    res = evaluate_records(TablePredictor([pred]), folder_records(tmp_path), progress=False)
    A = np.stack([disp.ravel().astype(np.float64), np.ones(H * W)], 1)
    (s, t), *_ = np.linalg.lstsq(A, 1.0 / gt.ravel().astype(np.float64), rcond=None)
    a = 1.0 / np.maximum(s * disp.astype(np.float64) + t, 1.0 / 30.0)
    assert res.depth["abs_rel"] == pytest.approx(np.mean(np.abs(a - gt) / gt), rel=1e-4)


def test_grid_picture_is_written(tmp_path):
    """One row per image of six 140-pixel-high tiles: input, ground-truth mask, predicted mask over the input,
    ground-truth depth, predicted disparity, fused depth; each tile shows its own picture."""
    from PIL import Image

    gt, glass, sensor = scene()
    other = np.zeros_like(glass)
    other[10:30, 5:15] = True  # a second image: glass elsewhere, predicted nowhere
    write_ds(tmp_path / "d", {"a": (gt, glass, sensor), "b": (gt, other, gt)})
    preds = [Prediction(glass.astype(np.float32), glass, (1 / gt).astype(np.float32)),
             Prediction(np.zeros((H, W), np.float32), np.zeros((H, W), bool), (1 / gt).astype(np.float32))]
    evaluate_records(TablePredictor(preds), folder_records(tmp_path / "d"), progress=False,
                     grid_path=tmp_path / "g.png")
    img = np.asarray(Image.open(tmp_path / "g.png").convert("RGB"))
    tile_w = round(W * 140 / H)  # 210
    assert img.shape == (2 * (140 + 4) + 4, 6 * tile_w + 7 * 4, 3)

    def tile(row, col):
        y, x = 4 + row * 144, 4 + col * (tile_w + 4)
        return img[y:y + 140, x:x + tile_w].astype(int)

    for row, m in ((0, glass), (1, other)):
        shown = Image.fromarray(m.astype(np.uint8) * 255).resize((tile_w, 140), Image.BILINEAR)
        np.testing.assert_allclose(tile(row, 1)[..., 0], np.asarray(shown), atol=1)  # the ground-truth mask
        assert (tile(row, 0) == 0).all()  # the (black) input image
    assert tile(0, 2)[70, 105].tolist() == [0, 100, 128]  # predicted glass: blue blended over black (alpha 0.5)
    assert (tile(1, 2) == 0).all()  # nothing predicted: the input as it is
    assert tile(0, 3).std() > 10 and tile(0, 4).std() > 10  # depth pictures, not blank
    # the fused depth: repaired to the truth in the first image (a perfect prediction), the sensor's (the
    # truth too, here) in the second: the same picture as the ground truth's
    for row in (0, 1):
        np.testing.assert_allclose(tile(row, 5), tile(row, 3), atol=2)


def test_cleargrasp_adapter_reads_the_shared_frames(shared_data):
    recs = cleargrasp_records(str(shared_data))
    assert [r.name for r in recs] == ["cleargrasp_080", "cleargrasp_130"]
    it = load_item(recs[0])
    assert it.rgb.shape == (720, 1280, 3) and it.mask.shape == (720, 1280) and it.mask.any()
    assert it.intrinsics.fx == 921.0
    assert np.nanmax(it.depth) < 5 and np.isfinite(it.sensor_depth).any()
    assert [r.name for r in open_records(str(shared_data / "glass_gt"))] == [r.name for r in recs]


def test_unknown_dataset_is_refused(tmp_path):
    with pytest.raises(InputError):
        open_records(tmp_path)


def test_eigen_crop_scores_only_inside_the_crop(tmp_path):
    from silica_core.evaluation.evaluate import EvalOptions
    from silica_protocol.maths.metrics import EIGEN_CROP, eigen_crop_mask

    gt = np.full((480, 640), 3.0, np.float32)
    gt[:, 320:] = 5.0
    (tmp_path / "images").mkdir()
    (tmp_path / "depth").mkdir()
    (tmp_path / "images" / "a.png").write_bytes(encode_png_rgb(np.zeros((480, 640, 3), np.uint8)))
    (tmp_path / "depth" / "a.png").write_bytes(encode_depth_png16(gt))
    disp = (1.0 / gt).astype(np.float32)
    bad = disp.copy()
    bad[:45] = 0.9  # wrong only outside the crop: the top 45 rows
    bad[:, 601:] = 0.05  # and the right border
    preds = lambda: TablePredictor([Prediction(None, np.zeros((480, 640), bool), bad)])  # noqa: E731
    cropped = evaluate_records(preds(), folder_records(tmp_path), options=EvalOptions(eigen_crop=True), progress=False)
    full = evaluate_records(preds(), folder_records(tmp_path), progress=False)
    assert cropped.depth["abs_rel"] == pytest.approx(0.0, abs=1e-5) and full.depth["abs_rel"] > 0.05
    m = eigen_crop_mask((480, 640))
    assert m.sum() == (471 - 45) * (601 - 41) and m[EIGEN_CROP].all() and not m[44, 100] and m[45, 41]
    assert not m[470, 601] and m[470, 600]
    with pytest.raises(InputError, match="480x640"):
        eigen_crop_mask((240, 320))


def test_a_depth_only_prediction_is_scored_in_depth_space(tmp_path):
    gt, glass, sensor = scene()
    write_ds(tmp_path, {"a": (gt, glass, sensor)})
    depth_map = (0.2 * gt + 0.1).astype(np.float32)  # an affine map of the true depth, not of disparity

    class DepthOnly(TablePredictor):
        def __call__(self, rgb):  # noqa: ARG002 (the pipeline's call signature)
            return SilicaOutput([None], [None], [depth_map], "depth")

    res = evaluate_records(DepthOnly([]), folder_records(tmp_path), progress=False)
    assert res.segmentation["n_images"] == 0
    assert res.depth["abs_rel"] == pytest.approx(0.0, abs=1e-5) and res.depth["delta1"] == 1.0
    g = res.glass_depth
    # no predicted mask: the predicted-mask rows score nothing; the oracle row repairs the glass exactly
    assert g["no_filter"]["n_pixels"] == 0 and g["mask_filter"]["n_pixels"] == 0
    assert g["gt_mask_filter"]["abs_rel"] == pytest.approx(0.0, abs=1e-5) and g["gt_mask_filter"]["coverage"] == 1.0
