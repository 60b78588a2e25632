"""Fixtures of the reliability suite: the real app in-process (small processing resolution), and a real
cluster (2 ``silica serve`` replicas + Debian nginx from deploy/nginx/nginx.conf.template) on loopback."""

from __future__ import annotations

import time

import pytest

from silica_harness.corpus import CORPUS_MAX_UPLOAD


def make_app(pipeline, **settings):
    from app.main import create_app
    from app.settings import Settings

    base = dict(warmup=False, max_upload_bytes=CORPUS_MAX_UPLOAD, access_log=False, log_level="warning")
    base.update(settings)
    return create_app(Settings(**base), pipeline=pipeline)


def wait_ready(client, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while client.get("/readyz").status_code != 200:
        if time.monotonic() > end:
            raise TimeoutError("app not ready")
        time.sleep(0.02)


@pytest.fixture(scope="module")
def client(small_pipeline):
    """The real app (64 px processing, the corpus's settings) through starlette's TestClient, lifespan included."""
    from fastapi.testclient import TestClient

    from silica_harness.corpus import CORPUS_SETTINGS

    with TestClient(make_app(small_pipeline, **CORPUS_SETTINGS), raise_server_exceptions=False) as c:
        wait_ready(c)
        yield c


@pytest.fixture(scope="session")
def cluster():
    """2 replicas + nginx, started once for the session; teardown always stops every process."""
    from silica_harness.cluster import Cluster

    with Cluster(replicas=2, processing_resolution=64, max_body=f"{CORPUS_MAX_UPLOAD // 1024}k",
                 env={"SILICA_MAX_UPLOAD_BYTES": str(CORPUS_MAX_UPLOAD), "SILICA_DRAIN_TIMEOUT_S": "15"}) as c:
        yield c


def five_xx(metrics_text: str) -> int:
    """Sum of ``silica_requests_total`` samples with a 5xx status in a /metrics page, except
    ``/readyz`` (its 503 while warming up is the readiness signal, not an error)."""
    total = 0
    for line in metrics_text.splitlines():
        if line.startswith("silica_requests_total{") and 'status="5' in line and 'route="/readyz"' not in line:
            total += int(float(line.rsplit(" ", 1)[1]))
    return total


