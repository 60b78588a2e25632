"""Upload one photo (optionally with registered sensor depth) and save what comes back.

    python clients/examples/upload_photo.py ../shared/data/glass_gt/cleargrasp_080_rgb.jpg \\
        --depth ../shared/data/glass_gt/cleargrasp_080_depth_sensor_mm.png --intrinsics 921,921,642,359 --out out/

Writes ``<stem>_mask.png``, ``<stem>_disparity.png`` and, with depth, ``<stem>_fused_depth_mm.png``
(16-bit mm, 0 = invalid) and, with intrinsics, ``<stem>.ply``; prints the alignment and timings.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from silica_client import SilicaClient
from silica_protocol.maths.geometry import write_ply
from silica_protocol.wire import codecs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("image", type=Path)
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--depth", type=Path, help="16-bit PNG (depth-scale units per metre) or .npy metres")
    ap.add_argument("--depth-scale", type=float, default=None, help="units per metre of the depth PNG (1000 = mm)")
    ap.add_argument("--intrinsics", help="fx,fy,cx,cy of the image")
    ap.add_argument("--api-key")
    ap.add_argument("--json", action="store_true", help="ask for the JSON response format")
    ap.add_argument("--timeout", type=float, default=60.0)
    ap.add_argument("--out", type=Path, default=Path("out"))
    a = ap.parse_args(argv)

    outputs = ["mask", "disparity"] + (["fused_depth"] if a.depth else []) + \
              (["points"] if a.depth and a.intrinsics else [])
    with SilicaClient(a.url, api_key=a.api_key, response_format="json" if a.json else "binary") as client:
        r = client.predict(a.image, depth=a.depth, intrinsics=a.intrinsics, outputs=outputs, timeout=a.timeout,
                           depth_scale=a.depth_scale if a.depth else None, frame_id=a.image.name)
    a.out.mkdir(parents=True, exist_ok=True)
    stem = a.image.stem
    Image.fromarray(r.mask).save(a.out / f"{stem}_mask.png")
    Image.fromarray((np.clip(r.disparity, 0, 1) * 255).astype(np.uint8)).save(a.out / f"{stem}_disparity.png")
    written = [f"{stem}_mask.png", f"{stem}_disparity.png"]
    if r.fused_depth is not None:
        (a.out / f"{stem}_fused_depth_mm.png").write_bytes(codecs.encode_depth_png16(r.fused_depth, 1000.0))
        written.append(f"{stem}_fused_depth_mm.png")
    if r.points is not None:
        write_ply(a.out / f"{stem}.ply", r.points)
        written.append(f"{stem}.ply")
    al = r.alignment
    print(f"{a.image.name}: {r.width}x{r.height}, glass {100 * (r.glass_fraction or 0):.1f}% of pixels, "
          f"{r.format} response {r.nbytes} bytes, {r.attempts} attempt(s)")
    if al is not None:
        print(f"alignment: ok={al.ok} scale={al.scale:.4g} shift={al.shift:.4g} points={al.points_used} "
              f"rms={al.residual_rms:.3g} 1/m" + (f" reason={al.reason}" if al.reason else ""))
    t = r.timings
    print(f"timings ms: queue {t.queue:.1f} compute {t.compute:.1f} server total {t.total:.1f} "
          f"round trip {t.round_trip:.1f} client decode {t.client_decode:.1f}")
    print("wrote " + ", ".join(str(a.out / w) for w in written))
    return 0


if __name__ == "__main__":
    sys.exit(main())
