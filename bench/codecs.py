"""Size x encode x decode of every depth and map encoding, on the real frames of ../shared/data.

Depth (integer millimetres, lossless; float32 metres for comparison): the TUM Kinect frame (640x480) and
the two ClearGrasp D435 frames (1280x720). Maps: the embedded model's disparity and glass probability for
the ClearGrasp frames at the model's processing size (what edge fusion sends) and at 1280x720. CPU ms
per call (median of ``--reps``, this process's CPU time), bytes, and the worst error.

    python bench/codecs.py [--reps 15]

Writes bench/results/codecs.json; :func:`table` is the Markdown in docs/benchmarks.md ("Depth codecs"),
checked against the JSON by tests/bench/test_codecs_table.py.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("SILICA_SHARED_DATA", REPO.parent / "shared" / "data"))
DEPTH_FORMATS = ("png16", "u16.zst", "jxl16", "f32.zst", "f16.zst")
MAP_FORMATS = ("f16.zst", "u16.zst", "jxl16", "jxl12", "png8")


def _cpu_ms(fn, reps: int) -> float:
    fn()
    ts = []
    for _ in range(reps):
        t = time.process_time()  # every thread of this process: libjxl may use more than one
        fn()
        ts.append(time.process_time() - t)
    return round(float(np.median(ts)) * 1e3, 2)


def _frames():
    from PIL import Image

    def mm(path, per_mm=1.0):
        u = np.asarray(Image.open(path), dtype=np.float64) / per_mm
        return np.where(u > 0, u / 1000.0, np.nan).astype(np.float32)

    return {"TUM 640x480": mm(DATA / "rgbd" / "tum_depth_x5000.png", 5.0),
            "ClearGrasp 080 1280x720": mm(DATA / "glass_gt" / "cleargrasp_080_depth_sensor_mm.png"),
            "ClearGrasp 130 1280x720": mm(DATA / "glass_gt" / "cleargrasp_130_depth_sensor_mm.png")}


def _maps():
    from PIL import Image

    from silica_core.model.pipeline import SilicaPipeline

    pipe = SilicaPipeline.from_pretrained(device="cpu")
    out = {}
    for name in ("080", "130"):
        rgb = np.asarray(Image.open(DATA / "glass_gt" / f"cleargrasp_{name}_rgb.jpg").convert("RGB"))
        p = pipe.prepare(rgb)
        raw = pipe.forward([p])[0]
        small, full = pipe.finish(p, raw, at="model"), pipe.finish(p, raw)
        h, w = small.depth_map.shape
        out[f"ClearGrasp {name} disparity {w}x{h}"] = ("disparity", small.depth_map)
        out[f"ClearGrasp {name} glass_prob {w}x{h}"] = ("glass_prob", small.glass_prob)
        out[f"ClearGrasp {name} disparity 1280x720"] = ("disparity", full.depth_map)
    return out


def measure(reps: int) -> dict:
    from silica_protocol import wire

    rows = []
    for frame, d in _frames().items():
        for fmt in DEPTH_FORMATS:
            meta, blob = wire.encode_output("fused_depth", d, fmt)
            back = wire.decode_output("fused_depth", meta, blob)
            ok = np.isfinite(d)
            err = float(np.nanmax(np.abs(back[ok] - d[ok]))) if ok.any() else 0.0
            rows.append({"what": frame, "kind": "depth", "encoding": fmt, "bytes": len(blob),
                         "encode_ms": _cpu_ms(lambda: wire.encode_output("fused_depth", d, fmt), reps),
                         "decode_ms": _cpu_ms(lambda: wire.decode_output("fused_depth", meta, blob), reps),
                         "max_abs_error": round(err, 6)})
    for what, (output, a) in _maps().items():
        for fmt in MAP_FORMATS:
            meta, blob = wire.encode_output(output, a, fmt)
            back = wire.decode_output(output, meta, blob)
            rows.append({"what": what, "kind": "map", "encoding": fmt, "bytes": len(blob),
                         "encode_ms": _cpu_ms(lambda: wire.encode_output(output, a, fmt), reps),
                         "decode_ms": _cpu_ms(lambda: wire.decode_output(output, meta, blob), reps),
                         "max_abs_error": round(float(np.abs(back - a).max()), 6)})
    return {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "load": os.getloadavg()[0]},
            "reps": reps, "rows": rows}


def table(doc: dict) -> str:
    """The Markdown table of ``doc`` (the docs show exactly this)."""
    lines = ["| data | encoding | bytes | encode ms | decode ms | max abs error |", "|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        unit = "m" if r["kind"] == "depth" else ""
        lines.append(f"| {r['what']} | `{r['encoding']}` | {r['bytes']:,} | {r['encode_ms']} | {r['decode_ms']} | "
                     f"{r['max_abs_error']:g}{unit} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "codecs.json"))
    a = ap.parse_args()
    doc = measure(a.reps)
    Path(a.out).write_text(json.dumps(doc, indent=2) + "\n")
    print(table(doc))


if __name__ == "__main__":
    main()
