import numpy as np
import pytest
import torch

from silica_protocol.maths import metrics as M


def test_glass_iou_and_miou_match_torchmetrics(rng):
    from torchmetrics.classification import BinaryJaccardIndex, MulticlassJaccardIndex

    for _ in range(5):
        target = rng.random((30, 40)) > 0.7
        pred = target ^ (rng.random((30, 40)) > 0.85)
        tp, tt = torch.from_numpy(pred).long(), torch.from_numpy(target).long()
        assert M.glass_iou(pred, target) == pytest.approx(float(BinaryJaccardIndex()(tp, tt)), rel=1e-6)
        assert M.mean_iou(pred, target) == pytest.approx(
            float(MulticlassJaccardIndex(num_classes=2, average="macro")(tp, tt)), rel=1e-6)


def test_iou_constructed_cases():
    t = np.zeros((4, 4), bool)
    t[:2] = True  # 8 glass pixels
    p = np.zeros((4, 4), bool)
    p[:1] = True  # 4 of them predicted
    assert M.glass_iou(p, t) == pytest.approx(0.5)
    assert M.mean_iou(p, t) == pytest.approx((0.5 + 8 / 12) / 2)
    # a glass-free image predicted glass-free: glass IoU 1, background IoU 1
    z = np.zeros((3, 3), bool)
    assert M.glass_iou(z, z) == 1.0 and M.mean_iou(z, z) == 1.0
    acc = M.SegmentationAccumulator()
    acc.update(p, t)
    acc.update(z, z)
    s = acc.compute()
    assert s.n_images == 2 and s.glass_iou == pytest.approx(0.75)
    # a negative with a false positive, so negatives no longer flatter the average
    fp = np.zeros((3, 3), bool)
    fp[0, 0] = True
    acc.update(fp, z)
    s = acc.compute()
    assert s.glass_iou == pytest.approx(1.5 / 3)
    assert s.n_glass_images == 1 and s.glass_iou_glass_images == pytest.approx(0.5)
    assert s.negatives_clean == pytest.approx(0.5)  # one of two negatives predicted glass-free
    # pooled over every pixel of the dataset: TP 4, FP 1, FN 4
    assert s.pooled_glass_iou == pytest.approx(4 / 9)
    assert set(s.to_dict()) >= {"glass_iou", "miou", "n_images", "glass_iou_glass_images", "pooled_glass_iou"}


def test_align_affine_matches_lstsq_in_both_spaces(rng):
    gt = rng.uniform(0.5, 8.0, (20, 30))
    valid = rng.random(gt.shape) > 0.1
    pred_depth = 0.5 * gt + 0.3 + rng.normal(0, 0.05, gt.shape)
    out = M.align_affine(pred_depth, gt, valid, space="depth")
    A = np.stack([pred_depth[valid], np.ones(valid.sum())], 1)
    (s, t), *_ = np.linalg.lstsq(A, gt[valid], rcond=None)
    np.testing.assert_allclose(out, (s * pred_depth + t).astype(np.float32), rtol=1e-5)
    pred_disp = 3.0 / gt - 0.05
    out = M.align_affine(pred_disp, gt, valid, space="disparity")
    np.testing.assert_allclose(out[valid], gt[valid], rtol=1e-5)


def test_absrel_and_delta_constructed():
    gt = np.array([1.0, 2.0, 4.0, 5.0])
    a = np.array([1.1, 2.0, 2.0, 5.0])
    v = np.ones(4, bool)
    assert M.abs_rel(a, gt, v) == pytest.approx((0.1 + 0 + 0.5 + 0) / 4)
    assert M.delta_acc(a, gt, v) == pytest.approx(0.75)
    assert M.delta_acc(a, gt, v, 1.25 ** 2) == pytest.approx(0.75)
    assert M.delta_acc(a, gt, v, 2.01) == pytest.approx(1.0)


def test_evaluate_affine_depth_perfect_and_region():
    gt = np.linspace(1.0, 9.0, 100).reshape(10, 10)
    s = M.evaluate_affine_depth(2.0 / gt + 0.1, gt)
    assert s.abs_rel == pytest.approx(0.0, abs=1e-6) and s.delta1 == 1.0 and s.n_pixels == 100
    region = np.zeros((10, 10), bool)
    region[:3] = True
    assert M.evaluate_affine_depth(2.0 / gt, gt, eval_region=region).n_pixels == 30


def test_depth_accumulator_averages_per_image():
    acc = M.DepthAccumulator()
    acc.update(M.DepthScores(0.1, 1.0, 1.0, 10))
    acc.update(M.DepthScores(0.3, 0.5, 1.0, 1000))
    acc.update(M.DepthScores(float("nan"), float("nan"), float("nan"), 0))  # empty image ignored
    out = acc.compute()
    assert out.abs_rel == pytest.approx(0.2) and out.delta1 == pytest.approx(0.75) and out.n_pixels == 1010
