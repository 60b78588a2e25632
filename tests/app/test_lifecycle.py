"""Backpressure, deadlines, disconnects and the process life cycle, on a real socket where it matters."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import httpx
import pytest
from pydantic import ValidationError
from service_helpers import ProxyPipeline, async_wait_until, free_port, make_settings, metric, wait_until

from app.main import create_app
from app.settings import Settings
from silica_client import SilicaClient

RAW = {"Content-Type": "image/jpeg"}


def test_queue_full_is_503_with_retry_after_at_once(small_pipeline, small_jpeg, loopback):
    """One frame in the model (held there) and two queued: the next five are refused 503 queue_full while the
    model is still held, i.e. at once, not when it frees up; the three accepted ones are answered."""
    proxy = ProxyPipeline(small_pipeline, hold=True)
    srv = loopback(create_app(make_settings(max_batch_size=1, max_queue=2), pipeline=proxy))
    scheduler = srv.app.state.runtime.service.scheduler

    async def go():
        async with httpx.AsyncClient(base_url=srv.url, timeout=30) as c:
            post = lambda: asyncio.create_task(c.post("/v1/predict", content=small_jpeg, headers=RAW))  # noqa: E731
            accepted = [post()]
            await asyncio.to_thread(proxy.wait_entered)
            accepted += [post(), post()]
            await async_wait_until(lambda: scheduler.depth == 2, "two frames queued")
            rejected = await asyncio.gather(*(post() for _ in range(5)))
            assert proxy.held and scheduler.depth == 2  # answered while the model was still busy
            proxy.release()
            return await asyncio.gather(*accepted), rejected

    accepted, rejected = asyncio.run(go())
    assert [r.status_code for r in accepted] == [200] * 3
    assert [r.status_code for r in rejected] == [503] * 5
    for r in rejected:
        assert r.headers["retry-after"] == "1" and r.json()["error"]["code"] == "queue_full"
        assert r.json()["error"]["message"] == "the queue is full (2 frames waiting); retry later"
    assert metric(httpx.get(srv.url + "/metrics").text, 'silica_rejected_total{reason="queue_full"}') == 5


def test_deadline_in_queue_is_504_and_never_computed(small_pipeline, small_jpeg, loopback):
    import io

    from PIL import Image

    marked = io.BytesIO()
    Image.new("RGB", (90, 70), (1, 2, 3)).save(marked, format="JPEG")
    proxy = ProxyPipeline(small_pipeline, hold=True)
    srv = loopback(create_app(make_settings(max_batch_size=1), pipeline=proxy))
    scheduler = srv.app.state.runtime.service.scheduler

    async def go():
        async with httpx.AsyncClient(base_url=srv.url, timeout=30) as c:
            first = asyncio.create_task(c.post("/v1/predict", content=small_jpeg, headers=RAW))
            await asyncio.to_thread(proxy.wait_entered)
            late = await c.post("/v1/predict?timeout_ms=150", content=marked.getvalue(), headers=RAW)
            held = proxy.held  # answered at its deadline, while the model was still busy
            proxy.release()
            return await first, late, held

    first, late, held = asyncio.run(go())
    assert first.status_code == 200 and held
    assert late.status_code == 504 and late.json()["error"]["code"] == "deadline_exceeded"
    wait_until(lambda: scheduler.depth == 0 and scheduler.running == 0, "the model idle")
    assert proxy.computed_sizes() == [(120, 160)]  # the late frame was never computed


def test_client_disconnect_drops_its_queued_request(small_pipeline, small_jpeg, loopback):
    import io

    from PIL import Image

    marked = io.BytesIO()
    Image.new("RGB", (91, 71), (1, 2, 3)).save(marked, format="JPEG")
    body = marked.getvalue()
    proxy = ProxyPipeline(small_pipeline, hold=True)
    srv = loopback(create_app(make_settings(max_batch_size=1), pipeline=proxy))
    scheduler = srv.app.state.runtime.service.scheduler

    async def go():
        async with httpx.AsyncClient(base_url=srv.url, timeout=30) as c:
            first = asyncio.create_task(c.post("/v1/predict", content=small_jpeg, headers=RAW))
            await asyncio.to_thread(proxy.wait_entered)
            s = socket.create_connection(("127.0.0.1", srv.port))
            s.sendall(b"POST /v1/predict HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\n"
                      + f"Content-Length: {len(body)}\r\n\r\n".encode() + body)
            await async_wait_until(lambda: scheduler.depth == 1, "decoded and queued behind the first")
            s.close()  # the client goes away
            await async_wait_until(lambda: scheduler.depth == 0, "its frame dropped from the queue")
            proxy.release()
            return await first

    assert asyncio.run(go()).status_code == 200
    wait_until(lambda: scheduler.running == 0, "the model idle")
    assert proxy.computed_sizes() == [(120, 160)]  # the frame of the client that left was never computed
    metrics = srv.wait_metric("silica_requests_total", 1, labels='{method="POST",route="/v1/predict",status="499"}')
    assert metrics == 1
    assert metric(httpx.get(srv.url + "/metrics").text, "silica_cancelled_total") == 1


def test_in_process_drain_answers_queued_work_and_refuses_new(small_pipeline, small_jpeg, loopback):
    proxy = ProxyPipeline(small_pipeline, hold=True)
    app = create_app(make_settings(max_batch_size=1), pipeline=proxy)
    srv = loopback(app)
    scheduler = app.state.runtime.service.scheduler

    async def go():
        async with httpx.AsyncClient(base_url=srv.url, timeout=30) as c:
            queued = [asyncio.create_task(c.post("/v1/predict", content=small_jpeg, headers=RAW)) for _ in range(4)]
            await asyncio.to_thread(proxy.wait_entered)
            await async_wait_until(lambda: scheduler.depth == 3, "one frame in the model, three queued")
            srv.server_loop.call_soon_threadsafe(app.state.runtime.begin_drain)
            await async_wait_until(lambda: app.state.runtime.phase == "draining", "draining")
            ready = await c.get("/readyz")
            refused = await c.post("/v1/predict", content=small_jpeg, headers=RAW)
            proxy.release()
            return await asyncio.gather(*queued), ready, refused

    srv.server_loop = _server_loop(srv)
    done, ready, refused = asyncio.run(go())
    assert [r.status_code for r in done] == [200] * 4
    assert ready.status_code == 503 and ready.json()["status"] == "draining"
    assert refused.status_code == 503 and refused.json()["error"]["code"] == "shutting_down"
    # while draining an answer closes its connection (a proxy keeps none for a request nobody would read)
    assert all(r.headers["connection"] == "close" for r in (*done, ready))
    # but not a POST refused before its body was read: closing would reset the connection under the upload
    assert "close" not in refused.headers.get("connection", "")


def _server_loop(srv):
    """The event loop uvicorn runs in, from its thread."""
    end = time.monotonic() + 5
    while time.monotonic() < end:
        for server in getattr(srv.server, "servers", []):
            return server.get_loop()
        time.sleep(0.01)
    raise RuntimeError("no server loop")


# ----------------------------------------------------------------------------------------------
# the real process: `silica serve`


def _serve(*args, env=None):
    silica = os.path.join(os.path.dirname(sys.executable), "silica")
    full_env = {**os.environ, "SILICA_ACCESS_LOG": "false", **(env or {})}
    return subprocess.Popen([silica, "serve", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env=full_env, text=True)


def _serve_on_port_0(*args, env=None, timeout: float = 180.0):
    """``silica serve --port 0``: the kernel picks a free port when the server binds (a port picked first and
    bound later could be taken by another process in between); the port is read from uvicorn's start-up
    line. Returns ``(proc, url, output, pump)``: ``output`` is the list of the process's lines so far, the
    ``pump`` thread adds to it until the process ends."""
    proc = _serve("--port", "0", *args, env=env)
    output: list[str] = []
    port: list[int] = []
    started = threading.Event()

    def pump():
        for line in proc.stdout:
            output.append(line)
            m = re.search(r"Uvicorn running on http://127\.0\.0\.1:(\d+)", line)
            if m and not port:
                port.append(int(m.group(1)))
                started.set()
        started.set()  # the process ended (or closed its output)

    thread = threading.Thread(target=pump, daemon=True)
    thread.start()
    if not started.wait(timeout) or not port:
        proc.kill()
        thread.join(10)
        raise AssertionError("silica serve never said where it listens:\n" + "".join(output)[-3000:])
    return proc, f"http://127.0.0.1:{port[0]}", output, thread


@pytest.mark.slow
def test_sigterm_drains_then_exits_zero(small_jpeg):
    proc, url, output, pump = _serve_on_port_0(env={"SILICA_MAX_BATCH_SIZE": "1", "SILICA_DRAIN_TIMEOUT_S": "20",
                                                    "SILICA_WARMUP": "false"})
    try:
        with SilicaClient(url, timeout=1) as c:
            c.wait_ready(180, 0.1, process=proc)  # a clear failure if it dies or never gets ready

        async def counts(c) -> tuple[float, float]:
            text = (await c.get("/metrics")).text
            return (metric(text, "silica_inflight_requests"),
                    metric(text, 'silica_requests_total{method="POST",route="/v1/predict",status="200"}'))

        async def go():
            async with httpx.AsyncClient(base_url=url, timeout=60) as c:
                inflight = [asyncio.create_task(c.post("/v1/predict", content=small_jpeg, headers=RAW))
                            for _ in range(6)]
                end = time.monotonic() + 60
                while sum(n := await counts(c)) < 6:  # every request arrived (in flight, or answered already)
                    assert time.monotonic() < end, "the requests never arrived"
                    await asyncio.sleep(0.01)
                proc.send_signal(signal.SIGTERM)
                t0 = time.monotonic()
                while (ready := await c.get("/readyz")).status_code == 200:  # the signal handled: draining
                    assert time.monotonic() < t0 + 20, "still ready after SIGTERM"
                    await asyncio.sleep(0.01)
                async with httpx.AsyncClient(base_url=url, timeout=60) as fresh:  # no idle pooled connection
                    refused = await fresh.post("/v1/predict", content=small_jpeg, headers=RAW)
                return await asyncio.gather(*inflight), ready, refused, t0, n[0]

        done, ready, refused, t0, in_flight_at_signal = asyncio.run(go())
        code = proc.wait(timeout=30)
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    pump.join(30)
    out = "".join(output)
    assert [r.status_code for r in done] == [200] * 6, out
    assert in_flight_at_signal >= 1  # the drain had work to finish
    assert ready.status_code == 503 and ready.json()["status"] == "draining" and refused.status_code == 503
    assert refused.json()["error"]["code"] == "shutting_down"
    assert code == 0, out
    assert elapsed < 20 + 5, elapsed
    assert "drained (clean)" in out


def test_broken_model_path_fails_fast_with_a_clear_message(tmp_path):
    t0 = time.monotonic()
    proc = _serve("--model", str(tmp_path / "no-such-checkpoint"), "--port", str(free_port()))
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert "does not exist" in out and "model_load_error" in out
    assert time.monotonic() - t0 < 30
    (tmp_path / "empty").mkdir()
    proc = _serve("--model", str(tmp_path / "empty"), "--port", str(free_port()))
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 1 and "missing unet, vae/" in out


def test_unavailable_device_fails_fast():
    proc = _serve("--device", "cuda:3", "--port", str(free_port()))
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 1 and "CUDA is not available" in out


# ----------------------------------------------------------------------------------------------
# settings


def test_settings_from_environment(monkeypatch):
    monkeypatch.setenv("SILICA_API_KEYS", "a, b,,c")
    monkeypatch.setenv("SILICA_IMAGE_FORMATS", "jpg,png")
    monkeypatch.setenv("SILICA_CORS_ORIGINS", '["https://x.example"]')
    monkeypatch.setenv("SILICA_MAX_BATCH_SIZE", "8")
    monkeypatch.setenv("SILICA_DRAIN_TIMEOUT_S", "2.5")
    monkeypatch.setenv("SILICA_MODEL", "")
    s = Settings()
    assert s.api_keys == ["a", "b", "c"] and s.image_formats == ["JPEG", "PNG"]
    assert s.cors_origins == ["https://x.example"] and s.max_batch_size == 8 and s.drain_timeout_s == 2.5
    assert s.model is None and "a" not in str(s.public()["api_keys"])
    assert Settings(max_batch_size=2).max_batch_size == 2  # init (CLI) wins over the environment
    with pytest.raises(ValidationError):
        Settings(image_formats="gif")
    with pytest.raises(ValidationError):
        Settings(max_batch_size=0)
    with pytest.raises(ValidationError):
        Settings(default_timeout_ms=10, max_timeout_ms=5)


class FirstCallSlow(ProxyPipeline):
    """The real pipeline, said to be on a GPU, whose first call of each batch size takes 0.5 s more (a GPU's
    first step of a shape sets its kernels up)."""

    device = "cuda:0"

    def __init__(self, pipe):
        super().__init__(pipe)
        self.seen: set[int] = set()

    def forward(self, batch, **kw):
        if len(batch) not in self.seen:
            self.seen.add(len(batch))
            time.sleep(0.5)
        return super().forward(batch, **kw)


def test_the_warmup_is_not_refused_by_the_queue_bound_on_model_time(small_pipeline):
    """SILICA_MAX_QUEUE_MS=300 (the GPU value in docs/gpu.md): the warm-up's set-up calls made one queued frame
    look like 500 ms of model time, its own full batch was refused queue_full and the service never became
    ready. The bound is off while it warms, and the set-up calls' times are forgotten after."""
    from fastapi.testclient import TestClient

    pipe = FirstCallSlow(small_pipeline)
    settings = make_settings(warmup=True, max_queue_ms=300, max_batch_delay_ms=6, max_batch_size=4, cpu_threads=2)
    with TestClient(create_app(settings, pipeline=pipe)) as c:
        end = time.monotonic() + 60
        while (r := c.get("/readyz")).status_code != 200 and "failed" not in r.text and time.monotonic() < end:
            time.sleep(0.1)
        assert r.status_code == 200, r.text
        assert c.app.state.runtime.service.scheduler.max_queue_s == pytest.approx(0.3)
