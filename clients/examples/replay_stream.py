"""Replay a folder of RGB-D frames through ``WS /v1/stream`` at a fixed rate, as a robot would, and
write the fused depth (16-bit mm PNG) and a coloured point cloud (PLY) of every result.

    python clients/examples/replay_stream.py ../shared/data --rate 5 --loops 2 --out out/stream

Frames come from the folder's ``manifest.json`` when it has one (RGB, sensor depth, depth scale and
intrinsics per frame, e.g. ``../shared/data``); otherwise RGB files named ``*rgb*`` / ``*color*`` are
paired with the ``*depth*`` file of the same prefix and ``--depth-scale`` / ``--intrinsics`` apply.
Frames are sent on a fixed clock (the call never blocks), so a slow service yields superseded or
expired frames instead of a growing delay; the summary counts them and reports result ages.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from silica_client import SilicaClient
from silica_protocol.maths.geometry import Intrinsics, backproject, points_colors, write_ply
from silica_protocol.wire import codecs
from silica_protocol.wire.io import read_depth, read_image


@dataclass
class Frame:
    name: str
    rgb: Path
    depth: Path
    depth_scale: float
    intrinsics: Optional[tuple]


def _walk_manifest(node, root: Path, out: list, intr=None, name=""):
    if isinstance(node, dict):
        intr = node.get("intrinsics") or node.get("intrinsics_default") or intr
        rgb, depth = node.get("rgb"), node.get("depth_sensor") or node.get("depth")
        if isinstance(rgb, str) and isinstance(depth, str) and depth.endswith(".png") and "depth_scale" in node:
            k = (intr["fx"], intr["fy"], intr["cx"], intr["cy"]) if intr else None
            out.append(Frame(name, root / rgb, root / depth, float(node["depth_scale"]), k))
        for key, child in node.items():
            _walk_manifest(child, root, out, intr, f"{name}_{key}" if name else key)


def discover(folder: Path, depth_scale: float, intrinsics: Optional[str]) -> list[Frame]:
    if (folder / "manifest.json").exists():
        frames: list[Frame] = []
        _walk_manifest(json.loads((folder / "manifest.json").read_text()), folder, frames)
        return [f for f in frames if f.rgb.exists() and f.depth.exists()]
    k = tuple(float(v) for v in intrinsics.split(",")) if intrinsics else None
    frames = []
    for rgb in sorted(folder.rglob("*")):
        low = rgb.name.lower()
        if rgb.suffix.lower() not in (".jpg", ".jpeg", ".png") or not ("rgb" in low or "color" in low):
            continue
        prefix = low.split("rgb")[0] if "rgb" in low else low.split("color")[0]
        cands = [p for p in rgb.parent.iterdir() if p.name.lower().startswith(prefix) and "depth" in p.name.lower()
                 and p.suffix.lower() in (".png", ".npy") and "gt" not in p.name.lower()]
        if cands:
            cands.sort(key=lambda p: ("sensor" not in p.name.lower(), p.name))
            frames.append(Frame(rgb.stem, rgb, cands[0], depth_scale, k))
    return frames


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--rate", type=float, default=5.0, help="frames per second offered")
    ap.add_argument("--loops", type=int, default=1, help="times to replay the folder")
    ap.add_argument("--deadline-ms", type=int, default=2000, help="a frame not computed within this is expired")
    ap.add_argument("--depth-scale", type=float, default=1000.0, help="without a manifest: units per metre")
    ap.add_argument("--intrinsics", help="without a manifest: fx,fy,cx,cy")
    ap.add_argument("--point-stride", type=int, default=2, help="PLY: every n-th row and column")
    ap.add_argument("--api-key")
    ap.add_argument("--out", type=Path, default=Path("out/stream"))
    a = ap.parse_args(argv)

    frames = discover(a.folder, a.depth_scale, a.intrinsics)
    if not frames:
        print(f"no RGB-D frames found in {a.folder}", file=sys.stderr)
        return 2
    # decode once up front, as a camera driver would hand them over: RGB uint8 + depth in metres
    loaded = [(f, read_image(f.rgb), read_depth(f.depth, f.depth_scale)) for f in frames]
    a.out.mkdir(parents=True, exist_ok=True)
    by_id = {f.name: (f, rgb) for f, rgb, _ in loaded}
    summary = {"frames_sent": 0, "written": [], "events": {}}
    ages = []

    client = SilicaClient(a.url, api_key=a.api_key)
    stream = client.stream(outputs=["mask", "fused_depth"], deadline_ms=a.deadline_ms, depth_units="m")
    stream.start()
    period = 1.0 / a.rate
    t_next = time.monotonic()
    try:
        for loop in range(a.loops):
            for f, rgb, depth_m in loaded:
                t_next += period
                stream.send(rgb, depth_m, frame_id=f.name)  # returns at once
                summary["frames_sent"] += 1
                time.sleep(max(0.0, t_next - time.monotonic()))
        stream.close(drain=a.deadline_ms / 1000.0 + 5.0)
    except KeyboardInterrupt:
        stream.close()
    for ev in stream.events(timeout=0):
        summary["events"][ev.kind] = summary["events"].get(ev.kind, 0) + 1
        if not ev.ok:
            print(f"{ev.frame_id} seq {ev.seq}: {ev.kind}" + (f" ({ev.error})" if ev.error else ""))
            continue
        ages.append(ev.age)
        f, rgb = by_id[ev.frame_id]
        r = ev.result
        png = a.out / f"{ev.seq:05d}_{f.name}_fused_depth_mm.png"
        png.write_bytes(codecs.encode_depth_png16(r.fused_depth, 1000.0))
        summary["written"].append(png.name)
        if f.intrinsics:
            k = Intrinsics(*f.intrinsics)
            pts = backproject(r.fused_depth, k, stride=a.point_stride)
            cols = points_colors(rgb, r.fused_depth, stride=a.point_stride)
            ply = a.out / f"{ev.seq:05d}_{f.name}.ply"
            write_ply(ply, pts, cols)
            summary["written"].append(ply.name)
        al = r.alignment
        print(f"{f.name} seq {ev.seq}: age {1000 * ev.age:.0f} ms, glass {100 * (r.glass_fraction or 0):.1f}%, "
              f"alignment ok={al.ok if al else None}, queue {r.timings.queue:.0f} ms compute {r.timings.compute:.0f} ms")
    client.close()
    if ages:
        summary["age_ms"] = {"p50": float(np.percentile(ages, 50) * 1000), "max": float(max(ages) * 1000)}
    (a.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"sent {summary['frames_sent']} frames; events {summary['events']}; wrote {len(summary['written'])} files "
          f"to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
