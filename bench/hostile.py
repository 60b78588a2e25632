"""Issue 26's hostile inputs against a real replica, before and after, side by side in one run; the decode
budget per format at its limits; and the corpus soak (not in CI: a few minutes on 2 cores).

    python bench/hostile.py                          # this checkout only
    python bench/hostile.py --baseline-ref a8725c6   # + the same attacks on that commit's code, same machine

For each attack: the answer, the seconds it took and the replica's RSS growth at its peak (sampled every
2 ms), and what the attack says about the service (sessions ready under the cap, pixels counted, answers
received, log lines). The baseline is that commit's tree (``git archive``) run by this venv, first on the
``PYTHONPATH``. Then ``codecs`` is timed at the decode budget's limits (docs/service.md, "the decode budget"),
and ``silica_harness.corpus_soak`` runs the whole corpus ``--soak-rounds`` times against one replica.
Writes ``bench/results/hostile.json`` (or ``--out``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import orjson

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "harness"))

from silica_harness import bombs, corpus, corpus_soak  # noqa: E402
from silica_harness.cluster import Cluster  # noqa: E402
from silica_harness.corpus import http_head  # noqa: E402
from silica_harness.overload import RssPeak  # noqa: E402
from silica_harness.rawhttp import exchange, parse_responses  # noqa: E402


def _timed(pid, fn):
    t0 = time.perf_counter()
    with RssPeak(pid) as peak:
        out = fn()
    return {"s": round(time.perf_counter() - t0, 3), "rss_peak_mb": peak.grew_mb, **out}


def _post(url, files, data=None, timeout=120):
    r = httpx.post(url + "/v1/predict", files=files, data=data or {}, timeout=timeout)
    try:
        code = r.json().get("error", {}).get("code")
    except Exception:  # noqa: BLE001
        code = None
    return {"status": r.status_code, "code": code}


def _ws(url, config, then=None, headers=None, query=""):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    try:
        with connect(url.replace("http", "ws") + "/v1/stream" + query, max_size=None, additional_headers=headers or {},
                     open_timeout=30) as ws:
            ws.send(config)
            first = orjson.loads(ws.recv(30))
            if then is None or first["type"] != "ready":
                return {"first": first["type"] if first["type"] == "ready" else first["error"]["code"]}
            t0 = time.perf_counter()
            ws.send(then)
            reply = ws.recv(60)
            return {"reply": "result" if isinstance(reply, bytes) else orjson.loads(reply).get("error", {}).get("code"),
                    "reply_s": round(time.perf_counter() - t0, 3)}
    except InvalidStatus as exc:
        return {"handshake": exc.response.status_code}


async def _flood(url, n):
    from websockets.asyncio.client import connect

    sockets = await asyncio.gather(*(connect(url.replace("http", "ws") + "/v1/stream", open_timeout=60)
                                     for _ in range(n)))
    try:
        await asyncio.gather(*(ws.send('{"outputs": ["mask"]}') for ws in sockets), return_exceptions=True)
        firsts = [orjson.loads(m) for m in await asyncio.gather(*(ws.recv() for ws in sockets))]
    finally:
        await asyncio.gather(*(ws.close() for ws in sockets), return_exceptions=True)
    return {"ready": sum(m["type"] == "ready" for m in firsts),
            "too_many_streams": sum(m.get("error", {}).get("code") == "too_many_streams" for m in firsts)}


def _churn(url, n):
    from websockets.sync.client import connect

    for i in range(n):
        ws = connect(url.replace("http", "ws") + "/v1/stream", max_size=None)
        ws.send('{"outputs": ["mask"], "deadline_ms": 30000}')
        ws.recv(30)
        ws.send(corpus.frame(corpus.png(), seq=i))
        time.sleep((i % 6) * 0.1)  # close within 0.6 s, as the attacker did
        if i % 2:
            ws.close()
        else:
            ws.socket.shutdown(socket.SHUT_RDWR)
            ws.socket.close()
    time.sleep(3)
    return {"pixels_in_flight_after": corpus_soak.metric(url, "silica_pixels_in_flight")}


def _big_depth_frames(url, n, image_side=500, depth_side=4000):
    from PIL import Image

    image = corpus._save(Image.new("RGB", (image_side, image_side), (90, 120, 150)), "PNG")
    depth = bombs_depth_png(depth_side)
    out = []
    threads = [threading.Thread(target=lambda: out.append(_post(url, {"image": ("a.png", image, "image/png"),
                                                                       "depth": ("d.png", depth, "image/png")},
                                                                {"outputs": "mask,fused_depth"}, timeout=600)))
               for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return {"statuses": sorted(o["status"] for o in out),
            "pixels_in_flight_max": corpus_soak.metric(url, "silica_pixels_in_flight_max")}


def bombs_depth_png(side):
    import zlib

    row = b"\x00" + (1500).to_bytes(2, "big") * side
    return corpus.png_raw(side, side, zlib.compress(row * side, 6), bit_depth=16)


def _scan_bombs_and_a_tiny_predict(url):
    bomb = {"image": ("a.jpg", bombs.progressive_scan_bomb(4000, 1500), "image/jpeg")}
    out = {}
    threads = [threading.Thread(target=lambda k=k: out.__setitem__(k, _post(url, bomb, {"timeout_ms": "3000"})))
               for k in ("bomb1", "bomb2")]
    for t in threads:
        t.start()
    time.sleep(0.3)
    t0 = time.perf_counter()
    out["tiny"] = _post(url, {"image": ("a.png", corpus.png(), "image/png")})
    out["tiny_s"] = round(time.perf_counter() - t0, 3)
    for t in threads:
        t.join()
    return out


def attacks(node) -> dict:
    url, pid, port = node.url, node.proc.pid, node.port
    png = corpus.png()
    results = {}
    run = lambda name, fn: results.__setitem__(name, _timed(pid, fn))  # noqa: E731
    with httpx.Client() as c:  # warm
        for _ in range(3):
            c.post(url + "/v1/predict", files={"image": ("a.png", png, "image/png")}, timeout=60)
    run("1_jxl_16_frames_2000px", lambda: _post(url, {"image": ("a.png", png, "image/png"),
                                                     "depth": ("d.jxl", bombs.jxl_frames(16, 2000), "x")}))
    run("2_jxlp_split_7000px", lambda: _post(url, {"image": ("a.png", png, "image/png"),
                                                  "depth": ("d.jxl", bombs.jxl_split_container(7000, 2), "x")}))
    run("3_ws_blob_table_300x1MB", lambda: _ws(url, '{"outputs": ["mask"], "deadline_ms": 30000}',
                                               bombs.overlapping_blob_frame(png, copies=300)))
    run("4_two_scan_bombs_1500_scans_then_a_tiny_predict", lambda: _scan_bombs_and_a_tiny_predict(url))
    run("5_90_sockets_then_configs_cap_64", lambda: asyncio.run(_flood(url, 90)))
    run("6_six_500px_images_with_4000px_depth", lambda: _big_depth_frames(url, 6))
    run("7_200_sessions_send_a_frame_and_leave", lambda: _churn(url, 200))
    run("8_pipelined_valid_then_malformed_httptools",
        lambda: {"answers": [s for s, _, _ in parse_responses(exchange(
            port, http_head("GET", "/healthz") + b"THIS IS NOT HTTP\r\n\r\n", timeout=10).raw)]})
    run("9a_jpeg_cut_at_5pct_eoi_appended",
        lambda: _post(url, {"image": ("a.jpg", bombs.jpeg_cut_with_eoi(), "image/jpeg")}))
    run("9b_jpeg_64x48_header_says_3000x3000",
        lambda: _post(url, {"image": ("a.jpg", bombs.jpeg_header_lies(), "image/jpeg")}))
    run("10_focal_1e-308_points", lambda: _post(url, {"image": ("a.png", png, "image/png"),
                                                      "depth": ("d.png", corpus.depth_png16(), "image/png")},
                                                {"intrinsics": "1e-308,1e-308,32,24", "outputs": "points"}))
    secret = "s3cr3t-bench-key"
    run("11_api_key_in_query_logged", lambda: {
        "status": httpx.post(url + f"/v1/predict?api_key={secret}", files={"image": ("a.png", png, "image/png")},
                             timeout=30).status_code,
        "stream": _ws(url, '{"outputs": ["mask"]}', query=f"?api_key={secret}"),
        "key_in_log": (time.sleep(0.5), secret in node.log())[1]})
    run("12_stream_from_origin_evil", lambda: _ws(url, '{"outputs": ["mask"]}', headers={"Origin": "http://evil.example"}))
    run("14_deadline_ms_true", lambda: _ws(url, '{"outputs": ["mask"], "deadline_ms": true}'))
    run("14_depth_scale_fullwidth_digits", lambda: _post(url, {"image": ("a.png", png, "image/png"),
                                                               "depth": ("d.png", corpus.depth_png16(), "image/png")},
                                                         {"depth_scale": "\uff11\uff10\uff10\uff10"}))
    run("15_head_healthz", lambda: {"status": httpx.head(url + "/healthz").status_code})
    run("15_redirect_with_host_evil", lambda: {"location": httpx.get(url + "/v1/info/", headers={"Host": "evil.example"},
                                                                   follow_redirects=False).headers.get("location")})
    return results


def _replica(env, pythonpath=None):
    env = dict(env)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    return Cluster(replicas=1, with_nginx=False, env=env)


def decode_budget() -> dict:
    """Seconds each decoder takes at the budget's limits, in this process (best of 2)."""
    import io

    from PIL import Image

    from silica_protocol.wire import codecs

    side = 6324  # 40.0 Mpx, SILICA_MAX_PIXELS
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (side // 4, side // 4, 3), dtype=np.uint8)
    photo = np.asarray(Image.fromarray(noise).resize((side, side), Image.BILINEAR))
    out = {}

    def best(fn):
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return round(min(times), 3)

    img = Image.fromarray(photo)
    jpg, prog = corpus._save(img, "JPEG", quality=90), corpus._save(img, "JPEG", quality=90, progressive=True)
    out["jpeg_40mpx_baseline"] = {"bytes": len(jpg), "s": best(lambda: codecs.decode_image(jpg))}
    out["jpeg_40mpx_progressive_10_scans"] = {"bytes": len(prog), "s": best(lambda: codecs.decode_image(prog))}
    # the most scans accepted, each a pass over the whole image (Pillow decodes them all, as a decoder that
    # does not stop at the inconsistent progression would: the cost the scan limit bounds)
    many = bombs.progressive_scan_bomb(side, codecs.MAX_JPEG_SCANS)
    out[f"jpeg_40mpx_flat_{codecs.MAX_JPEG_SCANS}_scans_all_decoded"] = {
        "bytes": len(many), "s": best(lambda: Image.open(io.BytesIO(many)).load())}
    pngb = corpus._save(img, "PNG", compress_level=1)
    out["png_40mpx_rgb"] = {"bytes": len(pngb), "s": best(lambda: codecs.decode_image(pngb))}
    webp = corpus._save(img, "WEBP", quality=80)
    out["webp_40mpx"] = {"bytes": len(webp), "s": best(lambda: codecs.decode_image(webp))}
    units = (np.asarray(Image.fromarray(photo[..., 0]).convert("L"), np.uint16) * 40 + 500)
    d_png = codecs.encode_units_png16(units)
    out["depth_png16_40mpx"] = {"bytes": len(d_png), "s": best(lambda: codecs.decode_units_png16(d_png))}
    d_jxl = codecs.encode_units_jxl(units)
    out["depth_jxl_40mpx_one_frame"] = {"bytes": len(d_jxl), "s": best(lambda: codecs.decode_units_jxl(d_jxl))}
    d_zst = codecs.encode_npy(units, compress=True, level=1)
    out["depth_u16zst_40mpx"] = {"bytes": len(d_zst), "s": best(lambda: codecs.decode_npy(d_zst))}
    frames = bombs.jxl_frames(16, 2000)
    out["refused_jxl_16_frames"] = {"bytes": len(frames), "s": best(lambda: _refused(codecs.decode_units_jxl, frames))}
    bomb = bombs.progressive_scan_bomb(4000, 1500)
    out["refused_jpeg_1500_scans"] = {"bytes": len(bomb), "s": best(lambda: _refused(codecs.decode_image, bomb))}
    return out


def _refused(fn, data):
    try:
        fn(data)
    except Exception as exc:  # noqa: BLE001
        return type(exc).__name__
    raise AssertionError("not refused")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline-ref", default=None, help="a commit whose code the same attacks run against first")
    p.add_argument("--soak-rounds", type=int, default=5)
    p.add_argument("--skip-budget", action="store_true")
    p.add_argument("--only-budget", action="store_true", help="the decode budget alone (printed, not written)")
    p.add_argument("--out", default=str(REPO / "bench" / "results" / "hostile.json"))
    args = p.parse_args(argv)
    if args.only_budget:
        print(json.dumps(decode_budget(), indent=1))
        return 0
    env = {**corpus_soak.SERVER_ENV, "SILICA_ACCESS_LOG": "true", "SILICA_LOG_LEVEL": "info",
           "SILICA_MAX_PIXELS_IN_FLIGHT": "40000000", "SILICA_CPU_WORKERS": "2", "SILICA_HTTP_PARSER": "httptools"}
    report = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
              "replica_env": env, "attacks": {}}
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    runs = [("after", head, None)]
    tmp = None
    if args.baseline_ref:
        tmp = tempfile.TemporaryDirectory(prefix="hostile-baseline-")
        archive = subprocess.run(["git", "-C", str(REPO), "archive", args.baseline_ref], capture_output=True,
                                 check=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp.name], input=archive, check=True)
        root = tmp.name
        runs.insert(0, ("before", args.baseline_ref, os.pathsep.join([root, f"{root}/protocol", f"{root}/clients"])))
    for label, ref, pythonpath in runs:
        print(f"--- {label} ({ref})", flush=True)
        with _replica(env, pythonpath) as c:
            node = c.nodes[0]
            res = attacks(node)
        report["attacks"][label] = {"ref": ref, **res}
        for name, r in res.items():
            print(f"{name:52s} {json.dumps(r)}", flush=True)
    if tmp is not None:
        tmp.cleanup()
    if not args.skip_budget:
        report["decode_budget"] = decode_budget()
        print(json.dumps(report["decode_budget"], indent=1), flush=True)
    with _replica(corpus_soak.SERVER_ENV) as c:
        node = c.nodes[0]
        report["soak"] = corpus_soak.run(node.url, node.port, node.proc.pid, rounds=args.soak_rounds, churn=40)
    print(json.dumps(report["soak"], indent=1))
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
