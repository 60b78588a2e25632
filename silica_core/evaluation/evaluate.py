"""Dataset evaluation with the paper's protocol (tables I, II, III).

- Table I, segmentation: per-image glass-class IoU and mean IoU over {background, glass}
  (:mod:`silica_protocol.maths.metrics`), averaged over images with a ground-truth mask; also the same average
  over the images that contain glass (negatives predicted clean score 1.0 and flatter the first), the
  pooled all-pixel glass IoU and the share of glass-free images predicted clean.
- Table II, depth: the predicted affine-invariant disparity is least-squares aligned to the
  ground-truth depth in disparity space over valid pixels, inverted and clipped to the depth range,
  then AbsRel / delta1 / delta2 per image, averaged over images.
- Table III, glass-region metric depth: the prediction is aligned to the raw *sensor* depth
  (``fit_scale_shift``) with the predicted glass mask excluded from the fit ("mask filter") or not,
  fused (sensor outside the predicted mask, aligned model depth inside), and scored against the
  glass-aware ground truth inside the ground-truth glass region. The raw sensor depth there is
  scored too, as the baseline the robot would otherwise have, and so is the fusion with the
  ground-truth mask in place of the predicted one (``gt_mask_filter``, an oracle that separates the
  model's depth on glass from its segmentation). ``coverage`` is the share of
  ground-truth glass pixels with a finite value (holes are left out of AbsRel / delta, so read
  both).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from silica_core.datasets import load_item
from silica_core.evaluation.visualize import colorize_depth, colorize_disparity, grid, overlay_mask
from silica_protocol.maths.geometry import DEFAULT_MIN_POINTS, aligned_depth, fit_scale_shift, fuse_depth
from silica_protocol.maths.metrics import (
    DepthAccumulator,
    SegmentationAccumulator,
    depth_scores,
    eigen_crop_mask,
    evaluate_affine_depth,
)


@dataclass
class EvalOptions:
    min_depth: float = 1e-3
    max_depth: float = 30.0
    min_points: int = DEFAULT_MIN_POINTS
    grid_images: int = 6
    eigen_crop: bool = False  # NYUv2 protocol: score depth only inside the Eigen crop (480x640 frames)


def glass_region_scores(disparity: np.ndarray, pred_mask: np.ndarray, sensor: np.ndarray, gt_depth: np.ndarray,
                        gt_mask: np.ndarray, *, use_mask_filter: bool, min_points: int = DEFAULT_MIN_POINTS,
                        space: str = "disparity"):
    """Table III for one image: ``(scores, coverage, fused)``; scores inside ``gt_mask``.

    Args:
        disparity: ``[H, W]`` the model's affine-invariant map (disparity, or depth with ``space="depth"``).
        pred_mask: ``[H, W]`` bool predicted glass (excluded from the fit if ``use_mask_filter``;
            always where model depth replaces sensor depth in the fusion).
        sensor: ``[H, W]`` raw sensor depth (m, NaN invalid). gt_depth: glass-aware ground truth (m).
        gt_mask: ``[H, W]`` bool ground-truth glass (the scored region).
    """
    al = fit_scale_shift(disparity, sensor, pred_mask if use_mask_filter else None, min_points=min_points,
                         space=space)
    fused = fuse_depth(sensor, aligned_depth(disparity, al), pred_mask)
    region = gt_mask & np.isfinite(gt_depth) & (gt_depth > 0)
    cov = float(np.isfinite(fused[region]).mean()) if region.any() else float("nan")
    return depth_scores(fused, gt_depth, region), cov, fused


@dataclass
class EvalResult:
    """Scores of one dataset; ``to_dict`` is what ``silica eval`` writes as JSON."""

    n_images: int
    segmentation: dict
    depth: dict
    glass_depth: dict = field(default_factory=dict)
    per_image: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"n_images": self.n_images, "segmentation": self.segmentation, "depth": self.depth,
                "glass_depth": self.glass_depth, "per_image": self.per_image}

    def headline(self) -> dict:
        g = self.glass_depth
        return {
            "glass_iou": self.segmentation.get("glass_iou"), "miou": self.segmentation.get("miou"),
            "glass_iou_glass_images": self.segmentation.get("glass_iou_glass_images"),
            "abs_rel": self.depth.get("abs_rel"), "delta1": self.depth.get("delta1"),
            "glass_abs_rel_filter": g.get("mask_filter", {}).get("abs_rel"),
            "glass_abs_rel_no_filter": g.get("no_filter", {}).get("abs_rel"),
            "glass_abs_rel_gt_mask": g.get("gt_mask_filter", {}).get("abs_rel"),
        }

    def tables(self) -> str:
        def f(x, pct=False):
            if x is None or (isinstance(x, float) and not np.isfinite(x)):
                return "   -  "
            return f"{100 * x:6.2f}" if pct else f"{x:6.4f}"

        s, d, g = self.segmentation, self.depth, self.glass_depth
        lines = [f"Table I  segmentation ({s.get('n_images', 0)} images)",
                 f"  glass IoU {f(s.get('glass_iou'), True)} %   mIoU (bg, glass) {f(s.get('miou'), True)} %",
                 f"  glass IoU on the {s.get('n_glass_images', 0)} images with glass {f(s.get('glass_iou_glass_images'), True)} %"
                 f"   pooled over all pixels {f(s.get('pooled_glass_iou'), True)} %"
                 f"   negatives predicted clean {f(s.get('negatives_clean'), True)} %",
                 f"Table II affine-aligned depth ({d.get('n_images', 0)} images)",
                 f"  AbsRel {f(d.get('abs_rel'))}   delta1 {f(d.get('delta1'), True)} %   delta2 {f(d.get('delta2'), True)} %",
                 f"Table III glass-region metric depth, aligned to sensor ({g.get('n_images', 0)} images with glass)"]
        for key, label in (("sensor", "raw sensor      "), ("no_filter", "fused, no filter"),
                           ("mask_filter", "fused, mask filt"), ("gt_mask_filter", "GT mask (oracle)")):
            r = g.get(key, {})
            lines.append(f"  {label}  AbsRel {f(r.get('abs_rel'))}   delta1 {f(r.get('delta1'), True)} %   "
                         f"delta2 {f(r.get('delta2'), True)} %   coverage {f(r.get('coverage'), True)} %")
        return "\n".join(lines)


def _depth_dict(acc: DepthAccumulator, n: int, cov: Optional[list] = None) -> dict:
    r = acc.compute().to_dict()
    r["n_images"] = n
    if cov is not None:
        r["coverage"] = float(np.mean(cov)) if cov else float("nan")
    return r


def evaluate_records(pipe, records, *, options: EvalOptions | None = None, progress: bool = True,
                     grid_path: str | Path | None = None) -> EvalResult:
    """Predict every record with ``pipe`` and score it; optionally save a picture grid."""
    from tqdm import tqdm

    opt = options or EvalOptions()
    seg = SegmentationAccumulator()
    dep = DepthAccumulator()
    gl = {k: DepthAccumulator() for k in ("sensor", "no_filter", "mask_filter", "gt_mask_filter")}
    cov: dict[str, list] = {k: [] for k in gl}
    n_seg = n_dep = n_gl = 0
    per_image, rows = [], []
    for r in tqdm(records, desc="eval", disable=not progress):
        it = load_item(r)
        p = pipe(it.rgb)[0]
        row: dict = {"name": it.name}
        if it.mask is not None and p.mask is not None:  # depth-only checkpoints have no glass head
            seg.update(p.mask, it.mask)
            n_seg += 1
            row["glass_iou"] = seg.glass[-1]
        fused = None
        if it.depth is not None:
            gt = it.depth
            valid = np.isfinite(gt) & (gt > opt.min_depth) & (gt < opt.max_depth)
            if opt.eigen_crop:
                valid &= eigen_crop_mask(gt.shape)
            if valid.sum() >= 2:
                sc = evaluate_affine_depth(p.depth_map, gt, valid, space=p.depth_kind,
                                           min_depth=opt.min_depth, max_depth=opt.max_depth)
                dep.update(sc)
                n_dep += 1
                row["abs_rel"] = sc.abs_rel
            if it.sensor_depth is not None and it.mask is not None and it.mask.any():
                n_gl += 1
                region = it.mask & valid
                sens = np.where(np.isfinite(it.sensor_depth), it.sensor_depth, np.nan)
                gl["sensor"].update(depth_scores(sens, gt, region))
                cov["sensor"].append(float(np.isfinite(sens[region]).mean()) if region.any() else float("nan"))
                # the predicted mask without / with the filter (tables III), and the ground-truth mask in its
                # place (an oracle: what the model's depth alone would give with a perfect segmentation)
                rows_ = [("no_filter", p.mask, False), ("mask_filter", p.mask, True)] if p.mask is not None else []
                for key, mask, filt in rows_ + [("gt_mask_filter", it.mask, True)]:
                    s, c, fu = glass_region_scores(p.depth_map, mask, it.sensor_depth, np.where(valid, gt, np.nan),
                                                   it.mask, use_mask_filter=filt, min_points=opt.min_points,
                                                   space=p.depth_kind)
                    gl[key].update(s)
                    cov[key].append(c)
                    row[f"glass_abs_rel_{key}"] = s.abs_rel
                    if key == ("mask_filter" if p.mask is not None else "gt_mask_filter"):
                        fused = fu
        per_image.append(row)
        if grid_path is not None and len(rows) < opt.grid_images:
            rows.append(_grid_row(it, p, fused))
    result = EvalResult(
        n_images=len(records),
        segmentation={**seg.compute().to_dict(), "n_images": n_seg},
        depth=_depth_dict(dep, n_dep),
        glass_depth={k: _depth_dict(gl[k], n_gl, [c for c in cov[k] if np.isfinite(c)]) for k in gl} | {"n_images": n_gl},
        per_image=per_image,
    )
    if grid_path is not None and rows:
        from PIL import Image

        Image.fromarray(grid(rows, height=140)).save(grid_path)
    return result


def _grid_row(it, p, fused) -> list:
    """input | gt mask | predicted mask | gt depth | predicted disparity | fused depth (glass images with
    sensor depth only: table III; blank otherwise)."""
    blank = np.zeros_like(it.rgb)
    row = [it.rgb, it.mask if it.mask is not None else blank, overlay_mask(it.rgb, p.mask) if p.mask is not None
           else blank]
    row.append(colorize_depth(it.depth) if it.depth is not None else blank)
    row.append(colorize_disparity(p.depth_map if p.depth_kind == "disparity" else 1.0 - p.depth_map))
    row.append(colorize_depth(fused) if fused is not None else blank)
    return row


def write_result(result: EvalResult, path: str | Path, extra: dict | None = None) -> None:
    d = result.to_dict()
    if extra:
        d = {**extra, **d}
    Path(path).write_text(json.dumps(d, indent=2, default=float) + "\n")
