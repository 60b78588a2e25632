"""The latency-versus-load plot of ``silica-load`` (matplotlib, written as PNG; no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_report(report: dict, path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = report.get("steps") or [report]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    x = [r["offered_rate"] for r in runs]
    for key, style in (("p50", "o-"), ("p90", "s-"), ("p99", "^-"), ("max", "x:")):
        ax1.plot(x, [r["latency_ms"].get(key) or np.nan for r in runs], style, label=key)
    if report.get("p99_bound_ms"):
        ax1.axhline(report["p99_bound_ms"], color="grey", ls="--", label="p99 bound")
    ax1.set_xlabel("offered load (requests/s)" if report["config"]["mode"] == "open" else "offered load (req/s, closed loop)")
    ax1.set_ylabel("latency of 200 responses (ms)")
    ax1.set_yscale("log")
    ax1.grid(True, which="both", alpha=0.3)
    ax1b = ax1.twinx()
    ax1b.plot(x, [r["achieved_rate"] for r in runs], "k--", alpha=0.6, label="achieved (200/s)")
    ax1b.set_ylabel("achieved rate (200 responses/s)")
    ax1.legend(loc="upper left", fontsize=8)
    ax1b.legend(loc="lower right", fontsize=8)
    ax1.set_title(f"{report['config']['transport'].upper()} {report['config']['mode']} loop: latency vs load")

    last = runs[-1]
    samples = last.get("samples") or []
    if samples:
        t = np.array([s[0] for s in samples])
        lat = np.array([s[1] for s in samples])
        st = [s[2] for s in samples]
        for label, color in (("200", "tab:blue"), ("503", "tab:orange"), ("504", "tab:red")):
            sel = np.array([str(v) == label for v in st])
            if sel.any():
                ax2.scatter(t[sel], lat[sel], s=6, c=color, label=label)
        other = np.array([str(v) not in ("200", "503", "504") for v in st])
        if other.any():
            ax2.scatter(t[other], lat[other], s=6, c="grey", label="other")
        ax2.legend(fontsize=8)
    ax2.set_xlabel("send time (s)")
    ax2.set_ylabel("latency (ms)")
    ax2.set_title(f"per request, offered {last['offered_rate']:.2f}/s")
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
