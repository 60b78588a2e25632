"""Faults inside a real app on loopback, each affecting only what it must: the model raising on one
batch, an out-of-memory on a large batch, a client vanishing mid-request, a WebSocket dropped
mid-stream.

Faults are injected into a copy of the real (64 px) pipeline at its tensor step
(``SilicaPipeline._forward_tensor``); a gate holds the model so that the queue is in a known state."""

from __future__ import annotations

import copy
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import orjson
import pytest
import torch
from PIL import Image

from silica_harness.corpus import H, W, _multipart_bytes, _save, frame, png
from silica_harness.loopback import LoopbackServer as Loopback
from silica_protocol import wire

from .conftest import make_app

WHITE = _save(Image.fromarray(np.full((H, W, 3), 255, np.uint8)), "PNG")  # the poison frame


class Faults:
    def __init__(self):
        self.gate = threading.Event()
        self.gate.set()
        self.calls: list[int] = []  # tensor batch sizes that reached the model
        self.oom_above: int | None = None
        self.poison = False


def faulty(real):
    pipe = copy.copy(real)  # shares the (read-only) modules; the session pipeline stays untouched
    pipe.faults = f = Faults()
    forward_tensor = real._forward_tensor

    def _forward_tensor(x):
        f.gate.wait(30)
        f.calls.append(int(x.shape[0]))
        if f.oom_above is not None and x.shape[0] > f.oom_above:
            raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB (injected)")
        if f.poison and bool((x.flatten(1) >= 0.999).all(1).any()):
            raise RuntimeError("injected model fault on a white frame")
        return forward_tensor(x)

    pipe._forward_tensor = _forward_tensor
    return pipe


@pytest.fixture
def served(small_pipeline):
    pipe = faulty(small_pipeline)
    with Loopback(make_app(pipe, max_batch_size=4, max_batch_delay_ms=50)) as srv:
        srv.faults = pipe.faults
        yield srv


def _post(url: str, image: bytes = None, **data):
    return httpx.post(url + "/v1/predict", files={"image": ("a.png", image or png(), "image/png")}, data=data,
                      timeout=60)


def _hold_model(srv, pool) -> object:
    """Close the gate and put one frame in the model; returns its future."""
    srv.faults.gate.clear()
    blocker = pool.submit(_post, srv.url)
    assert srv.wait_metric("silica_batch_running", 1) >= 1
    return blocker


def _queue(srv, pool, images, depth_before=0):
    futs = [pool.submit(_post, srv.url, img, seq=str(i)) for i, img in enumerate(images)]
    assert srv.wait_metric("silica_queue_depth", depth_before + len(images)) >= depth_before + len(images)
    return futs


def test_model_raising_on_one_batch_fails_only_the_culprit(served):
    served.faults.poison = True
    with ThreadPoolExecutor(8) as pool:
        blocker = _hold_model(served, pool)
        futs = _queue(served, pool, [png(), WHITE, png(), png()])
        served.faults.gate.set()
        answers = [f.result() for f in futs]
        assert blocker.result().status_code == 200
    statuses = [r.status_code for r in answers]
    assert statuses == [200, 500, 200, 200], [r.text[:200] for r in answers]
    err = answers[1].json()["error"]
    assert err["code"] == "internal_error" and err["request_id"] and "injected" not in err["message"]
    assert served.faults.calls[:2] == [1, 4], served.faults.calls  # the poison shared a batch of 4 ...
    assert sorted(served.faults.calls[2:]) == [1, 1, 1, 1]  # ... which was rerun frame by frame
    assert served.metric("silica_batch_failures_total") >= 1
    assert _post(served.url).status_code == 200  # the worker carries on


def test_out_of_memory_on_a_large_batch_splits_it_and_answers_all(served):
    served.faults.oom_above = 2
    with ThreadPoolExecutor(8) as pool:
        blocker = _hold_model(served, pool)
        futs = _queue(served, pool, [png()] * 4)
        served.faults.gate.set()
        answers = [f.result() for f in futs]
        blocker.result()
    assert [r.status_code for r in answers] == [200] * 4, [r.text[:200] for r in answers]
    assert all(r.json()["outputs"]["mask"]["shape"] == [H, W] for r in answers)
    assert served.faults.calls[1:] == [4, 2, 2], served.faults.calls  # OOM on 4 -> 2 + 2


def test_out_of_memory_on_a_single_frame_is_a_retryable_503(served):
    served.faults.oom_above = 0
    r = _post(served.url)
    assert r.status_code == 503 and r.json()["error"]["code"] == "resource_exhausted", r.text
    assert r.headers.get("retry-after")
    served.faults.oom_above = None
    assert _post(served.url).status_code == 200


def test_client_vanishing_mid_request_drops_only_its_frame(served):
    body = _multipart_bytes([("image", "a.png", png())])
    raw = (f"POST /v1/predict HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=silicaboundary1234"
           f"\r\nContent-Length: {len(body)}\r\n\r\n").encode() + body
    with ThreadPoolExecutor(8) as pool:
        blocker = _hold_model(served, pool)
        before = served.metric("silica_cancelled_total")
        s = socket.create_connection(("127.0.0.1", served.port))
        s.sendall(raw)
        assert served.wait_metric("silica_queue_depth", 1) >= 1
        other = _queue(served, pool, [png()], depth_before=1)[0]
        s.close()  # the client vanishes while its frame is queued
        assert served.wait_metric("silica_cancelled_total", before + 1) >= before + 1
        assert served.metric("silica_queue_depth") == 1  # only the other one is left
        served.faults.gate.set()
        assert blocker.result().status_code == 200
        assert other.result().status_code == 200
    assert served.faults.calls == [1, 1], served.faults.calls  # the vanished frame was never computed


def test_websocket_dropped_mid_stream_cancels_only_its_frames(served):
    from websockets.sync.client import connect

    url = served.url.replace("http://", "ws://") + "/v1/stream"
    cfg = orjson.dumps({"outputs": ["mask"], "deadline_ms": 30000}).decode()
    with ThreadPoolExecutor(8) as pool:
        blocker = _hold_model(served, pool)
        a = connect(url, open_timeout=10)
        b = connect(url, open_timeout=10)
        for ws in (a, b):
            ws.send(cfg)
            assert orjson.loads(ws.recv(timeout=10))["type"] == "ready"
        assert served.metric("silica_stream_sessions") == 2
        before = served.metric("silica_cancelled_total")
        a.send(frame(png(), seq=1))
        b.send(frame(png(), seq=7))
        assert served.wait_metric("silica_queue_depth", 2) >= 2
        a.socket.shutdown(socket.SHUT_RDWR)  # dropped: no close frame, the TCP connection just ends
        a.socket.close()
        assert served.wait_metric("silica_cancelled_total", before + 1) >= before + 1
        deadline = time.monotonic() + 10
        while served.metric("silica_stream_sessions") != 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert served.metric("silica_stream_sessions") == 1
        served.faults.gate.set()
        head, _ = wire.unpack(b.recv(timeout=30))
        assert head["type"] == "result" and head["seq"] == 7 and head["outputs"]["mask"]["shape"] == [H, W]
        b.close()
        blocker.result()
    assert served.faults.calls == [1, 1], served.faults.calls  # a's queued frame was never computed
