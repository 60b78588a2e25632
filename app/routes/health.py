"""``/healthz`` (alive), ``/readyz`` (model loaded, warmed, not draining) and ``/metrics``: always open,
except ``/metrics`` when ``SILICA_METRICS_REQUIRE_KEY`` is set."""

from __future__ import annotations

import orjson
from fastapi import APIRouter, Request
from fastapi.responses import Response

from ..http.auth import require_api_key

router = APIRouter(tags=["health"])


@router.get("/healthz", operation_id="healthz", summary="Liveness: 200 while the process runs")
async def healthz() -> dict:
    return {"status": "alive"}


@router.get("/readyz", operation_id="readyz", summary="Readiness: 200 once the model is loaded and warmed",
            responses={503: {"description": "loading, warming, failed or draining"}})
async def readyz(request: Request) -> Response:
    rt = request.app.state.runtime
    doc = rt.status()
    if rt.ready:
        return Response(orjson.dumps(doc), media_type="application/json")
    return Response(orjson.dumps(doc), status_code=503, media_type="application/json",
                    headers={"Retry-After": str(request.app.state.settings.retry_after_s)})


@router.get("/metrics", operation_id="metrics", summary="Prometheus metrics (text exposition format)",
            response_class=Response)
async def metrics(request: Request) -> Response:
    if request.app.state.settings.metrics_require_key:
        require_api_key(request)
    body, content_type = request.app.state.metrics.render()
    return Response(body, media_type=content_type)
