"""Payload bytes and client decode time per 640x480 frame (mask + fused depth), per response format
and encoding, measured on real responses of the real app (in-process, embedded tiny model) for the
TUM RGB-D frame (640x480, Kinect depth):

    nice -n 10 python bench/payload.py --out bench/results/payload.json

Decode time = the SDK turning the response body into numpy arrays (``PredictResult.from_*``), median
of ``--repeats`` runs on this machine's CPU.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import orjson

from silica_client.asgi import SyncASGITransport
from silica_client.results import PredictResult

REPO = Path(__file__).resolve().parents[1]

DATA = REPO.parent / "shared" / "data"
MEDIA = {"binary": "application/x-silica", "json": "application/json", "msgpack": "application/msgpack"}
PARSE = {"binary": PredictResult.from_binary, "json": PredictResult.from_json, "msgpack": PredictResult.from_msgpack}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "payload.json")
    a = ap.parse_args()

    from app.main import create_app
    from app.settings import Settings
    from silica_core.model.pipeline import SilicaPipeline

    pipe = SilicaPipeline.from_pretrained(device="cpu")
    app = create_app(Settings(warmup=False, access_log=False, log_level="warning"), pipeline=pipe)
    rgb = DATA / "rgbd" / "tum_color.png"
    depth = DATA / "rgbd" / "tum_depth_x5000.png"
    rows = []
    with httpx.Client(transport=SyncASGITransport(app), timeout=120) as http:
        while http.get("http://silica/readyz").status_code != 200:
            time.sleep(0.1)
        for fmt in ("binary", "msgpack", "json"):
            for mask_enc in ("png1", "rle", "u8.zst"):
                for depth_enc in ("png16", "f16.zst", "f32.zst"):
                    resp = http.post("http://silica/v1/predict", files={"image": ("i.png", rgb.read_bytes()),
                                        "depth": ("d.png", depth.read_bytes())},
                                        data={"depth_scale": "5000", "outputs": "mask,fused_depth",
                                              "formats": f"mask:{mask_enc},fused_depth:{depth_enc}"},
                                        headers={"Accept": MEDIA[fmt]})
                    resp.raise_for_status()
                    body = resp.content
                    times = []
                    for _ in range(a.repeats):
                        t0 = time.perf_counter()
                        r = PARSE[fmt](body)
                        times.append((time.perf_counter() - t0) * 1000.0)
                    assert r.mask.shape == (480, 640) and r.fused_depth.dtype.name == "float32"
                    rows.append({"format": fmt, "mask": mask_enc, "fused_depth": depth_enc, "bytes": len(body),
                                 "decode_ms_median": statistics.median(times), "decode_ms_min": min(times),
                                 "server_encode_ms": r.timings.encode})
                    print(f"{fmt:8s} mask={mask_enc:7s} fused_depth={depth_enc:8s} {len(body):9d} B "
                          f"decode {statistics.median(times):7.2f} ms (server encode {r.timings.encode:.1f} ms)",
                          flush=True)
    # the naive baseline's way: JSON lists of numbers (NaN -> null)
    lists = orjson.dumps({"mask": r.mask.tolist(), "fused_depth": np.where(np.isfinite(r.fused_depth), r.fused_depth,
                                                                             None).tolist()})
    times = []
    for _ in range(max(3, a.repeats // 3)):
        t0 = time.perf_counter()
        doc = orjson.loads(lists)
        m = np.asarray(doc["mask"], dtype=bool)
        d = np.asarray(doc["fused_depth"], dtype=np.float64).astype(np.float32)  # None -> nan
        times.append((time.perf_counter() - t0) * 1000.0)
    assert m.shape == (480, 640) and d.shape == (480, 640)
    rows.append({"format": "json lists (naive)", "mask": "list of bool", "fused_depth": "list of float",
                 "bytes": len(lists), "decode_ms_median": statistics.median(times), "decode_ms_min": min(times),
                 "server_encode_ms": None})
    print(f"json lists: {len(lists)} B decode {statistics.median(times):.1f} ms", flush=True)
    raw = 640 * 480 * (1 + 4)  # bool mask + float32 depth, uncompressed
    doc = {"frame": "rgbd/tum_color.png + tum_depth_x5000.png (640x480)", "outputs": ["mask", "fused_depth"],
           "raw_uncompressed_bytes": raw, "repeats": a.repeats, "rows": rows}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_bytes(orjson.dumps(doc, option=orjson.OPT_INDENT_2))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
