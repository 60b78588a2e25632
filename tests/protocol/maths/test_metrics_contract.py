"""The evaluation metrics (protocol/silica_protocol/maths/metrics.py) on hand-made cases whose answers are worked out
here: thresholds on both sides, the defaults, empty and degenerate inputs (NaN, no warnings), clipping,
and what the accumulators report when they saw nothing."""

from __future__ import annotations

import math
import re
import warnings

import numpy as np
import pytest

from silica_protocol.errors import InputError
from silica_protocol.maths.metrics import (
    EIGEN_CROP,
    DepthAccumulator,
    DepthScores,
    SegmentationAccumulator,
    SegScores,
    abs_rel,
    align_affine,
    confusion_2class,
    delta_acc,
    depth_scores,
    eigen_crop_mask,
    evaluate_affine_depth,
    iou_from_confusion,
    lstsq_scale_shift,
)


@pytest.fixture(autouse=True)
def no_warnings():
    """Degenerate inputs (empty classes, zero depths) answer NaN or 0 quietly: any warning fails the test."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


def test_eigen_crop():
    m = eigen_crop_mask((480, 640, 3))  # an RGB shape is fine: the crop is on the first two axes
    assert m.shape == (480, 640) and m.dtype == bool and EIGEN_CROP == (slice(45, 471), slice(41, 601))
    assert m.sum() == 426 * 560 and m[45, 41] and m[470, 600] and not m[44, 41] and not m[45, 40]
    assert not m[471, 600] and not m[470, 601]
    for bad in ((481, 640), (480, 641), (640, 480), (481, 640, 3)):
        with pytest.raises(InputError, match=r"^the Eigen crop is defined for 480x640 NYUv2 frames, got "
                                             + re.escape(str(bad[:2])) + "$"):  # the frame's size only
            eigen_crop_mask(bad)


def test_least_squares_needs_two_points_and_two_are_enough():
    pred = np.array([[1.0, 2.0, 5.0]])
    target = 3.0 * pred - 1.0
    assert lstsq_scale_shift(pred, target, np.array([[True, True, False]])) == pytest.approx((3.0, -1.0))
    with pytest.raises(InputError, match=r"^need at least two valid pixels to align$"):
        lstsq_scale_shift(pred, target, np.array([[True, False, False]]))


def test_align_affine_defaults_and_validity():
    gt = np.array([[2.0, 4.0, 0.5, 0.8, 0.0, np.nan, -1.0, 1.6]], np.float32)
    pred = 1.0 / np.where(gt > 0, gt, 1.0) * 0.5 + 0.1  # an affine map of the true disparity where gt > 0
    pred[0, 4:7] = [7.0, 7.0, 7.0]  # garbage where gt is no depth: must not enter the fit
    out = align_affine(pred, gt)
    assert out.dtype == np.float32
    good = np.isfinite(gt) & (gt > 0)
    np.testing.assert_allclose(out[good], gt[good], rtol=1e-5)  # depths below 1 m are valid too
    np.testing.assert_array_equal(out, align_affine(pred, gt, space="disparity"))  # the default space
    near = np.array([[0.5, 0.8, 0.6, 0.0]], np.float32)  # every valid depth under a metre
    np.testing.assert_allclose(align_affine(2.0 / np.where(near > 0, near, 1.0) + 1.0, near)[0, :3], near[0, :3],
                               rtol=1e-5)
    d = align_affine(2.0 * gt + 1.0, gt, good, space="depth")
    np.testing.assert_allclose(d[good], gt[good], rtol=1e-5)
    with pytest.raises(InputError, match=r"^space must be 'depth' or 'disparity', got 'metres'$"):
        align_affine(pred, gt, space="metres")
    with pytest.raises(InputError) as ei:
        align_affine(pred[:, :4], gt)
    assert (ei.value.code, str(ei.value)) == ("shape_mismatch", "pred (1, 4) and gt (1, 8) differ in shape")


def test_align_affine_clips_to_the_range_given():
    gt = np.array([[1.0, 2.0, 4.0, 8.0]])
    pred = 1.0 / gt
    valid = np.ones_like(gt, bool)
    assert align_affine(pred, gt, valid, max_depth=3.0).max() == pytest.approx(3.0)  # only an upper bound
    assert align_affine(pred, gt, valid, max_depth=3.0).min() == pytest.approx(1.0)
    assert align_affine(pred, gt, valid, min_depth=1.5).min() == pytest.approx(1.5)  # only a lower bound
    assert align_affine(pred, gt, valid, min_depth=1.5).max() == pytest.approx(8.0)
    both = align_affine(pred, gt, valid, min_depth=1.5, max_depth=3.0)
    np.testing.assert_allclose(both, [[1.5, 2.0, 3.0, 3.0]], rtol=1e-6)
    np.testing.assert_allclose(align_affine(2 * gt, gt, valid, space="depth", max_depth=3.0), [[1, 2, 3, 3]], rtol=1e-6)
    np.testing.assert_allclose(align_affine(2 * gt, gt, valid, space="depth", min_depth=3.0), [[3, 3, 4, 8]], rtol=1e-6)


def test_abs_rel_and_empty_selections():
    a, d = np.array([1.1, 2.0, 2.5]), np.array([1.0, 2.0, 2.0])
    assert abs_rel(a, d, np.ones(3, bool)) == pytest.approx((0.1 + 0 + 0.25) / 3)
    assert math.isnan(abs_rel(a, d, np.zeros(3, bool))) and math.isnan(delta_acc(a, d, np.zeros(3, bool)))
    mm_pred, mm_gt = np.array([900, 2200], np.uint16), np.array([1000, 2000], np.uint16)  # integers: no wrap-around
    assert abs_rel(mm_pred, mm_gt, np.ones(2, bool)) == pytest.approx(0.1)


def test_delta_thresholds_on_both_sides():
    gt = np.ones(7)
    pred = np.array([1.2, 1 / 1.2, 1.3, 1 / 1.3, 1.6, 2.0, 0.0])  # ratios 1.2, 1.2, 1.3, 1.3, 1.6, 2, inf
    v = np.ones(7, bool)
    assert delta_acc(pred, gt, v) == pytest.approx(2 / 7)  # < 1.25
    assert delta_acc(pred, gt, v, 1.25 ** 2) == pytest.approx(4 / 7)  # < 1.5625
    assert delta_acc(pred, gt, v, 2.1) == pytest.approx(6 / 7)  # a zero prediction is never within
    assert delta_acc(np.zeros(2), np.zeros(2), np.ones(2, bool)) == 0.0  # 0 / 0: not within either, quietly
    s = depth_scores(pred, gt, v)
    assert (s.delta1, s.delta2, s.n_pixels) == (pytest.approx(2 / 7), pytest.approx(4 / 7), 7)
    assert s.abs_rel == pytest.approx(np.mean(np.abs(pred - 1)))


def test_depth_scores_leave_out_what_cannot_be_scored():
    gt = np.array([2.0, 0.0, np.nan, 2.0, 2.0])
    pred = np.array([2.2, 1.0, 1.0, np.nan, 2.0])
    s = depth_scores(pred, gt, np.ones(5, bool))
    assert s.n_pixels == 2 and s.abs_rel == pytest.approx(0.05) and s.delta1 == 1.0
    assert s.to_dict() == {"abs_rel": s.abs_rel, "delta1": 1.0, "delta2": 1.0, "n_pixels": 2}


def test_evaluate_affine_depth_range_and_region():
    gt = np.array([[1e-3, 0.5, 1.0, 2.0, 9.0, 10.0, 10.5]])
    pred = 1.0 / gt
    pred[0, [0, 5, 6]] = 50.0  # wrong outside the default range (1 mm, 10 m): not in the fit, not scored
    s = evaluate_affine_depth(pred, gt)
    assert s.n_pixels == 4 and s.abs_rel == pytest.approx(0.0, abs=1e-6)
    region = np.array([[True, True, False, True, True, True, True]])
    assert evaluate_affine_depth(pred, gt, eval_region=region).n_pixels == 3
    # the range clips the aligned depth too: a prediction far beyond the range scores as the range's end
    far = 1.0 / gt
    far[0, 4] = -0.5  # beyond infinity once aligned
    valid = np.array([[False, True, True, True, True, False, False]])
    s = evaluate_affine_depth(far, gt, valid=valid, min_depth=0.6, max_depth=20.0)
    (a, b), *_ = np.linalg.lstsq(np.stack([far[valid], np.ones(4)], 1), 1.0 / gt[valid], rcond=None)
    aligned = np.clip(1.0 / np.maximum(a * far[valid] + b, 1 / 20.0), 0.6, 20.0)
    assert aligned.max() == 20.0 and aligned.min() == 0.6  # both ends reached
    assert s.abs_rel == pytest.approx(np.mean(np.abs(aligned - gt[valid]) / gt[valid]), rel=1e-5)
    depth_space = evaluate_affine_depth(2.0 * gt + 1.0, gt, space="depth")
    assert depth_space.abs_rel == pytest.approx(0.0, abs=1e-6) and depth_space.n_pixels == 4


def test_confusion_and_iou_accept_any_mask_type():
    pred = np.array([[0, 255, 255, 0]], np.uint8)  # a PNG-style mask: non-zero is glass
    target = np.array([[0.0, 1.0, 0.0, 2.0]])
    cm = confusion_2class(pred, target)
    assert cm.tolist() == [[1, 1], [1, 1]] and cm.dtype == np.int64
    np.testing.assert_allclose(iou_from_confusion(cm), [1 / 3, 1 / 3])
    with pytest.raises(InputError) as ei:
        confusion_2class(pred, target[:, :3])
    assert (ei.value.code, str(ei.value)) == ("shape_mismatch", "pred and target masks differ in shape")
    none = iou_from_confusion(np.array([[5, 0], [0, 0]]))  # no glass anywhere: NaN for it, quietly
    assert none[0] == 1.0 and math.isnan(none[1])


def test_accumulators_report_nan_and_zero_when_empty():
    d = DepthAccumulator().compute()
    assert all(math.isnan(v) for v in (d.abs_rel, d.delta1, d.delta2)) and d.n_pixels == 0
    s = SegmentationAccumulator().compute()
    assert math.isnan(s.glass_iou) and math.isnan(s.miou) and s.n_images == 0
    assert math.isnan(s.glass_iou_glass_images) and s.n_glass_images == 0 and math.isnan(s.negatives_clean)


def test_depth_accumulator_averages_per_image():
    acc = DepthAccumulator()
    acc.update(DepthScores(0.1, 0.5, 0.9, 10))
    acc.update(DepthScores(0.3, 1.0, 1.0, 1))  # one pixel still counts
    acc.update(DepthScores(float("nan"), float("nan"), float("nan"), 0))  # nothing scored: left out
    r = acc.compute()
    assert (r.abs_rel, r.delta1, r.delta2, r.n_pixels) == (pytest.approx(0.2), 0.75, pytest.approx(0.95), 11)


def test_segmentation_accumulator_without_negatives_or_without_glass():
    glass = np.array([[True, False]])
    acc = SegmentationAccumulator()
    acc.update(glass, glass)
    acc.update(np.array([[True, True]]), glass)  # IoU 0.5 on glass, 0 on background: mIoU 0.25
    r = acc.compute()
    assert (r.glass_iou, r.miou, r.n_images, r.n_glass_images) == (0.75, pytest.approx(0.625), 2, 2)
    assert r.glass_iou_glass_images == 0.75 and math.isnan(r.negatives_clean)  # no glass-free image seen
    assert r.pooled_glass_iou == pytest.approx(2 / 3)
    clean = SegmentationAccumulator()
    empty = np.zeros((1, 2), bool)
    clean.update(empty, empty)
    clean.update(empty, empty)
    clean.update(glass, empty)  # a false alarm on a glass-free image
    r = clean.compute()
    assert r.negatives_clean == pytest.approx(2 / 3) and math.isnan(r.glass_iou_glass_images) and r.n_glass_images == 0
    assert r.to_dict() == {"glass_iou": pytest.approx(2 / 3), "miou": r.miou, "n_images": 3,
                           "glass_iou_glass_images": r.to_dict()["glass_iou_glass_images"], "n_glass_images": 0,
                           "negatives_clean": pytest.approx(2 / 3), "pooled_glass_iou": 0.0}
    assert set(SegScores(0.0, 0.0, 0).to_dict()) == {"glass_iou", "miou", "n_images", "glass_iou_glass_images",
                                                      "n_glass_images", "negatives_clean", "pooled_glass_iou"}


def test_align_affine_fits_over_ground_truth_closer_than_a_metre():
    # every valid ground truth is used by default: depths between 0 and 1 m too (a table-top scene)
    from silica_protocol.maths.metrics import align_affine

    gt = np.array([[0.4, 0.5, 0.8, 2.0]])
    pred = 1.0 / gt * 0.5 + 0.1  # an exact affine disparity
    np.testing.assert_allclose(align_affine(pred, gt), gt, rtol=1e-5)
    pred32 = pred.astype(np.float32)  # a float32 prediction is fitted in float64, as its float64 copy is
    np.testing.assert_array_equal(align_affine(pred32, gt), align_affine(pred32.astype(np.float64), gt))


def test_negatives_clean_counts_the_glass_free_images_predicted_glass_free():
    from silica_protocol.maths.metrics import SegmentationAccumulator

    acc = SegmentationAccumulator()
    empty = np.zeros((4, 4), bool)
    spot = empty.copy()
    spot[0, 0] = True
    acc.update(empty, empty)  # a clean negative
    acc.update(spot, empty)  # a false alarm on a glass-free image
    acc.update(empty, empty)  # clean again
    acc.update(spot, spot)  # a glass image: not counted
    scores = acc.compute()
    assert scores.negatives_clean == pytest.approx(2 / 3) and scores.n_glass_images == 1
