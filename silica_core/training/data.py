"""Training pairs: which records a run uses, loaded and resized to the training size, with their
targets (the glass mask in [-1, 1]; disparity ``1 / depth`` normalised to [-1, 1] between its 2 % and
98 % quantiles)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from PIL import Image

from silica_core.datasets import load_item, open_records
from silica_core.training.config import TrainConfig
from silica_protocol.errors import InputError


def normalize_disparity(depth: np.ndarray) -> np.ndarray:
    """Depth ``[H, W]`` (m, NaN/<=0 invalid) -> disparity normalised to [-1, 1] between its 2 % and
    98 % quantiles (Lotus-D v2 / DESIGN.md); invalid pixels get -1 (far)."""
    d = np.asarray(depth, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    out = np.full(d.shape, -1.0, np.float32)
    if ok.sum() < 2:
        return out
    disp = 1.0 / d[ok]
    lo, hi = np.quantile(disp, [0.02, 0.98])
    span = max(hi - lo, 1e-8)
    out[ok] = np.clip((disp - lo) / span * 2.0 - 1.0, -1.0, 1.0)
    return out


def _resize(arr: np.ndarray, h: int, w: int, *, nearest: bool = False) -> np.ndarray:
    if arr.shape[:2] == (h, w):
        return arr
    if arr.dtype == np.uint8:
        return np.asarray(Image.fromarray(arr).resize((w, h), Image.BILINEAR))
    mode = Image.NEAREST if nearest else Image.BILINEAR
    return np.asarray(Image.fromarray(arr.astype(np.float32)).resize((w, h), mode))


def load_pairs(records, task: str, h: int, w: int, limit: int = 0):
    """Records -> ``(images [N, 3, h, w] uint8, targets [N, h, w] float16 in [-1, 1])``.

    ``task`` = "segmentation" (mask) or "depth" (normalised disparity of the depth label).
    """
    recs = list(records)[: limit or None]
    imgs = np.empty((len(recs), 3, h, w), np.uint8)
    tgts = np.empty((len(recs), h, w), np.float16)
    for i, r in enumerate(recs):
        it = load_item(r)
        imgs[i] = _resize(it.rgb, h, w).transpose(2, 0, 1)
        if task == "segmentation":
            if it.mask is None:
                raise InputError(f"{r.name}: segmentation pair without a mask")
            m = _resize(it.mask.astype(np.float32), h, w, nearest=True) > 0.5
            tgts[i] = np.where(m, 1.0, -1.0)
        else:
            if it.depth is None:
                raise InputError(f"{r.name}: depth pair without a depth label")
            # normalise at native size, then resize (quantiles do not depend on the resize)
            tgts[i] = _resize(normalize_disparity(it.depth), h, w)
    return torch.from_numpy(imgs), torch.from_numpy(tgts)


def to_unit(images_u8: torch.Tensor) -> torch.Tensor:
    """uint8 ``[N, 3, H, W]`` -> float in [-1, 1]."""
    return images_u8.float().div(127.5).sub(1.0)


# ----------------------------------------------------------------------------------------------
# the run's pairs


def wants(cfg: TrainConfig) -> tuple[bool, bool]:
    """Whether the run trains segmentation, depth (``cfg.tasks``)."""
    return cfg.tasks in ("joint", "segmentation"), cfg.tasks in ("joint", "depth")


@dataclass
class TrainData:
    """The run's pairs at the training size (``None`` where a task has no records)."""

    seg_img: Optional[torch.Tensor] = None  # [N, 3, H, W] uint8
    seg_tgt: Optional[torch.Tensor] = None  # [N, H, W] float16 in [-1, 1]
    dep_img: Optional[torch.Tensor] = None
    dep_tgt: Optional[torch.Tensor] = None


def _records(cfg: TrainConfig) -> tuple[list, list]:
    """The segmentation and depth records of the run's datasets (the glass scenes with a depth label
    join the depth records with ``depth_with_glass``); refuses a wanted task without any."""
    want_seg, want_depth = wants(cfg)
    seg_recs = [r for d in cfg.seg_data for r in open_records(d)]
    depth_recs = [r for d in cfg.depth_data for r in open_records(d)]
    if cfg.depth_with_glass:
        depth_recs = depth_recs + [r for r in seg_recs if r.depth is not None]
    if want_seg and not seg_recs:
        raise InputError("no segmentation pairs: give seg_data")
    if want_depth and not depth_recs:
        raise InputError("no depth pairs: give depth_data")
    return seg_recs, depth_recs


def load_data(cfg: TrainConfig) -> TrainData:
    """Every pair the run trains on, resized to ``cfg.height x cfg.width``."""
    seg_recs, depth_recs = _records(cfg)
    H, W = cfg.height, cfg.width
    data = TrainData()
    if seg_recs:
        data.seg_img, data.seg_tgt = load_pairs(seg_recs, "segmentation", H, W, cfg.max_seg_samples)
    if depth_recs:
        lim = cfg.max_depth_samples
        if cfg.depth_with_glass and lim:
            # same size as the glass-free set, half of it glass scenes
            base = [r for d in cfg.depth_data for r in open_records(d)][: lim // 2]
            glassy = [r for r in seg_recs if r.depth is not None][: lim - len(base)]
            depth_recs, lim = base + glassy, 0
        data.dep_img, data.dep_tgt = load_pairs(depth_recs, "depth", H, W, lim)
    return data
