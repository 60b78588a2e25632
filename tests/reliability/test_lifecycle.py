"""Graceful lifecycle of a real ``silica serve`` subprocess: SIGTERM with requests in flight answers
every accepted request, turns /readyz 503, refuses new work with 503 + Retry-After and exits 0 within
its bound; a broken model path fails fast with a clear message."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import subprocess
import time

import httpx

from silica_harness.corpus import jpeg

DRAIN_S = 15.0
N_INFLIGHT = 8


def _gauge(text: str, name: str) -> float:
    m = re.search(rf"^{name} ([0-9.e+-]+)$", text, re.M)
    return float(m.group(1)) if m else 0.0


def test_sigterm_answers_every_accepted_request_then_exits():
    from silica_harness.cluster import Cluster

    # batch size 1 and 256 px: frames queue up behind each other, so several are waiting at SIGTERM
    with Cluster(replicas=1, with_nginx=False, processing_resolution=256,
                 env={"SILICA_MAX_BATCH_SIZE": "1", "SILICA_DRAIN_TIMEOUT_S": str(DRAIN_S)}) as c:
        node = c.nodes[0]
        image = jpeg(480, 640)

        async def scenario():
            async with httpx.AsyncClient(base_url=node.url, timeout=60) as http:
                async def one(i):
                    r = await http.post("/v1/predict", files={"image": ("a.jpg", image, "image/jpeg")},
                                        data={"seq": str(i)})
                    return r, time.monotonic()

                work = [asyncio.create_task(one(i)) for i in range(N_INFLIGHT)]
                t_end = time.monotonic() + 20
                while _gauge((await http.get("/metrics")).text, "silica_inflight_requests") < N_INFLIGHT:
                    assert time.monotonic() < t_end, "requests never got in flight"
                    await asyncio.sleep(0.02)
                queued = _gauge((await http.get("/metrics")).text, "silica_queue_depth")
                t_sig = time.monotonic()
                node.proc.send_signal(signal.SIGTERM)
                while (ready := await http.get("/readyz")).status_code == 200:  # until the signal is handled
                    assert time.monotonic() < t_sig + 20, "still ready 20 s after SIGTERM"
                    await asyncio.sleep(0.01)
                # a new connection: the pool's idle ones may be at the server's keep-alive timeout, and while
                # draining every answer closes its connection, so the one /readyz used is gone
                async with httpx.AsyncClient(base_url=node.url, timeout=60) as fresh:
                    late = await fresh.post("/v1/predict", files={"image": ("a.jpg", image, "image/jpeg")})
                answers = await asyncio.gather(*work)
                return t_sig, queued, ready, late, answers

        t_sig, queued, ready, late, answers = asyncio.run(scenario())
        code = node.proc.wait(DRAIN_S + 10)
        exit_s = time.monotonic() - t_sig
        done_after = sum(t > t_sig for _, t in answers)
        answers = [r for r, _ in answers]
        assert done_after >= N_INFLIGHT // 2, "most requests finished before SIGTERM: the test would prove nothing"
        assert ready.status_code == 503 and ready.json()["phase"] == "draining"
        assert late.status_code == 503 and late.json()["error"]["code"] == "shutting_down"
        assert late.headers.get("retry-after")
        assert [a.status_code for a in answers] == [200] * N_INFLIGHT, [a.text[:200] for a in answers]
        assert sorted(a.json()["frame"]["seq"] for a in answers) == list(range(N_INFLIGHT))
        assert code == 0, node.log()[-2000:]
        assert exit_s < DRAIN_S + 5, f"exit took {exit_s:.1f} s"
        print(f"\nSIGTERM with {N_INFLIGHT} in flight ({queued:.0f} in the model queue, {done_after} answered "
              f"after the signal): all 200, exit {code} after {exit_s:.2f} s")


def test_broken_model_path_fails_fast(tmp_path):
    from silica_harness.cluster import _silica_command

    env = dict(os.environ, SILICA_MODEL=str(tmp_path / "no-such-checkpoint"), SILICA_PORT="0")
    t0 = time.monotonic()
    proc = subprocess.run(_silica_command() + ["serve", "--host", "127.0.0.1"], env=env, capture_output=True,
                          text=True, timeout=60)
    took = time.monotonic() - t0
    assert proc.returncode != 0
    assert "no-such-checkpoint" in proc.stderr and "error" in proc.stderr.lower(), proc.stderr[-2000:]
    assert took < 30, f"took {took:.1f} s to fail"
    print(f"\nbroken model path: exit {proc.returncode} after {took:.2f} s: {proc.stderr.strip().splitlines()[-1]}")


def test_broken_checkpoint_contents_fail_fast(tmp_path):
    """A directory that exists but is not a checkpoint (e.g. a volume mounted at the wrong level)."""
    from silica_harness.cluster import _silica_command

    (tmp_path / "silica.json").write_text("{ this is not json")
    env = dict(os.environ, SILICA_MODEL=str(tmp_path), SILICA_PORT="0")
    t0 = time.monotonic()
    proc = subprocess.run(_silica_command() + ["serve", "--host", "127.0.0.1"], env=env, capture_output=True,
                          text=True, timeout=90)
    took = time.monotonic() - t0
    assert proc.returncode != 0, proc.stderr[-2000:]
    assert "error" in proc.stderr.lower(), proc.stderr[-2000:]
    assert took < 60
    print(f"\nbroken checkpoint: exit {proc.returncode} after {took:.2f} s: {proc.stderr.strip().splitlines()[-1]}")
