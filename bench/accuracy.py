"""How far an accelerated or reduced-precision step may move from the fp32 eager step
(:data:`TOLERANCE`), and the comparison of two step outputs against it (:func:`output_error`). Used by
``bench/gpu.py`` (``import accuracy``: this folder is on ``sys.path`` when a script in it runs)."""

from __future__ import annotations

import numpy as np
import torch

#: How far a reduced-precision (or compiled, or graph-replayed) step may move from the fp32 eager step.
#: ``mask_iou_min``: IoU of the thresholded glass masks (mean over images; two empty masks count 1.0);
#: ``disparity_rel_l2_max``: ||d - d_ref||_2 / ||d_ref||_2 per image, mean over images;
#: ``glass_prob_max_abs``: largest absolute change of the glass probability (reported, not gated:
#: one pixel may move a lot while the mask barely changes).
TOLERANCE = {"mask_iou_min": 0.95, "disparity_rel_l2_max": 0.02}


def output_error(ref: np.ndarray | torch.Tensor, test: np.ndarray | torch.Tensor, *, threshold: float = 0.5) -> dict:
    """Compare two step outputs ``[2N, H, W]`` (N glass maps, then N disparity maps).

    Returns mean ``mask_iou`` (masks ``> threshold``; two empty masks = 1.0), ``glass_prob_max_abs``,
    mean ``disparity_rel_l2`` (``||d - d_ref|| / ||d_ref||`` per image), ``disparity_max_abs``, the
    share of reference glass pixels within 0.01 of the threshold (how brittle the IoU is), and
    ``nonfinite`` (NaN / inf values in ``test``, e.g. fp16 overflow) and ``within_tolerance`` against
    :data:`TOLERANCE` (false when anything is non-finite).
    """
    ref = np.asarray(ref.float().cpu() if isinstance(ref, torch.Tensor) else ref, dtype=np.float64)
    test = np.asarray(test.float().cpu() if isinstance(test, torch.Tensor) else test, dtype=np.float64)
    if ref.shape != test.shape or ref.ndim != 3 or ref.shape[0] % 2:
        raise ValueError(f"expected two [2N, H, W] arrays of one shape, got {ref.shape} and {test.shape}")
    n = ref.shape[0] // 2
    ious, rels = [], []
    for i in range(n):
        a, b = ref[i] > threshold, test[i] > threshold
        union = np.logical_or(a, b).sum()
        ious.append(1.0 if union == 0 else float(np.logical_and(a, b).sum() / union))
        d_ref, d = ref[n + i], test[n + i]
        denom = float(np.linalg.norm(d_ref))
        rels.append(float(np.linalg.norm(d - d_ref)) / max(denom, 1e-12))
    err = {
        "mask_iou": float(np.mean(ious)),
        "glass_prob_max_abs": float(np.abs(test[:n] - ref[:n]).max()),
        "disparity_rel_l2": float(np.mean(rels)),
        "disparity_max_abs": float(np.abs(test[n:] - ref[n:]).max()),
        "near_threshold_share": float((np.abs(ref[:n] - threshold) < 0.01).mean()),
        "nonfinite": int((~np.isfinite(test)).sum()),
    }
    err["within_tolerance"] = bool(err["nonfinite"] == 0 and err["mask_iou"] >= TOLERANCE["mask_iou_min"]
                                   and err["disparity_rel_l2"] <= TOLERANCE["disparity_rel_l2_max"])
    return err
