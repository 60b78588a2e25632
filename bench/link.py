"""Robots over a real link: the real service and the SDK's stream client in two network namespaces,
joined through an emulated link (:mod:`silica_harness.netlink`: tbf rate caps per direction, a userspace
L2 relay for one-way delay and random loss), ClearGrasp 1280x720 RGB-D frames offered at a rate for a
duration, outputs ``mask,fused_depth``.

For each link profile (and server_env) the bench builds the link and starts ``silica serve`` (embedded
default model, warm-up on) inside the service's namespace, all of them up front, waits for ``/readyz``
from inside each robot namespace, then makes the runs one after the other in the order given
(``--repeat N``: N rounds of them, interleaved, so that runs to compare share the machine's drifting
load): ``python -m silica_harness.link_robot`` inside the robot's namespace, with the run's
``stream_kwargs`` passed straight to ``AsyncStream``. Per run: results/s,
result age p50 / p99 and its mean breakdown, bytes per result each way, frame message size, client CPU
per frame, frames dropped on the client and superseded on the server; then the issue's Aims are checked
against whatever runs were made.

    nice -n 5 .venv/bin/python bench/link.py                      # the default run set (below)
    nice -n 5 .venv/bin/python bench/link.py --profile wifi-poor --rate 15 --stream-kwargs '{"jpeg_quality": 80}'
    nice -n 5 .venv/bin/python bench/link.py --run 'q80={"profile": "wifi-poor", "stream_kwargs": {"jpeg_quality": 80}}' \\
        --run 'q90={"profile": "wifi-poor"}' --out /tmp/link.json --table -
    nice -n 5 .venv/bin/python bench/link.py --runs my_runs.json  # [{"name": ..., "profile": ..., ...}, ...]

A run is ``{"name", "profile" (a name or "up=5,down=10,delay=30,loss=1%"), "rate", "duration", "warmup",
"stream_kwargs", "size" ("WxH" downscale), "server_env" ({SILICA_*: value})}``; missing keys take the
command-line values. Runs of the same profile and server_env share one link and one server. The default
set also holds runs that need SDK options (``requires``): they run once ``AsyncStream`` takes those
keywords, and are listed as skipped until then.

Needs root and ``ip`` (network namespaces); results in ``bench/results/link.json``, ``--table`` writes the
Markdown table (``-`` = stdout).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Optional

import link_uplink  # (bench/, beside this script)

from silica_harness import link_robot
from silica_harness.netlink import Link, Profile, cleanup_stale, unavailable_reason

REPO = Path(__file__).resolve().parents[1]
PORT = 8000

#: each profile with the current SDK defaults at 10 frames/s for 30 s, plus wifi-poor at 15 frames/s; then
#: issue #14's options, each made only when AsyncStream takes its keywords (else listed as skipped)
DEFAULT_RUNS: list[dict] = [
    {"name": "loopback", "profile": "loopback"},
    {"name": "wifi-good", "profile": "wifi-good"},
    {"name": "wifi-poor", "profile": "wifi-poor"},
    {"name": "cellular", "profile": "cellular"},
    {"name": "wifi-poor 15/s", "profile": "wifi-poor", "rate": 15},
    {"name": "wifi-poor 15/s, unbounded sender", "profile": "wifi-poor", "rate": 15,
     "stream_kwargs": {"max_in_flight": None}, "requires": ["max_in_flight"]},
    {"name": "wifi-poor 15/s, lean uplink", "profile": "wifi-poor", "rate": 15,
     "stream_kwargs": {"depth_encoding": "jxl16", "image_size": "model"}, "requires": ["image_size"]},
    {"name": "loopback, edge fusion", "profile": "loopback",
     "stream_kwargs": {"edge_fusion": True}, "requires": ["edge_fusion"]},
    {"name": "wifi-poor, edge fusion", "profile": "wifi-poor",
     "stream_kwargs": {"edge_fusion": True}, "requires": ["edge_fusion"]},
]

RUN_KEYS = {"name", "profile", "rate", "duration", "warmup", "stream_kwargs", "size", "server_env", "requires",
            "timeline", "rate_steps", "role"}


def sdk_takes(names: list[str]) -> Optional[str]:
    """None when AsyncStream takes every keyword in ``names``, else which it lacks."""
    import inspect

    from silica_client.stream import AsyncStream

    params = inspect.signature(AsyncStream.__init__).parameters
    missing = [n for n in names if n not in params]
    return f"AsyncStream does not take {missing} yet" if missing else None


def build_runs(a) -> tuple[list[dict], list[dict]]:
    base = {"profile": a.profile or "wifi-poor", "rate": a.rate, "duration": a.duration, "warmup": a.warmup,
            "stream_kwargs": json.loads(a.stream_kwargs), "size": a.size, "server_env": {}}
    specs: list[dict] = []
    explicit = bool(a.run or a.runs)
    for path in a.runs or []:
        doc = json.loads(Path(path).read_text())
        specs += doc["runs"] if isinstance(doc, dict) else doc
    for item in a.run or []:
        name, _, text = item.partition("=")
        spec = json.loads(text) if text.strip() else {}
        specs.append({"name": name.strip(), **spec})
    if not explicit:
        named = link_uplink.RUNS if a.set == "uplink" else DEFAULT_RUNS
        specs = [{"name": a.profile, "profile": a.profile}] if a.profile else [dict(r) for r in named]
    runs, skipped = [], []
    for i, spec in enumerate(specs):
        unknown = set(spec) - RUN_KEYS
        if unknown:
            raise SystemExit(f"run {spec.get('name', i)}: unknown keys {sorted(unknown)} (known: {sorted(RUN_KEYS)})")
        run = {**base, **spec}
        if not explicit:  # --stream-kwargs applies over the default set's own
            run["stream_kwargs"] = {**spec.get("stream_kwargs", {}), **base["stream_kwargs"]}
        run.setdefault("name", f"run{i}")
        run["profile_obj"] = Profile.parse(run["profile"])
        need = sdk_takes(run.get("requires") or [])
        if need and not explicit:
            skipped.append({"name": run["name"], "reason": need, "stream_kwargs": run["stream_kwargs"]})
            continue
        frames_kw = link_robot.default_stream_kwargs([921.0, 921.0, 642.0, 359.0])  # the D435 frames'
        try:
            link_robot.check_stream_kwargs({**frames_kw, **run["stream_kwargs"]})
        except TypeError as exc:  # fail loudly, before a link is built
            raise SystemExit(f"run {run['name']!r}: {exc}")
        runs.append(run)
    return runs, skipped


def sdk_identity() -> dict:
    """Which SDK the figures are for: the commit, whether the SDK's files differ from it, and
    AsyncStream's defaults of the link options."""
    import inspect

    from silica_client.stream import AsyncStream

    params = inspect.signature(AsyncStream.__init__).parameters
    names = ("uplink", "max_in_flight", "depth_encoding", "image_encoding", "jpeg_quality", "image_size",
             "edge_fusion")
    git = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True)
    dirty = subprocess.run(["git", "status", "--porcelain", "clients/silica_client", "protocol/silica_protocol/wire"], cwd=REPO,
                           capture_output=True, text=True)
    return {"commit": git.stdout.strip() or None, "sdk_files_modified": bool(dirty.stdout.strip()),
            "async_stream_defaults": {n: params[n].default for n in names if n in params}}


def proc_cpu_s(pid: int) -> Optional[float]:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def robot_cmd(url: str, extra: list[str]) -> list[str]:
    return [sys.executable, "-m", "silica_harness.link_robot", "--url", url, *extra]


class Served:
    """One link with ``silica serve`` inside its service namespace, ready (checked from the robot's)."""

    def __init__(self, prof: Profile, server_env: dict, a, log_dir: Path, stack: contextlib.ExitStack):
        self.prof = prof
        self.link = stack.enter_context(Link(prof, seed=a.seed))
        self.info = self.link.info()
        self.url = f"http://{self.link.server_addr}:{PORT}"
        env = {k: v for k, v in os.environ.items() if k != "SILICA_MODEL"}
        env.update(SILICA_ACCESS_LOG="false", SILICA_LOG_LEVEL="warning")
        env.update({k: str(v) for k, v in server_env.items()})
        self.log_path = log_dir / f"serve-{self.link.tag}-{prof.name}.log"
        serve = [str(Path(sys.executable).parent / "silica"), "serve", "--host", self.link.server_addr,
                 "--port", str(PORT)]
        self.t0 = time.monotonic()
        with open(self.log_path, "wb") as log:
            self.srv = self.link.popen("server", serve, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
        stack.callback(self.link.stop, self.srv, 20)

    def wait_ready(self, timeout: float) -> None:
        ready = self.link.run("robot", robot_cmd(self.url, ["--ready-only", "--wait-ready", str(timeout)]),
                              cwd=REPO, timeout=timeout + 30)
        if ready.returncode != 0 or self.srv.poll() is not None:
            raise SystemExit(f"the service in {self.link.ns['server']} did not get ready: {ready.stderr[-2000:]}\n"
                             f"{self.log_path.read_text(errors='replace')[-3000:]}")
        print(f"[{self.prof.name}] {self.prof.describe()}: service ready after {time.monotonic() - self.t0:.1f} s "
              f"(TCP {self.info['tcp_cc']})", flush=True)

    def _robot(self, run: dict, extra: list[str]) -> tuple[subprocess.CompletedProcess, list[dict]]:
        """The link robot, to its end; ``rate_steps`` ([[seconds into the window, Mbit/s], ...]) change both
        directions' caps (``tc qdisc change``) at those times after the robot says its window started."""
        link, steps = self.link, []
        plan = [(float(t), None if v is None else float(v)) for t, v in run.get("rate_steps") or []]
        p = link.popen("robot", robot_cmd(self.url, extra), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                       text=True)
        err: list[str] = []
        reader = threading.Thread(target=lambda: err.append(p.stderr.read()), daemon=True)
        reader.start()
        out = []
        for line in p.stdout:
            out.append(line)
            if line.startswith(link_robot.START_PREFIX) and plan:
                t0 = float(line[len(link_robot.START_PREFIX):])
                for at, mbit in plan:
                    time.sleep(max(0.0, t0 + at - time.time()))
                    link.set_rate("both", mbit)
                    steps.append({"t": time.time(), "at_s": at, "mbit_s": mbit})
        p.wait(timeout=run["warmup"] + run["duration"] + 180)
        reader.join(10)
        return subprocess.CompletedProcess(p.args, p.returncode, "".join(out), "".join(err)), steps

    def run(self, run: dict) -> dict:
        link, prof = self.link, self.prof
        extra = ["--rate", str(run["rate"]), "--duration", str(run["duration"]), "--warmup", str(run["warmup"]),
                 "--stream-kwargs", json.dumps(run["stream_kwargs"]), "--iface", link.dev["robot"]]
        if run.get("size"):
            extra += ["--size", str(run["size"])]
        if run.get("timeline") or run.get("rate_steps"):
            extra.append("--timeline")
        relay0, srv_cpu0, load0 = link.relay_stats(), proc_cpu_s(self.srv.pid), os.getloadavg()
        relay_cpu0 = proc_cpu_s(link.relay_pid) if link.relay_pid else None
        r, steps = self._robot(run, extra)
        relay1, srv_cpu1 = link.relay_stats(), proc_cpu_s(self.srv.pid)
        relay_cpu1 = proc_cpu_s(link.relay_pid) if link.relay_pid else None
        lines = [ln for ln in r.stdout.splitlines() if ln.startswith(link_robot.RESULT_PREFIX)]
        if r.returncode != 0 or not lines:
            raise SystemExit(f"run {run['name']!r} failed (exit {r.returncode}):\n{r.stderr[-4000:]}")
        doc = json.loads(lines[-1][len(link_robot.RESULT_PREFIX):])
        doc.pop("server_config", None)
        res = {"name": run["name"], "profile": prof.name, "link": self.info, "rate": run["rate"],
               "duration": run["duration"], "size": run.get("size"), "server_env": run.get("server_env") or {},
               "command": shlex.join(link.argv("robot", robot_cmd(self.url, extra))),
               "load_average_before": load0, **doc}
        if run.get("role"):
            res["role"] = run["role"]
        if steps:
            res["rate_steps"] = steps
        if relay0 is not None:
            res["relay"] = {d: {k: relay1[d][k] - relay0[d][k] for k in relay1[d] if k not in ("max_frame", "queued")}
                            | {"max_frame": relay1[d]["max_frame"]} for d in ("up", "down")}
        span = doc["duration_s"] + run["warmup"]  # the robot's whole streaming time, roughly
        if srv_cpu0 is not None and srv_cpu1 is not None:
            cpu = srv_cpu1 - srv_cpu0
            res["server_cpu"] = {"seconds": cpu, "cores": cpu / span,
                                 "ms_per_result": 1000 * cpu / doc["results"] if doc["results"] else None}
        if relay_cpu0 is not None and relay_cpu1 is not None:  # the link's own CPU: it shares the machine
            res["relay"]["cpu_seconds"] = relay_cpu1 - relay_cpu0
            res["relay"]["cpu_cores"] = (relay_cpu1 - relay_cpu0) / span
        res["derived"] = derived(res, prof)
        return res


def derived(res: dict, prof: Profile) -> dict:
    """The issue's reference: one frame's upload time (its message at the uplink cap, TCP/IP/Ethernet
    overhead 1514/1448, plus the one-way delay) + the service time (server total p50)."""
    frame = res["frame_message_bytes"].get("p50")
    srv = res["breakdown_ms"]["server_total"].get("p50")
    d: dict = {}
    if frame is not None and prof.up_mbit:
        d["upload_one_frame_ms"] = frame * 8 * 1514 / 1448 / (prof.up_mbit * 1e6) * 1000 + prof.delay_ms
    if srv is not None:
        d["service_ms"] = srv
    if "upload_one_frame_ms" in d and "service_ms" in d:
        d["upload_plus_service_ms"] = d["upload_one_frame_ms"] + d["service_ms"]
        if res["age_ms"].get("p50") is not None:
            d["age_p50_over_upload_plus_service"] = res["age_ms"]["p50"] / d["upload_plus_service_ms"]
    net = res.get("net") or {}
    if net.get("up_bytes_per_result") is not None:
        d["link_bytes_per_result_both_ways"] = net["up_bytes_per_result"] + net["down_bytes_per_result"]
    return d


def aims(runs: list[dict]) -> list[dict]:
    """Issue #14's Aims, evaluated on the runs made (an aim with no fitting run says so)."""
    out = []
    a1 = [r for r in runs if r["profile"] == "wifi-poor" and r["rate"] == 15 and "age_p50_over_upload_plus_service"
          in r["derived"]]
    for r in a1:
        d = r["derived"]
        out.append({"aim": "wifi-poor, 1280x720 RGB-D at 15/s: age p50 <= 1.3 x (one frame's upload + service time)",
                    "run": label(r), "measured": f"{r['age_ms']['p50']:.0f} ms",
                    "bound": f"{1.3 * d['upload_plus_service_ms']:.0f} ms (1.3 x ({d['upload_one_frame_ms']:.0f} + "
                             f"{d['service_ms']:.0f}))",
                    "ratio": d["age_p50_over_upload_plus_service"], "met": d["age_p50_over_upload_plus_service"] <= 1.3})
    if not a1:
        out.append({"aim": "wifi-poor at 15/s: age p50 <= 1.3 x (upload + service)", "run": None,
                    "measured": "no wifi-poor 15/s run", "met": None})
    a2 = [r for r in runs if r["link"]["profile"].get("up_mbit") == 5.0 and r["stream_kwargs"].get("edge_fusion")]
    for r in a2:
        both = r["derived"].get("link_bytes_per_result_both_ways")
        out.append({"aim": "edge fusion at 5 Mbit/s: >= 6 results/s and <= 60 KB per frame both ways",
                    "run": label(r), "measured": f"{r['results_per_s']:.2f} results/s, {both / 1000:.1f} KB",
                    "bound": ">= 6 /s, <= 60 KB", "met": r["results_per_s"] >= 6 and both <= 60_000})
    if not a2:
        out.append({"aim": "edge fusion at 5 Mbit/s: >= 6 results/s and <= 60 KB per frame both ways", "run": None,
                    "measured": "no run with edge_fusion at 5 Mbit/s up",
                    "met": None})
    def same(r: dict) -> tuple:  # the same options in the same round (interleaved runs share the load)
        return json.dumps(r["stream_kwargs"], sort_keys=True), r["rate"], r.get("size"), r.get("round", 0)

    base = {same(r): r for r in runs if r["profile"] == "loopback"}
    ratios: dict[str, list[float]] = {}
    for r in runs:
        b = base.get(same(r)) if r["profile"] == "wifi-good" else None
        if b is None or not b["results_per_s"]:
            continue
        ratio = r["results_per_s"] / b["results_per_s"]
        ratios.setdefault(f"{r['name']} vs {b['name']}", []).append(ratio)
        out.append({"aim": "wifi-good: results/s within 10 % of loopback", "run": f"{label(r)} vs {label(b)}",
                    "measured": f"{r['results_per_s']:.2f} vs {b['results_per_s']:.2f} results/s ({ratio:.2f}x)",
                    "bound": ">= 0.90x", "ratio": ratio, "met": ratio >= 0.9})
    for pair, rs in ratios.items():
        if len(rs) > 1:
            med = float(statistics.median(rs))
            out.append({"aim": "wifi-good: results/s within 10 % of loopback (median of the rounds)", "run": pair,
                        "measured": f"{med:.2f}x (rounds: {', '.join(f'{x:.2f}' for x in rs)})",
                        "bound": ">= 0.90x", "ratio": med, "met": med >= 0.9})
    if not ratios:
        out.append({"aim": "wifi-good: results/s within 10 % of loopback", "run": None,
                    "measured": "no wifi-good run with a loopback run of the same options", "met": None})
    return out


def label(r: dict) -> str:
    return r["name"] + (f" #{r['round'] + 1}" if r.get("rounds", 1) > 1 else "")


def _ms(v) -> str:
    return "-" if v is None else f"{v / 1000:.2f} s" if v >= 1000 else f"{v:.0f} ms"


def _kb(v) -> str:
    return "-" if v is None else f"{v / 1000:.0f}"


def one_line(r: dict) -> str:
    b = r["breakdown_ms"]
    return (f"  {label(r):<32} {r['results_per_s']:5.2f} results/s  age p50 {_ms(r['age_ms'].get('p50'))} "
            f"p99 {_ms(r['age_ms'].get('p99'))}  encode {_ms(b['client_encode'].get('mean'))} "
            f"net {_ms(b['network'].get('mean'))} server {_ms(b['server_total'].get('mean'))}  "
            f"up {_kb((r.get('net') or {}).get('up_bytes_per_result'))} KB/result  "
            f"dropped {r['counts'].get('dropped', 0)} superseded {r['counts'].get('superseded', 0)}  "
            f"load {r['load_average'][0]:.1f}")


def table(doc: dict) -> str:
    head = ("| run | link | offered /s | results/s | age p50 | age p99 | outbox wait | client encode | "
            "network + buffers | server total (queue / compute) | client decode (+ fusion) | up KB / result | "
            "down KB / result | frame message KB | client CPU ms / frame | dropped (client) | "
            "superseded (server) | results by rung: full / lean depth / model image / edge | "
            "CPU cores: client / service / relay | load avg |")
    sdk = doc.get("sdk") or {}
    rounds = max((r.get("rounds", 1) for r in doc["runs"]), default=1)
    defaults = ", ".join(f"{k}={v!r}" for k, v in (sdk.get("async_stream_defaults") or {}).items())
    host = doc["host"]
    lines = [f"`{doc['command']}`: {doc['frames']}; SDK at {sdk.get('commit')}"
             f"{' (SDK files modified)' if sdk.get('sdk_files_modified') else ''}, AsyncStream defaults {defaults}; "
             f"{host['cpus']} CPUs, load average {host['load_average_start'][0]:.1f} at the start, "
             f"{host['load_average_end'][0]:.1f} at the end. Breakdown columns are means (they add up to the "
             "mean age), ages are percentiles" + (f"; {rounds} rounds: each figure is the median of the rounds, "
                                                  "results/s also per round" if rounds > 1 else "") + ".",
             "", head, "|" + "---|" * (head.count("|") - 1)]
    by_name: dict[str, list[dict]] = {}
    for r in doc["runs"]:
        by_name.setdefault(r["name"], []).append(r)
    for name, rs in by_name.items():  # one row per run: with --repeat, the median of its rounds

        def med(get):
            vals = [v for v in (get(r) for r in rs) if v is not None]
            return float(statistics.median(vals)) if vals else None

        def m(key):
            return med(lambda r: r["breakdown_ms"][key].get("mean"))

        c = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
        r0 = rs[0]
        rps = med(lambda r: r["results_per_s"])
        per_round = ", ".join(f"{r['results_per_s']:.2f}" for r in rs)
        rps_txt = f"{rps:.2f}" + (f" ({per_round})" if len(rs) > 1 else "")
        server = f"{_ms(m('server_total'))} ({_ms(m('server_queue'))} / {_ms(m('server_compute'))})"
        cpu = med(lambda r: r["cpu"].get("ms_per_sent_frame"))
        cores = (f"{c(med(lambda r: r['cpu'].get('cores')))} / "
                 f"{c(med(lambda r: (r.get('server_cpu') or {}).get('cores')))} / "
                 f"{c(med(lambda r: (r.get('relay') or {}).get('cpu_cores')))}")
        fusion = m("client_fusion") if any(r["breakdown_ms"]["client_fusion"].get("n") for r in rs) else None
        client_dec = _ms(m("client_decode")) + (f" (+ {_ms(fusion)})" if fusion is not None else "")
        loads = [x for r in rs for x in (r["load_average_before"][0], r["load_average"][0])]
        net = lambda k: med(lambda r: (r.get("net") or {}).get(k))  # noqa: E731
        count = lambda k: med(lambda r: r["counts"].get(k, 0))  # noqa: E731
        rungs = " / ".join(f"{count('modes.' + m):g}" for m in ("full", "lean_depth", "model_image", "edge_fusion")) \
            if any("modes.full" in r["counts"] for r in rs) else "-"
        lines.append(
            f"| {name} | {r0['link']['describe']} | {r0['rate']:g} | {rps_txt} | "
            f"{_ms(med(lambda r: r['age_ms'].get('p50')))} | {_ms(med(lambda r: r['age_ms'].get('p99')))} | "
            f"{_ms(m('outbox_wait'))} | {_ms(m('client_encode'))} | {_ms(m('network'))} | {server} | {client_dec} | "
            f"{_kb(net('up_bytes_per_result'))} | {_kb(net('down_bytes_per_result'))} | "
            f"{_kb(med(lambda r: r['frame_message_bytes'].get('p50')))} | {'-' if cpu is None else f'{cpu:.0f}'} | "
            f"{count('dropped'):g} | {count('superseded'):g} | {rungs} | {cores} | {min(loads):.1f}-{max(loads):.1f} |")
    lines += ["", "| aim | run | measured | bound | met |", "|---|---|---|---|---|"]
    for x in doc["aims"]:
        met = {True: "yes", False: "**no**", None: "not measured"}[x["met"]]
        lines.append(f"| {x['aim']} | {x['run'] or '-'} | {x['measured']} | {x.get('bound', '-')} | {met} |")
    if doc.get("skipped"):
        lines += ["", "Skipped: " + "; ".join(f"{s['name']} ({s['reason']})" for s in doc["skipped"])]
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", default=None, help="one run on this link (a name or up=..,down=..,delay=..,loss=..); "
                                                    "default: the default run set")
    ap.add_argument("--set", choices=["default", "uplink"], default="default",
                    help="the named run set: issue 14's (default) or the adaptive uplink's (bench/link_uplink.py: "
                         "--repeat 2 and its own --out / --table / plot unless given; about 8 minutes)")
    ap.add_argument("--rate", type=float, default=10.0, help="frames offered per second (default 10)")
    ap.add_argument("--duration", type=float, default=30.0, help="measured window per run, s (default 30)")
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds streamed before each window (default 3)")
    ap.add_argument("--stream-kwargs", default="{}", help="JSON passed to AsyncStream(...)")
    ap.add_argument("--size", default=None, help="downscale the frames to WxH (default: 1280x720 as captured)")
    ap.add_argument("--run", action="append", help="NAME=JSON run spec (repeatable)")
    ap.add_argument("--runs", action="append", help="a JSON file: a list of run specs, or {\"runs\": [...]}")
    ap.add_argument("--repeat", type=int, default=None, help="rounds: every run once per round, interleaved "
                                                              "(default 1, --set uplink 2)")
    ap.add_argument("--seed", type=int, default=1, help="the relay's loss RNG seed")
    ap.add_argument("--ready-timeout", type=float, default=300.0)
    ap.add_argument("--out", type=Path, default=None, help="default bench/results/link.json (link_uplink.json)")
    ap.add_argument("--table", default=None, help="write the Markdown table here ('-' = stdout)")
    ap.add_argument("--plot", type=Path, default=None, help="the step run's picture (--set uplink: "
                                                            "bench/results/link_uplink_step.png)")
    a = ap.parse_args()
    results_dir = REPO / "bench" / "results"
    if a.set == "uplink":
        a.repeat = 2 if a.repeat is None else a.repeat
        a.out = a.out or results_dir / "link_uplink.json"
        a.table = a.table or str(results_dir / "link_uplink.md")
        a.plot = a.plot or results_dir / "link_uplink_step.png"
    a.repeat = a.repeat or 1
    a.out = a.out or results_dir / "link.json"

    reason = unavailable_reason()
    if reason:
        print(f"bench/link.py needs network namespaces: {reason}", file=sys.stderr)
        return 2
    runs, skipped = build_runs(a)
    removed = cleanup_stale()
    if removed:
        print(f"removed stale namespaces: {removed}", flush=True)
    def key(r: dict) -> tuple:
        return r["profile_obj"], json.dumps(r["server_env"], sort_keys=True)

    log_dir = Path(tempfile.mkdtemp(prefix="silica_link_"))
    t0 = time.time()
    load0 = os.getloadavg()
    results = []
    with contextlib.ExitStack() as stack:  # every link and its service up at once (idle ones cost no CPU)
        served: dict[tuple, Served] = {}
        for r in runs:
            if key(r) not in served:
                served[key(r)] = Served(r["profile_obj"], r["server_env"], a, log_dir, stack)
        for sv in served.values():
            sv.wait_ready(a.ready_timeout)
        for rnd in range(a.repeat):  # rounds: each run once per round, in order (interleaved under drifting load)
            for r in runs:
                res = served[key(r)].run(r)
                res["round"], res["rounds"] = rnd, a.repeat
                results.append(res)
                print(one_line(res), flush=True)
    doc = {"command": shlex.join(["python", *sys.argv]), "started": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t0)),
           "wall_s": time.time() - t0, "host": {"cpus": os.cpu_count(), "kernel": platform.release(),
                                               "load_average_start": load0, "load_average_end": os.getloadavg()},
           "frames": "ClearGrasp D435 glass_gt 080 + 130 (alternating), RGB uint8 + depth uint16 mm arrays to send()",
           "sdk": sdk_identity(), "runs": results, "skipped": skipped}
    doc["aims"] = link_uplink.aims(results) if a.set == "uplink" else aims(results)
    steps = [r for r in results if r.get("role") == "step"]
    if steps:
        doc["follow"] = [{"name": r["name"], "round": r["round"], **link_uplink.follow(r)} for r in steps]
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {a.out} (server logs in {log_dir})", flush=True)
    if a.plot and steps:
        link_uplink.plot(steps[-1], a.plot)
        print(f"wrote {a.plot}")
    if a.table:
        text = table(doc)
        if a.table == "-":
            sys.stdout.write(text)
        else:
            Path(a.table).write_text(text)
            print(f"wrote {a.table}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
