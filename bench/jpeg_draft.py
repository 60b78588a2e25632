"""What decoding a JPEG at a reduced scale (libjpeg's 1/2, 1/4, 1/8, done in the DCT) costs in accuracy and
saves in CPU, per draft margin: the shared frames (JPEG q90 where they are not JPEGs already) decoded in full
and at each margin, then ``prepare`` and the shipped model, compared against the full decode with
``bench/accuracy.output_error`` and its tolerance. ``SILICA_JPEG_DRAFT_MARGIN``'s default comes from it::

    python bench/jpeg_draft.py [--reps 30] [--model DIR] [--out bench/results/jpeg_draft.json]

Per frame and margin: the decoded size, the mean absolute change of the model's input (grey levels of 255),
the mask IoU and disparity relative L2 against the full decode, and the median thread CPU of decode +
``prepare``. ``docs/benchmarks.md`` shows :func:`table` of the recorded run (``tests/bench``).
"""

from __future__ import annotations

import argparse
import io
import json
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
#: the shared RGB frames this measures (paths under ../shared/data)
FRAMES = ("rgbd/tum_color.png", "glass_gt/cleargrasp_080_rgb.jpg", "glass_gt/cleargrasp_130_rgb.jpg",
          "glass_wild/translab_demo_2.png", "glass_wild/translab_demo_3.png",
          "wild/depthanything_demo10_indoor_glass.jpg", "nyu/nyu_bookstore_160x120_rgb.jpg")
MARGINS = (2.0, 1.25, 1.0)


def jpeg_bytes(path: Path) -> bytes:
    from PIL import Image

    data = path.read_bytes()
    if data[:2] == b"\xff\xd8":
        return data
    buf = io.BytesIO()
    Image.open(path).convert("RGB").save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def measure(pipe, data: bytes, reps: int) -> list[dict]:
    from accuracy import output_error

    from silica_protocol.wire.codecs import decode_image_at_least

    def run(margin):
        size = (lambda H, W: (H, W)) if margin is None else (lambda H, W: pipe.draft_size(H, W, margin))
        rgb, hw = decode_image_at_least(data, size, keep_pil=True)
        return pipe.prepare(rgb, original_size=hw), (rgb.height, rgb.width)

    def cpu_ms(margin) -> float:
        run(margin)
        ts = []
        for _ in range(reps):
            t = time.thread_time()
            run(margin)
            ts.append(time.thread_time() - t)
        return round(float(np.median(ts)) * 1e3, 3)

    ref, full = run(None)
    ref_maps = pipe.forward([ref])[0]
    rows = [{"margin": "full", "decoded": list(full), "input_change": 0.0, "mask_iou": 1.0, "disparity_rel_l2": 0.0,
             "within_tolerance": True, "cpu_ms": cpu_ms(None)}]
    for margin in MARGINS:
        p, hw = run(margin)
        maps = pipe.forward([p])[0]
        err = output_error(np.stack([ref_maps.glass, ref_maps.depth]), np.stack([maps.glass, maps.depth]))
        rows.append({"margin": margin, "decoded": list(hw),
                     "input_change": round(float((p.tensor - ref.tensor).abs().mean()) * 127.5, 3),
                     "mask_iou": round(err["mask_iou"], 4), "disparity_rel_l2": round(err["disparity_rel_l2"], 4),
                     "within_tolerance": bool(err["within_tolerance"]), "cpu_ms": cpu_ms(margin)})
    return rows


def table(report: dict) -> str:
    """The Markdown table of a report (``docs/benchmarks.md`` shows exactly this)."""
    out = ["| frame | size | margin | decoded at | input change (grey levels) | mask IoU | disparity rel L2 | "
           "decode + prepare CPU ms |", "|---|---|---|---|---|---|---|---|"]
    for f in report["frames"]:
        for r in f["rows"]:
            ok = "" if r["within_tolerance"] else " (outside)"
            out.append(f"| {f['frame']} | {f['size'][1]}x{f['size'][0]} | {r['margin']} | {r['decoded'][1]}x{r['decoded'][0]} "
                       f"| {r['input_change']} | {r['mask_iou']}{ok} | {r['disparity_rel_l2']} | {r['cpu_ms']} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "jpeg_draft.json"))
    ap.add_argument("--model", default=None, help="a checkpoint (hub id or path) instead of the embedded default")
    a = ap.parse_args()
    import torch
    from accuracy import TOLERANCE

    from silica_core.model.pipeline import DRAFT_MARGIN, SilicaPipeline

    torch.set_num_threads(1)
    pipe = SilicaPipeline.from_pretrained(a.model, device="cpu")
    frames = []
    for name in FRAMES:
        data = jpeg_bytes(DATA / name)
        rows = measure(pipe, data, a.reps)
        frames.append({"frame": name, "size": rows[0]["decoded"], "jpeg_bytes": len(data), "rows": rows})
        print(name, [(r["margin"], r["decoded"], r["mask_iou"], r["cpu_ms"]) for r in rows], flush=True)
    report = {"model": a.model or "shipped default (embedded toy)", "processing_resolution": pipe.profile.processing_resolution,
              "tolerance": TOLERANCE, "default_margin": DRAFT_MARGIN, "frames": frames}
    Path(a.out).write_text(json.dumps(report, indent=1) + "\n")
    print(table(report))


if __name__ == "__main__":
    main()
