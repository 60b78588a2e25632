"""The SDK's adaptive uplink (``AsyncStream`` defaults, ``uplink="auto"``) over a real link whose rate changes
mid-run (``tc qdisc change``, harness/silica_harness/netlink.py): the real service in the service's namespace,
1280x720 RGB-D frames from the robot's. Uncapped it sends full frames; capped at 3 Mbit/s it leaves them; uncapped
again it comes back to them. The figures (how fast, at 5 and 50 Mbit/s) are bench/link.py's ``--set uplink``;
here the bounds are loose enough for a loaded 2-core machine and tight enough that a stream that does not
follow the link fails. Needs root and iproute2; skipped with the reason elsewhere."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from silica_harness import link_robot
from silica_harness.netlink import Link

pytestmark = pytest.mark.netns
REPO = Path(__file__).resolve().parents[2]
DROP_S, RISE_S, DURATION_S = 6.0, 13.0, 21.0  # into the measured window: 3 Mbit/s from DROP_S to RISE_S


@pytest.mark.usefixtures("netns")
def test_the_default_stream_follows_the_links_rate_down_and_up(tmp_path):
    with Link("up=none,down=none,delay=5") as link:
        url = f"http://{link.server_addr}:8000"
        env = {k: v for k, v in os.environ.items() if k != "SILICA_MODEL"}
        env.update(SILICA_ACCESS_LOG="false", SILICA_LOG_LEVEL="warning")
        with open(tmp_path / "serve.log", "wb") as log:
            srv = link.popen("server", [str(Path(sys.executable).parent / "silica"), "serve", "--host",
                                        link.server_addr, "--port", "8000"], cwd=REPO, env=env, stdout=log,
                             stderr=subprocess.STDOUT)
        robot = [sys.executable, "-m", "silica_harness.link_robot", "--url", url]
        ready = link.run("robot", robot + ["--ready-only", "--wait-ready", "150"], cwd=REPO, timeout=180)
        assert ready.returncode == 0, (ready.stderr, (tmp_path / "serve.log").read_text())
        p = link.popen("robot", robot + ["--rate", "8", "--duration", str(DURATION_S), "--warmup", "2",
                                         "--timeline"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                       text=True)
        err: list[str] = []
        threading.Thread(target=lambda: err.append(p.stderr.read()), daemon=True).start()
        out, changed = [], {}
        for line in p.stdout:
            out.append(line)
            if line.startswith(link_robot.START_PREFIX):
                t0 = float(line[len(link_robot.START_PREFIX):])
                for at, mbit in ((DROP_S, 3.0), (RISE_S, None)):
                    time.sleep(max(0.0, t0 + at - time.time()))
                    link.set_rate("both", mbit)
                    changed[mbit] = time.time()
        p.wait(120)
        assert srv.poll() is None
    assert p.returncode == 0, "".join(err)[-3000:]
    doc = json.loads(out[-1][len(link_robot.RESULT_PREFIX):])
    tl = doc["timeline"]
    drop, rise = changed[3.0], changed[None]
    results = [e for e in tl["events"] if e["kind"] == "result"]  # by capture time (a frame sent is sent)
    before = [e["mode"] for e in results if tl["window"][0] <= e["stamp"] < drop]
    capped = [e["mode"] for e in results if drop + 3.0 <= e["stamp"] < rise]
    after = [e["mode"] for e in results if e["stamp"] >= rise + 5.0]
    assert before and set(before) == {"full"}, before  # uncapped: full frames
    assert capped and "full" not in capped, capped  # 3 Mbit/s: never a full frame once it has followed
    assert after and after.count("full") >= 0.8 * len(after), after  # uncapped again: full frames
    leave = [s for s in tl["switches"] if s["t"] >= drop and s["from"] == "full"]
    back = [s for s in tl["switches"] if s["t"] >= rise and s["to"] == "full"]
    assert leave and leave[0]["t"] - drop < 3.0, tl["switches"]
    assert back and back[0]["t"] - rise < 5.0, tl["switches"]
    assert doc["counts"]["modes.full"] + doc["counts"]["modes.edge_fusion"] + doc["counts"]["modes.model_image"] \
        + doc["counts"]["modes.lean_depth"] == doc["counts"]["result"]  # every result says its rung
