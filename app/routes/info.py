"""``GET /v1/info``: the model, the batch settings, the outputs and their encodings, the limits."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends, Request

import silica_core
from silica_protocol import wire

from ..http.auth import api_key_required
from ..runtime import RuntimeDep, SettingsDep

router = APIRouter(tags=["info"])

_NEEDS = {name: "depth" for name in wire.METRIC_OUTPUTS} | {"points": "depth+intrinsics"}


@router.get("/v1/info", operation_id="info", summary="Model, device, batch settings, formats and limits",
            dependencies=[Depends(api_key_required)])
async def info(request: Request, rt: RuntimeDep, s: SettingsDep) -> dict:
    m = rt.model_info or {}
    model = rt.service.model_outputs if rt.service is not None else wire.ANY_MODEL
    available, base = model.available, model.base
    return {
        "service": {"version": silica_core.__version__, "phase": rt.phase, "ready": rt.ready,
                    "uptime_s": round(time.time() - rt.started_at, 3), "warmup_s": rt.warmup_s},
        "model": m or None,
        "device": m.get("device"),
        "dtype": m.get("dtype"),
        "processing_resolution": m.get("processing_resolution"),
        "batch": {"max_batch_size": s.max_batch_size, "max_batch_delay_ms": s.max_batch_delay_ms,
                  "max_queue": s.max_queue, "isolate_failures": s.isolate_failures},
        "outputs": {name: {"encodings": list(encs), "default": encs[0], "needs": _NEEDS.get(name)}
                    for name, encs in wire.OUTPUTS.items() if name in available},
        "default_outputs": f"{','.join(base)} (+ fused_depth with depth, + points with depth and intrinsics)",
        "response_types": list(wire.MEDIA_TYPES.values()),
        "limits": {"max_upload_bytes": s.max_upload_bytes, "max_pixels": s.max_pixels,
                   "image_formats": s.image_formats, "depth_formats": ["png16", "jxl16", "u16.zst", "npy"],
                   "default_timeout_ms": s.default_timeout_ms, "max_timeout_ms": s.max_timeout_ms,
                   "point_stride": s.point_stride, "max_pixels_in_flight": s.max_pixels_in_flight,
                   "max_header_bytes": s.max_header_bytes, "max_connections": s.max_connections,
                   "header_timeout_s": s.header_timeout_s, "body_timeout_s": s.body_timeout_s,
                   "keepalive_timeout_s": s.keepalive_timeout_s},
        "stream": {"default_deadline_ms": s.stream_deadline_ms, "max_streams": s.max_streams,
                   "open_streams": len(rt.sessions), "ping_interval_s": s.ws_ping_interval_s},
        "auth": {"api_keys": request.app.state.api_keys.enabled},
    }
