"""Our service vs LitServe (same SilicaPipeline, same max batch size and batch timeout) vs a naive
FastAPI endpoint (one forward per request, JSON lists), measured in one run on loopback, one server
at a time, with ``silica-load``:

1. saturation: closed loop with ``--concurrency`` clients for ``--duration`` s -> achieved rate;
2. p99 at 50% and 80% of *our* saturation rate: open loop (Poisson) for ``--duration`` s each.

    nice -n 10 python bench/compare_serving.py --duration 20 --out bench/results/compare_serving.json

Ratios in the JSON: ``throughput_ratio`` (ours / theirs) and ``p99_ratio_at_50`` / ``_at_80`` (theirs /
ours: above 1 means ours is faster). Same inputs (640x480 JPEGs of the sample data), same outputs
(mask + disparity); ours answers the binary container, LitServe JSON with base64 blobs (how a LitAPI
returns bytes), naive JSON lists.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import orjson
from PIL import Image

from silica_client import SilicaClient, SilicaClientError
from silica_client.load import LoadConfig, run_once

REPO = Path(__file__).resolve().parents[1]

DATA = REPO.parent / "shared" / "data"


def make_inputs(folder: Path) -> list[Path]:
    """640x480 JPEGs of the sample photos (one batch key for every request)."""
    srcs = [DATA / "rgbd" / "tum_color.png", DATA / "glass_gt" / "cleargrasp_080_rgb.jpg",
            DATA / "glass_gt" / "cleargrasp_130_rgb.jpg", DATA / "wild" / "depthanything_demo10_indoor_glass.jpg"]
    out = []
    for i, s in enumerate(srcs):
        p = folder / f"in{i}_{s.stem}.jpg"
        Image.open(s).convert("RGB").resize((640, 480), Image.BILINEAR).save(p, quality=90)
        out.append(p)
    return out


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, name: str, cmd: list[str], env: dict, port: int):
        self.name, self.cmd, self.env, self.port = name, cmd, env, port
        self.url = f"http://127.0.0.1:{port}"
        self.proc = None

    def __enter__(self):
        self.log = open(Path(tempfile.gettempdir()) / f"bench_{self.name}.log", "wb")
        self.proc = subprocess.Popen(self.cmd, env={**os.environ, **self.env}, cwd=REPO, stdout=self.log,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        try:
            with SilicaClient(self.url, timeout=2) as c:
                c.wait_ready(180, 0.5, process=self.proc)
        except SilicaClientError as exc:
            raise RuntimeError(f"{self.name}: {exc}; see {self.log.name}") from exc
        return self

    def __exit__(self, *exc):
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(20)
        except Exception:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)
        self.log.close()


def slim(rep: dict) -> dict:
    return {k: v for k, v in rep.items() if k != "samples"}


def plot(results: dict, path: Path) -> None:
    """Latency (p50, p99) against achieved load per server: the two open-loop points + saturation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for (name, e), color in zip(results["servers"].items(), ("tab:blue", "tab:orange", "tab:red")):
        runs = [(e["open_50"]["offered_rate"], e["open_50"]), (e["open_80"]["offered_rate"], e["open_80"]),
                (e["saturation"]["achieved_rate"], e["saturation"])]
        runs.sort(key=lambda t: t[0])
        x = [t[0] for t in runs]
        ax.plot(x, [t[1]["latency_ms"]["p99"] for t in runs], "o-", color=color, label=f"{name} p99")
        ax.plot(x, [t[1]["latency_ms"]["p50"] for t in runs], "s--", color=color, alpha=0.6, label=f"{name} p50")
    ax.set_xlabel("offered (open loop, 50% / 80% of our saturation) or achieved (closed-loop saturation) req/s")
    ax.set_ylabel("latency (ms)")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("SILICA vs LitServe vs naive FastAPI (tiny model, 2 shared CPU cores)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--replot", type=Path, help="only redraw the PNG of an existing results JSON")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per measurement")
    ap.add_argument("--concurrency", type=int, default=8, help="closed-loop clients for saturation")
    ap.add_argument("--max-batch-size", type=int, default=4)
    ap.add_argument("--batch-timeout-ms", type=float, default=5.0)
    ap.add_argument("--servers", default="silica,litserve,naive")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "compare_serving.json")
    a = ap.parse_args()
    if a.replot:
        plot(orjson.loads(a.replot.read_bytes()), a.replot.with_suffix(".png"))
        return 0

    tmp = Path(tempfile.mkdtemp(prefix="silica_bench_"))
    images = make_inputs(tmp)
    py = sys.executable
    bs, bt = a.max_batch_size, a.batch_timeout_ms
    servers = {
        "silica": lambda p: Server("silica", [str(Path(py).parent / "silica"), "serve", "--host", "127.0.0.1",
                                              "--port", str(p)],
                                   {"SILICA_MAX_BATCH_SIZE": str(bs), "SILICA_MAX_BATCH_DELAY_MS": str(bt),
                                    "SILICA_ACCESS_LOG": "false", "SILICA_LOG_LEVEL": "warning",
                                    "SILICA_MAX_QUEUE": "256"}, p),
        "litserve": lambda p: Server("litserve", [py, "bench/litserve_app.py", "--port", str(p), "--max-batch-size",
                                                  str(bs), "--batch-timeout-s", str(bt / 1000.0)], {}, p),
        "naive": lambda p: Server("naive", [py, "bench/naive_app.py", "--port", str(p)], {}, p),
    }
    order = [s for s in a.servers.split(",") if s in servers]
    results: dict = {"config": {"duration_s": a.duration, "concurrency": a.concurrency, "max_batch_size": bs,
                                "batch_timeout_ms": bt, "images": [p.name for p in images],
                                "outputs": "mask,disparity", "cpu_count": os.cpu_count(),
                                "load_average_at_start": os.getloadavg()},
                     "servers": {}}
    our_sat = None
    for name in order:
        port = free_port()
        with servers[name](port) as srv:
            print(f"[{name}] ready on {srv.url}", flush=True)
            fmt = "binary" if name == "silica" else "json"
            base = dict(url=srv.url, images=images, outputs="mask,disparity", timeout=120.0, response_format=fmt,
                        progress=False, grace=150.0)
            # warm: a few requests so that lazy inits do not count
            asyncio.run(run_once(LoadConfig(mode="closed", concurrency=2, duration=3.0, **base)))
            sat = asyncio.run(run_once(LoadConfig(mode="closed", concurrency=a.concurrency, duration=a.duration,
                                                  **base)))
            entry = {"saturation": slim(sat)}
            print(f"[{name}] saturation {sat['achieved_rate']:.2f}/s p99 {sat['latency_ms']['p99']:.0f} ms", flush=True)
            if our_sat is None:
                our_sat = sat["achieved_rate"]
            for frac in (0.5, 0.8):
                rep = asyncio.run(run_once(LoadConfig(mode="open", rate=frac * our_sat, duration=a.duration,
                                                      seed=int(frac * 10), **base)))
                entry[f"open_{int(frac * 100)}"] = slim(rep)
                print(f"[{name}] open {frac:.0%} of {our_sat:.2f}/s: achieved {rep['achieved_rate']:.2f}/s "
                      f"p99 {rep['latency_ms']['p99']:.0f} ms statuses {rep['status_counts']}", flush=True)
            results["servers"][name] = entry
    ours = results["servers"].get("silica")
    ratios = {}
    if ours:
        for name, e in results["servers"].items():
            if name == "silica":
                continue
            r = {"throughput_ratio": ours["saturation"]["achieved_rate"] / max(e["saturation"]["achieved_rate"], 1e-9)}
            for k in ("50", "80"):
                theirs, mine = e[f"open_{k}"]["latency_ms"]["p99"], ours[f"open_{k}"]["latency_ms"]["p99"]
                r[f"p99_ratio_at_{k}"] = (theirs / mine) if theirs and mine else None
            ratios[f"silica_vs_{name}"] = r
    results["ratios"] = ratios
    results["config"]["our_saturation_rate"] = our_sat
    results["config"]["load_average_at_end"] = os.getloadavg()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_bytes(orjson.dumps(results, option=orjson.OPT_INDENT_2))
    plot(results, a.out.with_suffix(".png"))
    print(orjson.dumps(ratios, option=orjson.OPT_INDENT_2).decode())
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
