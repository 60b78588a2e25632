"""Run the built image and check it from outside the container (`make image-check`).

    .venv/bin/python scripts/check_image.py [--image localhost/silica:cpu] [--report FILE]

No Docker engine here, and `podman run` fails in this sandbox, so the image runs under
`buildah run --isolation chroot --network host`, with exactly the entrypoint and command its config
names, as the user its config names. Checked:

1. the image's config: user 10001:10001, entrypoint `silica`, command `serve`, port 8000/tcp exposed,
   a HEALTHCHECK on /readyz (kept because the image is written in the Docker format), SIGTERM as
   stop signal, the /models volume, the OCI labels (title, version, revision, created, licenses,
   base, torch variant);
2. its filesystem: no pip configuration or CA secret left in a layer, no build helper, no PIP_* in
   its environment, no nvidia-* package in /opt/venv;
3. the running service, over HTTP from this side: /readyz 200 after the warm-up, one real RGB-D frame
   (ClearGrasp D435, ../shared/data) predicted 200 with a fused depth that keeps the sensor outside
   glass and whose pixel counts add up, the demo page and its script;
4. the serving process runs as uid/gid 10001 (read from /proc, outside), and SIGTERM drains it: it
   exits 0.
The image's size is reported. Exit 0 when everything holds; every failure is named.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FRAME = "130"  # the ClearGrasp frame on which the embedded default finds glass (README, "A first request")


def shared_data() -> Path:
    return Path(os.environ.get("SILICA_SHARED_DATA") or REPO.parent / "shared" / "data")


def buildah(*args: str, check: bool = True) -> str:
    r = subprocess.run(["buildah", *args], capture_output=True, text=True)
    if check and r.returncode != 0:
        raise RuntimeError(f"buildah {' '.join(args)}: {r.stderr.strip()}")
    return r.stdout


class Checks:
    def __init__(self) -> None:
        self.failed: list[str] = []
        self.passed = 0

    def expect(self, ok: bool, what: str) -> bool:
        if ok:
            self.passed += 1
            print(f"check_image: ok: {what}")
        else:
            self.failed.append(what)
            print(f"check_image: FAILED: {what}", file=sys.stderr)
        return ok


def check_config(c: Checks, image: str) -> dict:
    info = json.loads(buildah("inspect", "--type", "image", image))
    cfg = (info.get("Docker") or {}).get("config") or {}
    labels = cfg.get("Labels") or {}
    c.expect(cfg.get("User") == "10001:10001", f"user is 10001:10001 (got {cfg.get('User')!r})")
    c.expect(cfg.get("Entrypoint") == ["silica"] and cfg.get("Cmd") == ["serve"],
             f"entrypoint silica, command serve (got {cfg.get('Entrypoint')} {cfg.get('Cmd')})")
    c.expect(list(cfg.get("ExposedPorts") or {}) == ["8000/tcp"], f"exposes 8000/tcp (got {cfg.get('ExposedPorts')})")
    hc = cfg.get("Healthcheck") or {}
    c.expect("/readyz" in " ".join(hc.get("Test") or []) and hc.get("Retries", 0) > 0,
             f"HEALTHCHECK probes /readyz (got {hc.get('Test')})")
    c.expect(cfg.get("StopSignal") == "SIGTERM", f"stop signal SIGTERM (got {cfg.get('StopSignal')})")
    c.expect("/models" in (cfg.get("Volumes") or {}), "/models is a volume")
    env = dict(e.split("=", 1) for e in cfg.get("Env") or [])
    c.expect(not [k for k in env if k.startswith("PIP_")], f"no PIP_* in the image's environment ({sorted(env)})")
    want = {"org.opencontainers.image.title": "silica", "org.opencontainers.image.licenses": "Apache-2.0",
            "ai.silica.torch-variant": "cpu"}
    c.expect(all(labels.get(k) == v for k, v in want.items()), f"labels {want}")
    present = ("version", "revision", "created", "base.name")
    c.expect(all(labels.get(f"org.opencontainers.image.{k}") for k in present),
             f"labels org.opencontainers.image.{{{','.join(present)}}} set: "
             + ", ".join(f"{k}={labels.get('org.opencontainers.image.' + k)!r}" for k in present))
    return cfg


def check_filesystem(c: Checks, root: Path) -> None:
    leftovers = [p for p in ("etc/pip.conf", "etc/xdg/pip", "root/.config/pip", "root/.pip", "home/silica/.config/pip",
                             "home/silica/.pip", "usr/local/lib/silica-build", "src") if (root / p).exists()]
    secrets = [str(p) for p in (root / "run/secrets").glob("*")] if (root / "run/secrets").is_dir() else []
    c.expect(not leftovers and not secrets, f"no pip configuration, secret or build helper in the image "
             f"(found {leftovers + secrets})")
    site = next((root / "opt/venv/lib").glob("python3*/site-packages"))
    nvidia = sorted(p.name for p in site.glob("nvidia*"))
    torch_dist = sorted(p.name for p in site.glob("torch-*.dist-info"))
    c.expect(not nvidia and len(torch_dist) == 1 and "+cu" not in torch_dist[0],
             f"no nvidia-* package in /opt/venv, one CPU torch {torch_dist} (found {nvidia})")


def descendants(pid: int) -> list[int]:
    """The processes under ``pid`` (its children, theirs, ...), read from /proc."""
    parents: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                parents[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
    out, frontier = [], [pid]
    while frontier:
        p = frontier.pop()
        kids = [k for k, v in parents.items() if v == p]
        out += kids
        frontier += kids
    return out


def serving_process(runner: int) -> tuple[int, dict[str, list[int]]] | None:
    """The `silica serve` process started under ``runner`` (buildah run), with its Uid/Gid lines."""
    for p in descendants(runner):
        try:
            argv = (Path(f"/proc/{p}/cmdline").read_bytes()).split(b"\0")
            status = Path(f"/proc/{p}/status").read_text()
        except OSError:
            continue
        # the entrypoint itself (python running the `silica` script), not buildah's chroot-exec wrapper
        if not argv[0].startswith(b"buildah") and argv[1:3] == [b"/opt/venv/bin/silica", b"serve"]:
            ids = {line.split(":")[0]: [int(x) for x in line.split()[1:]] for line in status.splitlines()
                   if line.startswith(("Uid:", "Gid:"))}
            return p, ids
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def check_service(c: Checks, base: str, runner: subprocess.Popen, report: dict) -> None:
    import httpx
    import numpy as np
    from PIL import Image

    from silica_client.results import PredictResult

    t0 = time.monotonic()
    while True:
        try:
            if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if runner.poll() is not None:
            c.expect(False, f"the container exited ({runner.returncode}) before it was ready")
            return
        if time.monotonic() - t0 > 300:
            c.expect(False, "ready within 300 s")
            return
        time.sleep(0.5)
    report["ready_s"] = round(time.monotonic() - t0, 1)
    c.expect(True, f"/readyz 200 after {report['ready_s']} s")

    data = shared_data()
    meta = json.loads((data / "manifest.json").read_text())["glass_gt"]
    frame = meta["frames"][FRAME]
    k = meta["intrinsics"]
    rgb = (data / frame["rgb"]).read_bytes()
    depth_png = (data / frame["depth_sensor"]).read_bytes()
    t1 = time.monotonic()
    r = httpx.post(f"{base}/v1/predict", timeout=120,
                   files={"image": ("rgb.jpg", rgb, "image/jpeg"), "depth": ("depth.png", depth_png, "image/png")},
                   data={"outputs": "mask,fused_depth", "intrinsics": f"{k['fx']},{k['fy']},{k['cx']},{k['cy']}"})
    report["predict_ms"] = round((time.monotonic() - t1) * 1000)
    if not c.expect(r.status_code == 200, f"RGB-D predict (ClearGrasp {FRAME}, 1280x720) 200 in {report['predict_ms']} ms "
                    f"(got {r.status_code} {r.text[:300] if r.status_code != 200 else ''})"):
        return
    res = PredictResult.from_json(r.content)
    doc = r.json()
    sensor = np.asarray(Image.open(io.BytesIO(depth_png)), dtype=np.float32) / frame["depth_scale"]
    fused, mask = res.fused_depth, res.mask
    valid = sensor > 0
    fusion = doc.get("fusion") or {}
    report.update(glass_fraction=doc.get("glass_fraction"), alignment=doc.get("alignment"), fusion=fusion)
    if not c.expect(fused is not None and fused.shape == sensor.shape and mask is not None,
                    f"a fused depth at the image's size (got {None if fused is None else fused.shape})"):
        return
    outside = valid & ~mask
    c.expect(bool(np.allclose(fused[outside], sensor[outside], atol=1e-3)),
             f"the fused depth keeps the sensor's {int(outside.sum())} readings outside the glass mask")
    finite = np.isfinite(fused) & (fused > 0)
    c.expect(fusion.get("kept", -1) + fusion.get("replaced", 0) + fusion.get("invalidated", 0) == int(valid.sum())
             and fusion.get("kept", 0) + fusion.get("replaced", 0) + fusion.get("filled", 0) == int(finite.sum()),
             f"the fusion counts add up ({fusion}; {int(valid.sum())} sensor readings, {int(finite.sum())} fused)")
    page = httpx.get(f"{base}/", timeout=10)
    c.expect(page.status_code == 200 and "SILICA" in page.text, f"the demo page / 200 (got {page.status_code})")
    js = httpx.get(f"{base}/static/app.js", timeout=10)
    c.expect(js.status_code == 200 and "v1/predict" in js.text, f"the demo's script 200 (got {js.status_code})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--image", default=os.environ.get("IMAGE", "localhost/silica:cpu"))
    ap.add_argument("--report", help="write the figures as JSON here")
    args = ap.parse_args()
    c = Checks()
    report: dict = {"image": args.image}

    try:
        manifest = json.loads(json.loads(buildah("inspect", "--type", "image", args.image))["Manifest"])
    except RuntimeError as e:
        sys.exit(f"check_image: no image {args.image} to check ({e}); build it first: make image")
    layers = [int(layer["size"]) for layer in manifest["layers"]]
    report.update(size_bytes=sum(layers), layer_bytes=layers)
    print(f"check_image: {args.image}: {sum(layers) / 1e9:.2f} GB uncompressed, layers "
          + " + ".join(f"{n / 1e6:.1f} MB" for n in layers))
    cfg = check_config(c, args.image)

    name = f"silica-check-{os.getpid()}"
    buildah("from", "--name", name, "--pull=never", args.image)
    runner = None
    try:
        root = Path(buildah("mount", name).strip())
        check_filesystem(c, root)
        port = free_port()
        base = f"http://127.0.0.1:{port}"
        command = (cfg.get("Entrypoint") or []) + (cfg.get("Cmd") or [])
        log = open(Path(os.environ.get("TMPDIR", "/tmp")) / f"{name}.log", "w+b")
        t0 = time.monotonic()
        runner = subprocess.Popen(
            ["buildah", "run", "--isolation", "chroot", "--network", "host",
             "--env", f"SILICA_PORT={port}", "--env", "SILICA_HOST=127.0.0.1", name, "--", *command],
            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        check_service(c, base, runner, report)
        found = serving_process(runner.pid)
        if c.expect(found is not None, "the serving process found under buildah run"):
            pid, ids = found
            c.expect(set(ids["Uid"]) == {10001} and set(ids["Gid"]) == {10001},
                     f"the serving process (pid {pid}) runs as uid/gid 10001 (Uid {ids['Uid']}, Gid {ids['Gid']})")
            os.kill(pid, signal.SIGTERM)
            t1 = time.monotonic()
            try:
                rc = runner.wait(timeout=60)
            except subprocess.TimeoutExpired:
                rc = None
            report["drain_s"] = round(time.monotonic() - t1, 1)
            c.expect(rc == 0, f"SIGTERM: drained and exited 0 in {report['drain_s']} s (exit {rc})")
        report["run_s"] = round(time.monotonic() - t0, 1)
        if c.failed:
            log.seek(0)
            print("check_image: the container's log (last 3000 bytes):\n" + log.read()[-3000:].decode(errors="replace"),
                  file=sys.stderr)
    finally:
        if runner is not None and runner.poll() is None:
            os.killpg(runner.pid, signal.SIGKILL)  # the session it was started in: only what this script started
            runner.wait()
        buildah("umount", name, check=False)
        buildah("rm", name, check=False)

    report.update(passed=c.passed, failed=c.failed)
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
    print(f"check_image: ready {report.get('ready_s')} s, predict {report.get('predict_ms')} ms, "
          f"size {report['size_bytes'] / 1e9:.2f} GB")
    total = c.passed + len(c.failed)
    print(f"check_image: {len(c.failed)} of {total} checks failed" if c.failed else f"check_image: all {total} checks hold")
    return 1 if c.failed else 0


if __name__ == "__main__":
    sys.exit(main())
