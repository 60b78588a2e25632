"""The service's CPU pool runs torch kernels on each of its threads alone, and the model keeps its own
thread count: a torch kernel on a pool thread would otherwise open an OpenMP region whose idle workers spin
on the cores the model needs (``SilicaPipeline.init_cpu_thread``)."""

from __future__ import annotations

import threading

import torch
from fastapi.testclient import TestClient
from service_helpers import ProxyPipeline, make_settings, wait_ready

from app.main import create_app


class CountingThreads(ProxyPipeline):
    """The real pipeline, noting torch's thread count where each step runs."""

    def __init__(self, pipe):
        super().__init__(pipe)
        self.seen: dict[str, set] = {"prepare": set(), "finish": set(), "forward": set()}

    def _note(self, step: str) -> None:
        with self.lock:
            self.seen[step].add((threading.current_thread().name.split("_")[0], torch.get_num_threads()))

    def prepare(self, *args, **kwargs):
        self._note("prepare")
        return self._pipe.prepare(*args, **kwargs)

    def finish(self, *args, **kwargs):
        self._note("finish")
        return self._pipe.finish(*args, **kwargs)

    def forward(self, batch, **kwargs):
        out = super().forward(batch, **kwargs)
        self._note("forward")
        return out


def test_the_cpu_pool_runs_torch_alone_and_the_model_keeps_its_threads(small_pipeline, small_jpeg, monkeypatch):
    # a count this machine does not default to, so that only forward's own setting can give it
    monkeypatch.setattr(small_pipeline, "torch_threads", torch.get_num_threads() + 2)
    pipe = CountingThreads(small_pipeline)
    with TestClient(create_app(make_settings(cpu_threads=2), pipeline=pipe)) as client:
        wait_ready(client)
        for _ in range(4):
            r = client.post("/v1/predict", files={"image": ("a.jpg", small_jpeg, "image/jpeg")})
            assert r.status_code == 200, r.text
    assert pipe.seen["prepare"] == pipe.seen["finish"] and {n for _, n in pipe.seen["prepare"]} == {1}
    assert {name for name, _ in pipe.seen["prepare"]} == {"silica-cpu"}
    assert pipe.seen["forward"] == {("silica-model", small_pipeline.torch_threads)}
