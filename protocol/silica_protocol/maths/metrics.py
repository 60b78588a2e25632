"""Evaluation metrics and the affine-invariant protocol (paper IV-D; Marigold / Lotus).

- Depth: least-squares scale/shift of the prediction to ground truth over valid pixels, either in
  depth space (Marigold) or in disparity space and then inverted (Lotus v2), clipped to the
  dataset's depth range; then AbsRel, delta1, delta2 per image, averaged over images.
- Segmentation: IoU with TorchMetrics' conventions. ``glass_iou`` is the IoU of the glass class
  alone; ``miou`` is the mean over the two classes {background, glass}. A class absent from both
  prediction and target in an image is skipped from that image's mean (TorchMetrics' ``JaccardIndex``
  with ``average="macro"`` reports 0 / NaN there; we follow ``MeanIoU``'s per-class skipping).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from silica_protocol.errors import InputError

Space = Literal["depth", "disparity"]

#: NYUv2 Eigen crop (rows 45:471, cols 41:601 of the 480x640 frame).
EIGEN_CROP = (slice(45, 471), slice(41, 601))


def eigen_crop_mask(shape: tuple[int, ...]) -> np.ndarray:
    """Boolean ``[480, 640]``: True inside the Eigen crop (NYUv2's evaluation region, as Marigold and Lotus
    score NYUv2). Raises :class:`InputError` for other sizes: the crop is defined on the 480x640 frame."""
    if tuple(shape[:2]) != (480, 640):
        raise InputError(f"the Eigen crop is defined for 480x640 NYUv2 frames, got {tuple(shape[:2])}")
    m = np.zeros((480, 640), dtype=bool)
    m[EIGEN_CROP] = True
    return m


def lstsq_scale_shift(pred: np.ndarray, target: np.ndarray, valid: np.ndarray) -> tuple[float, float]:
    """``argmin_{s,t} || s * pred + t - target ||^2`` over ``valid``. Raises on < 2 points."""
    x = np.asarray(pred, dtype=np.float64)[valid]
    y = np.asarray(target, dtype=np.float64)[valid]
    if x.size < 2:
        raise InputError("need at least two valid pixels to align")
    a = np.stack([x, np.ones_like(x)], axis=1)
    (s, t), *_ = np.linalg.lstsq(a, y, rcond=None)
    return float(s), float(t)


def align_affine(
    pred: np.ndarray,
    gt_depth: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    space: Space = "disparity",
    min_depth: float | None = None,
    max_depth: float | None = None,
) -> np.ndarray:
    """Affine-align an affine-invariant prediction to metric ground truth depth.

    Args:
        pred: ``[H, W]`` prediction; disparity-like if ``space="disparity"``, depth-like otherwise.
        gt_depth: ``[H, W]`` ground-truth depth in metres.
        valid: pixels to fit over (default: finite, positive ground truth).
        space: ``"disparity"`` fits ``pred`` to ``1/gt`` and inverts; ``"depth"`` fits to ``gt``.
        min_depth, max_depth: clip the aligned depth (the dataset's range).

    Returns:
        ``[H, W]`` float32 aligned metric depth.
    """
    gt = np.asarray(gt_depth, dtype=np.float64)
    p = np.asarray(pred, dtype=np.float64)
    if p.shape != gt.shape:
        raise InputError(f"pred {p.shape} and gt {gt.shape} differ in shape", code="shape_mismatch")
    if valid is None:
        valid = np.isfinite(gt) & (gt > 0)
    valid = valid & np.isfinite(p)
    if space == "disparity":
        target = np.zeros_like(gt)
        target[valid] = 1.0 / gt[valid]
        s, t = lstsq_scale_shift(p, target, valid)
        disp = s * p + t
        lo = 1.0 / max_depth if max_depth else 1e-8
        disp = np.maximum(disp, lo)
        out = 1.0 / disp
    elif space == "depth":
        s, t = lstsq_scale_shift(p, gt, valid)
        out = s * p + t
    else:
        raise InputError(f"space must be 'depth' or 'disparity', got {space!r}")
    if min_depth is not None or max_depth is not None:
        out = np.clip(out, min_depth if min_depth is not None else -np.inf,
                      max_depth if max_depth is not None else np.inf)
    return out.astype(np.float32)


def abs_rel(aligned: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float:
    """``mean |a - d| / d`` over valid pixels."""
    a, d = np.asarray(aligned, np.float64)[valid], np.asarray(gt, np.float64)[valid]
    return float(np.mean(np.abs(a - d) / d)) if d.size else float("nan")


def delta_acc(aligned: np.ndarray, gt: np.ndarray, valid: np.ndarray, threshold: float = 1.25) -> float:
    """Share of valid pixels with ``max(a/d, d/a) < threshold``."""
    a, d = np.asarray(aligned, np.float64)[valid], np.asarray(gt, np.float64)[valid]
    if not d.size:
        return float("nan")
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.maximum(a / d, d / a)
    return float(np.mean(np.nan_to_num(ratio, nan=np.inf) < threshold))


@dataclass
class DepthScores:
    abs_rel: float
    delta1: float
    delta2: float
    n_pixels: int

    def to_dict(self) -> dict:
        return {"abs_rel": self.abs_rel, "delta1": self.delta1, "delta2": self.delta2, "n_pixels": self.n_pixels}


def depth_scores(aligned: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> DepthScores:
    valid = valid & np.isfinite(aligned) & np.isfinite(gt) & (gt > 0)
    return DepthScores(abs_rel(aligned, gt, valid), delta_acc(aligned, gt, valid, 1.25),
                       delta_acc(aligned, gt, valid, 1.25 ** 2), int(valid.sum()))


def evaluate_affine_depth(
    pred: np.ndarray,
    gt_depth: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    space: Space = "disparity",
    min_depth: float = 1e-3,
    max_depth: float = 10.0,
    eval_region: np.ndarray | None = None,
) -> DepthScores:
    """Align over ``valid`` then score over ``valid & eval_region`` (all valid by default)."""
    gt = np.asarray(gt_depth, dtype=np.float64)
    if valid is None:
        valid = np.isfinite(gt) & (gt > min_depth) & (gt < max_depth)
    aligned = align_affine(pred, gt, valid, space=space, min_depth=min_depth, max_depth=max_depth)
    region = valid if eval_region is None else (valid & eval_region)
    return depth_scores(aligned, gt, region)


def confusion_2class(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``[2, 2]`` counts, rows = target {bg, glass}, cols = prediction."""
    p = np.asarray(pred, dtype=bool).ravel()
    t = np.asarray(target, dtype=bool).ravel()
    if p.shape != t.shape:
        raise InputError("pred and target masks differ in shape", code="shape_mismatch")
    idx = t.astype(np.int64) * 2 + p.astype(np.int64)
    return np.bincount(idx, minlength=4).reshape(2, 2)


def iou_from_confusion(cm: np.ndarray) -> np.ndarray:
    """Per-class IoU ``[2]``; NaN for a class absent from both prediction and target."""
    tp = np.diag(cm).astype(np.float64)
    union = cm.sum(0) + cm.sum(1) - np.diag(cm)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, tp / union, np.nan)


def glass_iou(pred: np.ndarray, target: np.ndarray) -> float:
    """IoU of the glass class alone; 1.0 when both masks are empty."""
    iou = iou_from_confusion(confusion_2class(pred, target))[1]
    return 1.0 if np.isnan(iou) else float(iou)


def mean_iou(pred: np.ndarray, target: np.ndarray) -> float:
    """Mean IoU over {background, glass}, skipping a class absent from both."""
    return float(np.nanmean(iou_from_confusion(confusion_2class(pred, target))))


@dataclass
class SegScores:
    glass_iou: float  # per image, then averaged (a glass-free image predicted glass-free counts 1.0)
    miou: float
    n_images: int
    glass_iou_glass_images: float = float("nan")  # the same average over the images that contain glass
    n_glass_images: int = 0
    negatives_clean: float = float("nan")  # share of glass-free images predicted glass-free
    pooled_glass_iou: float = float("nan")  # one confusion matrix over every pixel of the dataset

    def to_dict(self) -> dict:
        return {"glass_iou": self.glass_iou, "miou": self.miou, "n_images": self.n_images,
                "glass_iou_glass_images": self.glass_iou_glass_images, "n_glass_images": self.n_glass_images,
                "negatives_clean": self.negatives_clean, "pooled_glass_iou": self.pooled_glass_iou}


class SegmentationAccumulator:
    """Averages per-image glass IoU and mIoU over a dataset (per image, then over images), and keeps
    what a dataset with glass-free images needs besides: the average over glass images only, the share
    of clean negatives and the pooled (all-pixel) glass IoU."""

    def __init__(self):
        self.glass: list[float] = []
        self.miou: list[float] = []
        self.has_glass: list[bool] = []
        self.cm = np.zeros((2, 2), np.int64)

    def update(self, pred: np.ndarray, target: np.ndarray) -> None:
        cm = confusion_2class(pred, target)
        iou = iou_from_confusion(cm)
        self.glass.append(1.0 if np.isnan(iou[1]) else float(iou[1]))
        self.miou.append(float(np.nanmean(iou)))
        self.has_glass.append(bool(np.asarray(target).any()))
        self.cm += cm

    def compute(self) -> SegScores:
        n = len(self.glass)
        if not n:
            return SegScores(float("nan"), float("nan"), 0)
        g, has = np.asarray(self.glass), np.asarray(self.has_glass)
        return SegScores(float(g.mean()), float(np.mean(self.miou)), n,
                         glass_iou_glass_images=float(g[has].mean()) if has.any() else float("nan"),
                         n_glass_images=int(has.sum()),
                         negatives_clean=float((g[~has] == 1.0).mean()) if (~has).any() else float("nan"),
                         pooled_glass_iou=float(iou_from_confusion(self.cm)[1]))


class DepthAccumulator:
    """Averages per-image depth scores over images."""

    def __init__(self):
        self.rows: list[DepthScores] = []

    def update(self, scores: DepthScores) -> None:
        if scores.n_pixels > 0:
            self.rows.append(scores)

    def compute(self) -> DepthScores:
        if not self.rows:
            return DepthScores(float("nan"), float("nan"), float("nan"), 0)
        return DepthScores(
            float(np.mean([r.abs_rel for r in self.rows])),
            float(np.mean([r.delta1 for r in self.rows])),
            float(np.mean([r.delta2 for r in self.rows])),
            int(sum(r.n_pixels for r in self.rows)),
        )
