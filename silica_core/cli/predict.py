"""``silica predict``: glass mask, disparity, aligned / fused depth and a point cloud for image files."""

from __future__ import annotations

import json
import time
from pathlib import Path

from silica_core.cli.model_args import add_model_arguments, load_pipeline


def configure(p):
    p.add_argument("images", nargs="+", help="image files (JPEG, PNG, WebP, PPM, ...)")
    p.add_argument("--depth", action="append", default=None,
                   help="raw sensor depth for each image, in order (16-bit PNG or float .npy metres)")
    p.add_argument("--depth-scale", type=float, default=1000.0, help="16-bit PNG units per metre (default 1000 = mm)")
    p.add_argument("--intrinsics", help="fx,fy,cx,cy in pixels of the image (enables the PLY point cloud)")
    p.add_argument("--out", required=True, help="output directory")
    add_model_arguments(p)
    p.add_argument("--fusion", choices=["replace", "fill"], default="replace",
                   help="inside glass: replace the sensor's readings with model depth (the paper's), or fill its holes only")
    p.add_argument("--no-mask-filter", action="store_true",
                   help="align over all valid sensor pixels, glass included (the paper's ablation)")


def run(args) -> int:
    import numpy as np

    from silica_core.evaluation.visualize import colorize_depth, colorize_disparity, overlay_mask
    from silica_protocol.errors import InputError
    from silica_protocol.maths.frame import check_sensor_depth, process_frame
    from silica_protocol.maths.geometry import Intrinsics, points_colors, write_ply
    from silica_protocol.wire.codecs import encode_depth_png16, encode_mask_png1, encode_png_rgb, encode_prob_png8
    from silica_protocol.wire.io import read_depth, read_image

    depths = args.depth or []
    if depths and len(depths) != len(args.images):
        raise InputError(f"{len(depths)} --depth files for {len(args.images)} images: give one per image")
    intr = Intrinsics.parse(args.intrinsics) if args.intrinsics else None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    pipe = load_pipeline(args)
    load_s = time.perf_counter() - t0
    for i, path in enumerate(args.images):
        stem = Path(path).stem
        rgb = read_image(path)
        t1 = time.perf_counter()
        pred = pipe(rgb)[0]
        t2 = time.perf_counter()
        sensor = check_sensor_depth(read_depth(depths[i], args.depth_scale), rgb.shape[:2]) if depths else None
        res = process_frame(pred.depth_map, pred.mask, sensor, intr, use_mask_filter=not args.no_mask_filter,
                            space=pred.depth_kind, fusion=args.fusion)
        t3 = time.perf_counter()
        near = pred.depth_map if pred.depth_kind == "disparity" else 1.0 - pred.depth_map  # colour: near is warm
        files = {pred.depth_kind: f"{stem}_{pred.depth_kind}.png"}
        (out / files[pred.depth_kind]).write_bytes(encode_png_rgb(colorize_disparity(near)))
        if pred.mask is not None:  # depth-only checkpoints have no glass head
            files.update(mask=f"{stem}_mask.png", glass_prob=f"{stem}_glass_prob.png", overlay=f"{stem}_overlay.png")
            (out / files["mask"]).write_bytes(encode_mask_png1(pred.mask))
            (out / files["glass_prob"]).write_bytes(encode_prob_png8(pred.glass_prob))
            (out / files["overlay"]).write_bytes(encode_png_rgb(overlay_mask(rgb, pred.mask)))
        if res.fused_depth is not None:
            files.update(aligned_depth=f"{stem}_aligned_depth_mm.png", fused_depth=f"{stem}_fused_depth_mm.png",
                         fused_depth_color=f"{stem}_fused_depth.png")
            (out / files["aligned_depth"]).write_bytes(encode_depth_png16(res.aligned_depth, 1000.0))
            (out / files["fused_depth"]).write_bytes(encode_depth_png16(res.fused_depth, 1000.0))
            (out / files["fused_depth_color"]).write_bytes(encode_png_rgb(colorize_depth(res.fused_depth)))
        if res.points is not None:
            files["points"] = f"{stem}.ply"
            write_ply(out / files["points"], res.points, points_colors(rgb, res.fused_depth))
        summary = {
            "image": str(path), "size": {"height": rgb.shape[0], "width": rgb.shape[1]},
            "model": pipe.info(), "glass_fraction": float(np.mean(pred.mask)) if pred.mask is not None else None,
            "depth_kind": pred.depth_kind,
            "alignment": res.alignment.to_dict() if res.alignment else None,
            "fusion": res.fusion,
            "points": int(len(res.points)) if res.points is not None else None,
            "timings_ms": {"load": load_s * 1e3 if i == 0 else 0.0, "model": (t2 - t1) * 1e3, "geometry": (t3 - t2) * 1e3},
            "files": files,
        }
        (out / f"{stem}.json").write_text(json.dumps(summary, indent=2) + "\n")
        al = summary["alignment"]
        extra = f", alignment {'ok' if al and al['ok'] else (al or {}).get('reason', 'none')}" if al else ""
        glass = f"glass {summary['glass_fraction']:.1%}" if pred.mask is not None else "no glass head"
        print(f"{path}: {glass}, {summary['timings_ms']['model']:.0f} ms{extra} -> {out}")
    return 0
