"""``bench/link.py --set uplink``: the SDK's adaptive uplink (issue 31) beside the fixed settings, in one run.

The runs (each ``--repeat`` times, interleaved; 1280x720 ClearGrasp RGB-D offered at 10 frames/s):

- ``wifi-poor`` (5 Mbit/s up, 10 down, 30 ms one way, 1 % loss): the defaults (``uplink="auto"``), today's
  full frames (``uplink="fixed"``), ``depth_encoding="jxl16", image_size="model"``, ``edge_fusion=True``;
- ``wifi-good`` (50 Mbit/s each way, 5 ms): the defaults, full frames;
- ``loopback``: the defaults (they must stay full frames);
- ``wifi-good`` with the caps changed mid-run (``tc qdisc change``): 50 -> 5 Mbit/s at 8 s, back to 50 at 16 s.

The aims, checked on every round and on the median of the rounds: at 5 Mbit/s the defaults' age p50 <= 0.9 s
and results/s >= 90 % of the best fixed setting's; at 50 Mbit/s results/s >= 95 % of full frames' and age p50
<= 105 % of theirs; the change followed within 2 s each way (the first switch off full frames after the drop,
the switch back to full frames after the rise); at loopback every result a full frame. :func:`plot` draws the
step run: the caps and the uplink estimate, the rung over time with its switches, the results' ages.
"""

from __future__ import annotations

import statistics
from typing import Optional

FIVE, FIFTY = "wifi-poor", "wifi-good"
DURATION_S, STEP_DURATION_S, STEPS = 20.0, 24.0, [[8.0, 5.0], [16.0, 50.0]]

RUNS: list[dict] = [
    {"name": "5 Mbit/s, defaults (auto)", "profile": FIVE, "role": "auto@5"},
    {"name": "5 Mbit/s, full frames (fixed)", "profile": FIVE, "role": "fixed@5",
     "stream_kwargs": {"uplink": "fixed"}},
    {"name": "5 Mbit/s, jxl16 + model size (fixed)", "profile": FIVE, "role": "fixed@5",
     "stream_kwargs": {"depth_encoding": "jxl16", "image_size": "model"}},
    {"name": "5 Mbit/s, edge fusion (fixed)", "profile": FIVE, "role": "fixed@5",
     "stream_kwargs": {"edge_fusion": True}},
    {"name": "50 Mbit/s, defaults (auto)", "profile": FIFTY, "role": "auto@50"},
    {"name": "50 Mbit/s, full frames (fixed)", "profile": FIFTY, "role": "fixed@50",
     "stream_kwargs": {"uplink": "fixed"}},
    {"name": "loopback, defaults (auto)", "profile": "loopback", "role": "auto@loopback"},
    {"name": "50 -> 5 -> 50 Mbit/s, defaults (auto)", "profile": FIFTY, "role": "step", "timeline": True,
     "duration": STEP_DURATION_S, "rate_steps": STEPS},
]
for _r in RUNS:
    _r.setdefault("duration", DURATION_S)


def _rounds(runs: list[dict]) -> list[int]:
    return sorted({r.get("round", 0) for r in runs})


def _of(runs: list[dict], role: str, rnd: Optional[int] = None) -> list[dict]:
    return [r for r in runs if r.get("role") == role and (rnd is None or r.get("round", 0) == rnd)]


def follow(run: dict) -> dict:
    """The step run's switches after each cap change: ``down_s`` from the drop to the first switch off full
    frames, ``up_s`` from the rise to the switch back to full frames; None where none came in the run."""
    steps = run.get("rate_steps") or []
    switches = (run.get("timeline") or {}).get("switches") or []
    out: dict = {"down_s": None, "up_s": None, "steps": steps, "switches": len(switches)}
    if len(steps) < 2:
        return out
    drop, rise = steps[0]["t"], steps[1]["t"]
    off = [s for s in switches if drop <= s["t"] < rise and s["from"] == "full"]
    back = [s for s in switches if s["t"] >= rise and s["to"] == "full"]
    out["down_s"] = off[0]["t"] - drop if off else None
    out["up_s"] = back[0]["t"] - rise if back else None
    out["down_to"] = off[0]["to"] if off else None
    return out


def aims(runs: list[dict]) -> list[dict]:
    """The issue's aims on the runs made (per round, then the median of the rounds)."""
    out: list[dict] = []
    per: dict[str, list[float]] = {}

    def add(aim, run, measured, bound, ratio, met, key):
        out.append({"aim": aim, "run": run, "measured": measured, "bound": bound, "ratio": ratio, "met": met})
        per.setdefault(key, []).append(ratio)

    for rnd in _rounds(runs):
        tag = f" #{rnd + 1}" if len(_rounds(runs)) > 1 else ""
        for a in _of(runs, "auto@5", rnd):
            age = a["age_ms"].get("p50")
            if age is not None:
                add("5 Mbit/s: the defaults' age p50 <= 0.9 s", a["name"] + tag, f"{age / 1000:.2f} s", "<= 0.90 s",
                    age / 900.0, age <= 900.0, "age5")
            fixed = _of(runs, "fixed@5", rnd)
            best = max(fixed, key=lambda r: r["results_per_s"], default=None)
            if best is not None and best["results_per_s"]:
                ratio = a["results_per_s"] / best["results_per_s"]
                add("5 Mbit/s: the defaults' results/s >= 90 % of the best fixed setting's", a["name"] + tag,
                    f"{a['results_per_s']:.2f} vs {best['results_per_s']:.2f} ({best['name']}): {ratio:.2f}x",
                    ">= 0.90x", ratio, ratio >= 0.9, "rps5")
        for a in _of(runs, "auto@50", rnd):
            for f in _of(runs, "fixed@50", rnd):
                if f["results_per_s"]:
                    ratio = a["results_per_s"] / f["results_per_s"]
                    add("50 Mbit/s: the defaults' results/s within 5 % of full frames'", a["name"] + tag,
                        f"{a['results_per_s']:.2f} vs {f['results_per_s']:.2f}: {ratio:.2f}x", ">= 0.95x", ratio,
                        ratio >= 0.95, "rps50")
                aa, fa = a["age_ms"].get("p50"), f["age_ms"].get("p50")
                if aa is not None and fa:
                    ratio = aa / fa
                    add("50 Mbit/s: the defaults' age p50 within 5 % of full frames'", a["name"] + tag,
                        f"{aa / 1000:.2f} vs {fa / 1000:.2f} s: {ratio:.2f}x", "<= 1.05x", ratio, ratio <= 1.05,
                        "age50")
        for a in _of(runs, "auto@loopback", rnd):
            n, full = a["counts"].get("result", 0), a["counts"].get("modes.full", 0)
            add("loopback: the defaults stay full frames", a["name"] + tag, f"{full} of {n} results full frames",
                "all", full / n if n else None, n > 0 and full == n, "loop")
        for a in _of(runs, "step", rnd):
            f = follow(a)
            for way, key in (("down", "down_s"), ("up", "up_s")):
                v = f[key]
                what = {"down": "50 -> 5 Mbit/s: off full frames", "up": "5 -> 50 Mbit/s: back to full frames"}[way]
                add(f"{what} within 2 s of the change", a["name"] + tag,
                    "never" if v is None else f"{v:.2f} s" + (f" (to {f['down_to']})" if way == "down" else ""),
                    "<= 2 s", v, v is not None and v <= 2.0, f"follow_{way}")
    if len(_rounds(runs)) > 1:
        bounds = {"age5": ("5 Mbit/s: age p50 <= 0.9 s", lambda x: x <= 1.0, "<= 1.0 of 0.9 s"),
                  "rps5": ("5 Mbit/s: results/s >= 90 % of the best fixed", lambda x: x >= 0.9, ">= 0.90x"),
                  "rps50": ("50 Mbit/s: results/s within 5 %", lambda x: x >= 0.95, ">= 0.95x"),
                  "age50": ("50 Mbit/s: age p50 within 5 %", lambda x: x <= 1.05, "<= 1.05x"),
                  "follow_down": ("50 -> 5: off full frames within 2 s", lambda x: x <= 2.0, "<= 2 s"),
                  "follow_up": ("5 -> 50: back to full frames within 2 s", lambda x: x <= 2.0, "<= 2 s")}
        for key, (aim, ok, bound) in bounds.items():
            vals = per.get(key) or []
            if not vals or any(v is None for v in vals):
                continue
            med = float(statistics.median(vals))
            out.append({"aim": aim + " (median of the rounds)", "run": "-", "bound": bound, "ratio": med,
                        "measured": f"{med:.2f} (rounds: {', '.join(f'{v:.2f}' for v in vals)})", "met": ok(med)})
    return out


def plot(run: dict, path) -> None:
    """The step run: the caps and the uplink estimate (Mbit/s), the rung over time and its switches, every
    result's age by the rung it came in (and the service time the stream measured)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from silica_client.uplink import MODES

    tl = run["timeline"]
    t0 = tl["window"][0]
    est, events, switches = tl["estimates"], tl["events"], tl["switches"]
    colours = dict(zip(MODES, ("#1f77b4", "#2ca02c", "#ff7f0e", "#d62728")))
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True, gridspec_kw={"height_ratios": [3, 1.3, 2.5]})
    ax = axes[0]
    first = run["link"]["profile"].get("up_mbit")
    caps = [(tl["window"][0] - 5, first)] + [(s["t"], s["mbit_s"]) for s in run.get("rate_steps") or []]
    xs, ys = [], []
    for (t, v), nxt in zip(caps, caps[1:] + [(tl["window"][1] + 2, None)]):
        xs += [t - t0, nxt[0] - t0]
        ys += [v, v]
    ax.plot(xs, ys, color="0.3", lw=2, drawstyle="steps-post", label="the link's cap (tc tbf), up = down")
    ax.plot([e["t"] - t0 for e in est], [e["up_mbit_s"] for e in est], color="#9467bd", lw=1.5,
            label="the stream's uplink estimate (TCP_INFO, payload)")
    ax.plot([e["t"] - t0 for e in est], [e["down_mbit_s"] for e in est], color="#8c564b", lw=1, ls=":",
            label="... downlink estimate")
    ax.set_yscale("log")
    ax.set_ylabel("Mbit/s")
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title(f"{run['name']}\n1280x720 RGB-D at {run['rate']:g}/s, {run['link']['describe']} at the start",
                 fontsize=10)
    ax = axes[1]
    ax.step([e["t"] - t0 for e in est], [MODES.index(e["mode"]) for e in est], where="post", color="0.2",
            label="the rung the stream aims at")
    for s in switches:
        ax.axvline(s["t"] - t0, color=colours[s["to"]], lw=0.8, alpha=0.7)
    ax.set_yticks(range(len(MODES)), MODES, fontsize=8)
    ax.set_ylim(len(MODES) - 0.5, -0.5)
    ax.set_ylabel("rung")
    ax = axes[2]
    for m in MODES:
        pts = [(e["t"] - t0, e["age_ms"] / 1000) for e in events if e["kind"] == "result" and e["mode"] == m]
        if pts:
            ax.scatter(*zip(*pts), s=12, color=colours[m], label=f"result age, {m}")
    svc = [(e["t"] - t0, (e["service_ms"] or {}).get("results") or (e["service_ms"] or {}).get("maps"))
           for e in est]
    ax.plot([t for t, v in svc if v], [v / 1000 for t, v in svc if v], color="0.5", lw=1,
            label="service time the stream measured")
    ax.set_ylabel("s")
    ax.set_xlabel("seconds into the measured window")
    ax.legend(loc="upper left", fontsize=8, ncol=2)
    for a in axes:
        for s in run.get("rate_steps") or []:
            a.axvline(s["t"] - t0, color="0.3", ls="--", lw=1)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
