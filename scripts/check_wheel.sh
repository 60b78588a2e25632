#!/usr/bin/env bash
# The Docker image's steps without Docker: build the wheels, install them (not editable) into a fresh venv
# outside the checkout, start `silica serve` from another directory, and check that it answers one RGB-D
# request and the demo page. An editable install can hide what a plain `pip install .` lacks (packaged
# weights, static files, imports that only work next to the source tree); this does not.
#
#   bash scripts/check_wheel.sh            (run by .ci/run; about two minutes with a warm pip cache)
# Then the same for the robot's install: the silica-protocol and silica-client wheels alone, in another venv,
# with no torch. Each wheel is built by pip from its own pyproject.toml (protocol/, clients/, the top), out of
# a copy of what the Dockerfile copies: no staging script decides what a wheel holds.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
PYTHON="${PYTHON:-python3}"
PORT="${PORT:-18731}"
WORK="$(mktemp -d /tmp/silica-wheel.XXXXXX)"
SERVER_PID=""
cleanup() {
  if [ -n "$SERVER_PID" ]; then kill "$SERVER_PID" 2>/dev/null || true; wait "$SERVER_PID" 2>/dev/null || true; fi
  rm -rf "$WORK"
}
trap cleanup EXIT

echo "check_wheel: building the wheels from what the Dockerfile copies"
mkdir -p "$WORK/src"
cp -r "$ROOT/pyproject.toml" "$ROOT/constraints.txt" "$ROOT/README.md" "$ROOT/protocol" "$ROOT/silica_core" \
  "$ROOT/app" "$ROOT/clients" "$WORK/src/"
find "$WORK/src" \( -name __pycache__ -o -name '*.egg-info' -o -name build \) -prune -exec rm -rf {} +
"$PYTHON" -m pip wheel -q --no-deps -w "$WORK/dist" "$WORK/src/protocol" "$WORK/src/clients" "$WORK/src"
WHEEL="$(ls "$WORK"/dist/silica-0*.whl)"
PROTOCOL_WHEEL="$(ls "$WORK"/dist/silica_protocol-*.whl)"
CLIENT_WHEEL="$(ls "$WORK"/dist/silica_client-*.whl)"
# one distribution per import name: each wheel holds its own top-level packages and nothing else
"$PYTHON" - "$WHEEL" "$PROTOCOL_WHEEL" "$CLIENT_WHEEL" <<'EOF'
import sys
import zipfile

expected = [{"app", "silica_core"}, {"silica_protocol"}, {"silica_client"}]
for wheel, tops in zip(sys.argv[1:], expected):
    names = {n.split("/")[0] for n in zipfile.ZipFile(wheel).namelist()}
    names = {n for n in names if not n.endswith(".dist-info")}
    assert names == tops, f"{wheel} holds {sorted(names)}, not {sorted(tops)}"
EOF

echo "check_wheel: installing $(basename "$WHEEL") with the protocol and client wheels into a fresh venv"
"$PYTHON" -m venv "$WORK/venv"
"$WORK/venv/bin/pip" install -q --upgrade pip
bash "$ROOT/scripts/install-torch.sh" "$WORK/venv/bin/python"  # the CPU build, checked free of nvidia-*
"$WORK/venv/bin/pip" install -q -c "$ROOT/constraints.txt" "$PROTOCOL_WHEEL" "$CLIENT_WHEEL" "${WHEEL}[server,client]"
"$WORK/venv/bin/python" "$ROOT/scripts/check_no_cuda.py"

mkdir -p "$WORK/elsewhere"
cd "$WORK/elsewhere"  # nothing of the checkout is importable from here
if "$WORK/venv/bin/python" -c "import sys, silica_core, silica_protocol, silica_client as c
sys.exit(0 if any('$ROOT' in m.__file__ for m in (silica_core, silica_protocol, c)) else 1)"; then
  echo "check_wheel: a package was imported from the checkout, not from the wheels" >&2
  exit 1
fi
# the SDK installs under its own name; nothing generic like `clients` lands in site-packages
"$WORK/venv/bin/python" -c "import importlib.util as u, silica_client; assert u.find_spec('clients') is None, 'clients'"

echo "check_wheel: starting silica serve on port $PORT"
SILICA_PORT="$PORT" SILICA_ACCESS_LOG=false "$WORK/venv/bin/silica" serve > "$WORK/serve.log" 2>&1 &
SERVER_PID=$!

"$WORK/venv/bin/python" - "$PORT" "$SERVER_PID" <<'EOF'
import io
import os
import sys
import time

import httpx
import numpy as np
from PIL import Image

port, pid = int(sys.argv[1]), int(sys.argv[2])
base = f"http://127.0.0.1:{port}"
deadline = time.monotonic() + 240
while True:
    try:
        if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
            break
    except httpx.HTTPError:
        pass
    try:
        os.kill(pid, 0)
    except OSError:
        sys.exit("check_wheel: silica serve exited before it was ready")
    if time.monotonic() > deadline:
        sys.exit("check_wheel: not ready after 240 s")
    time.sleep(0.5)

# one RGB-D frame: a gradient image and a plane 1.5-2.5 m away, 16-bit PNG millimetres
h, w = 120, 160
rgb = np.dstack([np.tile(np.linspace(0, 255, w, dtype=np.uint8), (h, 1))] * 3)
depth_mm = np.tile(np.linspace(1500, 2500, w).astype(np.uint16), (h, 1))
bufs = []
for arr, fmt in ((rgb, "JPEG"), (depth_mm, "PNG")):
    b = io.BytesIO()
    Image.fromarray(arr).save(b, format=fmt)
    bufs.append(b.getvalue())
r = httpx.post(f"{base}/v1/predict", files={"image": ("rgb.jpg", bufs[0], "image/jpeg"),
                                              "depth": ("depth.png", bufs[1], "image/png")},
               data={"outputs": "mask,fused_depth", "formats": "fused_depth:f32.zst", "intrinsics": "100,100,80,60"},
               timeout=60)
assert r.status_code == 200, (r.status_code, r.text[:500])
doc = r.json()
assert doc["image"] == {"height": h, "width": w}, doc["image"]
assert set(doc["outputs"]) == {"mask", "fused_depth"} and doc["alignment"] is not None, doc
page = httpx.get(f"{base}/", timeout=10)
assert page.status_code == 200 and "SILICA" in page.text, page.status_code
js = httpx.get(f"{base}/static/app.js", timeout=10)
assert js.status_code == 200 and "v1/predict" in js.text, js.status_code
print(f"check_wheel: ok: RGB-D request answered ({doc['model']}, alignment ok={doc['alignment']['ok']}), demo page served")
EOF

# the robot's install: the silica-protocol and silica-client wheels alone, in another fresh venv, against the
# same server
echo "check_wheel: installing the silica-protocol and silica-client wheels alone (no torch, no service)"
"$PYTHON" -m venv "$WORK/client-venv"
"$WORK/client-venv/bin/pip" install -q --upgrade pip
"$WORK/client-venv/bin/pip" install -q -c "$ROOT/constraints.txt" "$PROTOCOL_WHEEL" "${CLIENT_WHEEL}[stream]"
"$WORK/client-venv/bin/python" - "$PORT" <<'EOF'
import importlib.util
import sys
import threading

import numpy as np

missing = [m for m in ("torch", "diffusers", "transformers", "fastapi", "app", "clients", "silica_core")
           if importlib.util.find_spec(m)]
assert not missing, f"the client install brought {missing}"
from silica_client import SilicaClient

url = f"http://127.0.0.1:{sys.argv[1]}"
h, w = 120, 160
rgb = np.dstack([np.tile(np.linspace(0, 255, w, dtype=np.uint8), (h, 1))] * 3)
metres = np.tile(np.linspace(1.5, 2.5, w, dtype=np.float32), (h, 1))
r = SilicaClient(url).predict(rgb, depth=metres, depth_units="m", intrinsics=(100, 100, 80, 60),
                              outputs=["mask", "fused_depth", "points"], fusion="fill")
assert r.fused_depth.shape == (h, w) and r.points.shape[1] == 3 and r.alignment is not None, r.header
assert r.fusion["mode"] == "fill" and r.fusion["invalidated"] == 0, r.fusion
got = threading.Event()
s = SilicaClient(url).stream(outputs=["mask"], on_event=lambda ev: got.set() if ev.kind == "result" else None)
s.start()
try:
    s.send(rgb)
    assert got.wait(60), "no stream result"
finally:
    s.close()
# edge fusion on the robot (numpy only; this venv has no imagecodecs: the maps come as png8 + u16.zst)
events = []
done = threading.Event()
s = SilicaClient(url).stream(outputs=["mask", "fused_depth"], depth_units="m", edge_fusion=True,
                             on_event=lambda ev: (events.append(ev), done.set()))
s.start()
try:
    s.send(rgb, metres)
    assert done.wait(60), "no edge-fusion result"
finally:
    s.close()
ev = events[0]
assert ev.ok and ev.result.header.get("edge_fusion") and ev.result.fused_depth.shape == (h, w), ev
import silica_protocol.ros.messages  # noqa: F401 (the ROS conversions come with the protocol, numpy-only)
print(f"check_wheel: ok: silica-client alone (no torch, no app) predicted, streamed and fused on the edge "
      f"against {url}")
EOF
