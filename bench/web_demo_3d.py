"""How fast the web demo's 3D view draws a 1280x720 frame's point cloud, by decimation, in headless Chromium.

    python bench/web_demo_3d.py [--frames 15] [--out bench/results/web_demo_3d.json]

Serves the app (embedded default model) on loopback, opens the demo with ``?max_points=N`` for a few N
(every pixel, the page's default of at most 310,000 points, fewer), runs the shipped ClearGrasp 130 example
(1280x720) and asks the page's ``CloudView.timeFrames`` for the median time of a frame orbiting the cloud,
each frame waited for with a one-pixel read back, at rest (the whole cloud) and while moving (the quarter
the page draws during a drag), and times rebuilding the clouds from the frame. WebGL runs
on SwiftShader (software GL on the CPU: the worst case; any GPU draws these clouds far faster); the figures
are for this machine, side by side in one run."""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
SETTINGS = {"none": 10_000_000, "310,000 (the default)": 0, "110,000": 110_000}  # ?max_points= (0: the default)

_REBUILD = """() => { const s = window.silicaDemo, f = s.frame, t0 = performance.now();
  s.cloud.setFrame({ w: f.w, h: f.h, cam: f.cam, fusedM: f.got.fusedM, sensorM: f.sensor, photo: f.photo,
                     mask: f.got.mask, cls: f.cls, key: s.image });
  return performance.now() - t0; }"""


def table(report: dict) -> str:
    """The Markdown table docs/service.md shows: per setting, the median over the rounds of each round's median."""
    def med(xs):
        xs = sorted(xs)
        return xs[len(xs) // 2]

    lines = ["| cloud bound | drawn (1280x720) | fused points | ms per frame at rest | ms per frame while moving "
             "| ms to rebuild both clouds |", "|---|---|---|---|---|---|"]
    for name, rows in report["settings"].items():
        r = rows[0]
        every = "every pixel" if r["stride"] == 1 else f"every {r['stride']}{'nd' if r['stride'] == 2 else 'rd'} row and column"
        at_rest = [x["at_rest"]["median_ms"] for x in rows]
        moving = [x["moving"]["median_ms"] for x in rows]
        rebuild = [x["rebuild_ms"] for x in rows]
        def cell(xs):
            return f"{med(xs):.0f} ({', '.join(f'{v:.0f}' for v in xs)})"

        lines.append(f"| {name} | {every} | {r['fused_points']:,} | {cell(at_rest)} | {cell(moving)} | {med(rebuild):.0f} |")
    return "\n".join(lines)


def _rounded(d: dict) -> dict:
    return {k: round(v, 2) if isinstance(v, float) else v for k, v in d.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=15)
    ap.add_argument("--rounds", type=int, default=2, help="the settings are measured in turn this many times")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "web_demo_3d.json")
    args = ap.parse_args()

    from playwright.sync_api import sync_playwright

    from app.main import create_app
    from app.settings import Settings
    from silica_core.model.pipeline import SilicaPipeline
    from silica_harness.loopback import LoopbackServer

    app = create_app(Settings(warmup=False, access_log=False, log_level="warning"),
                     pipeline=SilicaPipeline.from_pretrained(device="cpu"))
    load_before = os.getloadavg()
    rows: dict[str, list] = {k: [] for k in SETTINGS}
    with LoopbackServer(app) as srv, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=os.environ.get("CHROMIUM", "/usr/bin/chromium"), args=CHROMIUM_ARGS)
        version = browser.version
        for _ in range(args.rounds):
            for name, n in SETTINGS.items():
                page = browser.new_page(viewport={"width": 1280, "height": 1000})
                page.goto(f"{srv.url}/?max_points={n}")
                page.click("button.example[data-example=cleargrasp_130]")
                page.wait_for_function("document.body.dataset.state === 'done'", timeout=120_000)
                page.locator("#c-3d").scroll_into_view_if_needed()
                renderer = page.evaluate("""() => { const gl = document.getElementById('c-3d').getContext('webgl2');
                  const d = gl.getExtension('WEBGL_debug_renderer_info');
                  return gl.getParameter(d ? d.UNMASKED_RENDERER_WEBGL : gl.RENDERER); }""")
                ds = page.evaluate("({...document.getElementById('c-3d').dataset})")
                rebuild = page.evaluate(_REBUILD)
                timing = page.evaluate(f"window.silicaDemo.cloud.timeFrames({args.frames})")
                moving = page.evaluate(f"window.silicaDemo.cloud.timeFrames({args.frames}, {{moving: true}})")
                size = page.evaluate("[document.getElementById('c-3d').width, document.getElementById('c-3d').height]")
                rows[name].append({"stride": int(ds["stride"]), "fused_points": int(ds["points"]),
                                   "sensor_points": int(ds["sensorPoints"]), "canvas": size,
                                   "rebuild_ms": round(rebuild, 1), "at_rest": _rounded(timing),
                                   "moving": _rounded(moving)})
                print(name, rows[name][-1], flush=True)
                page.close()
        browser.close()
    report = {
        "what": "web demo 3D view: ms per drawn frame (median of an orbit, each frame waited for) and ms to rebuild "
                "both clouds, ClearGrasp 130 (1280x720), by decimation",
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "chromium": version,
                    "webgl_renderer": renderer, "load_before": load_before, "load_after": os.getloadavg()},
        "frames_per_setting": args.frames, "rounds": args.rounds, "when": time.strftime("%Y-%m-%d %H:%M:%S"),
        "settings": rows,
    }
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(table(report))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    sys.exit(main())
