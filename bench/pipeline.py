"""Per-stage CPU times of the SILICA pipeline with the embedded default model.

Stages: prepare (resize/pad), VAE encode, U-Net (both tasks, batch 2), VAE decode (both outputs),
finish (unpad/resize back), geometry (alignment + fusion + back-projection) and wire encoding
(mask png1 + fused depth png16). Medians over --repeats runs after one warm-up.

    python bench/pipeline.py [--sizes 480x640,720x1280 (HxW)] [--resolutions default,0] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch


def _time(fn, repeats):
    fn()  # warm-up
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out) * 1e3


def bench_one(pipe, h, w, repeats, processing_resolution=None):
    """Stage times for an ``h`` x ``w`` image at ``processing_resolution`` (None = the checkpoint's)."""
    from silica_protocol import wire
    from silica_protocol.maths.frame import process_frame
    from silica_protocol.maths.geometry import Intrinsics

    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    sensor = rng.uniform(0.5, 5.0, (h, w)).astype(np.float32)
    k = Intrinsics(0.9 * w, 0.9 * w, w / 2, h / 2)
    prep = pipe.prepare(img, processing_resolution=processing_resolution)
    x = prep.tensor[None]
    sf = pipe.scaling_factor
    with torch.inference_mode():
        z = pipe.vae.encode(x).latent_dist.mode() * sf
        z2 = torch.cat([z, z])
        cond = torch.cat([pipe.seg_embedding, pipe.depth_embedding])
        t = torch.full((2,), pipe.config.timestep, dtype=torch.long)
        labels = pipe.switch_labels if pipe.uses_class_labels else None
        lat = pipe.unet(z2, t, encoder_hidden_states=cond, class_labels=labels).sample
    raw = pipe.forward([prep])[0]
    pred = pipe.finish(prep, raw)
    res = process_frame(pred.disparity, pred.mask, sensor, k)

    def encode():
        with torch.inference_mode():
            pipe.vae.encode(x).latent_dist.mode()

    def unet():
        with torch.inference_mode():
            pipe.unet(z2, t, encoder_hidden_states=cond, class_labels=labels)

    def decode():
        with torch.inference_mode():
            pipe.vae.decode(lat / sf)

    def wire_encode():
        wire.encode_output("mask", pred.mask)
        wire.encode_output("fused_depth", res.fused_depth)

    stages = {
        "prepare": _time(lambda: pipe.prepare(img, processing_resolution=processing_resolution), repeats),
        "vae_encode": _time(encode, repeats),
        "unet_x2": _time(unet, repeats),
        "vae_decode_x2": _time(decode, repeats),
        "finish": _time(lambda: pipe.finish(prep, raw), repeats),
        "geometry": _time(lambda: process_frame(pred.disparity, pred.mask, sensor, k), repeats),
        "wire_encode": _time(wire_encode, repeats),
    }
    stages["end_to_end_forward"] = _time(lambda: pipe.forward([prep]), repeats)
    return {"input": f"{h}x{w}", "processed": "x".join(map(str, prep.processed_size)),
            "padded": "x".join(map(str, prep.padded_size)), "ms": {k: round(v, 2) for k, v in stages.items()}}


def main(argv=None):
    from silica_core.model.pipeline import SilicaPipeline

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="480x640,720x1280", help="input sizes as HxW")
    ap.add_argument("--resolutions", default="default,0",
                    help="processing resolutions: 'default' (silica.json) or pixels; 0 = native")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--model", default=None)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "pipeline.json"))
    args = ap.parse_args(argv)
    pipe = SilicaPipeline.from_pretrained(args.model, device="cpu")
    rows = []
    for r in args.resolutions.split(","):
        res = None if r == "default" else int(r)  # per call; None = the checkpoint's own
        for s in args.sizes.split(","):
            h, w = map(int, s.split("x"))
            row = bench_one(pipe, h, w, args.repeats, processing_resolution=res)
            row["processing_resolution"] = pipe.profile.processing_resolution if res is None else res
            rows.append(row)
            print(json.dumps(row))
    report = {"model": pipe.info(), "torch": torch.__version__, "threads": torch.get_num_threads(),
              "machine": platform.processor() or platform.machine(), "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    cols = list(rows[0]["ms"])
    print("\n| input | proc res | padded | " + " | ".join(cols) + " |")
    print("|---|---|---|" + "---|" * len(cols))
    for r in rows:
        ms = " | ".join(f"{r['ms'][c]:.1f}" for c in cols)
        print(f"| {r['input']} | {r['processing_resolution']} | {r['padded']} | {ms} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
