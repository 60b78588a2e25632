"""Helpers of the client tests.

A small real ASGI server speaking the /v1/predict contract, for the SDK's request-building and
retry-policy tests: it decodes what the SDK sent with silica_core's codecs and answers with arrays
derived from it (so a wrong encoding on either side fails a test), and can be scripted to answer
503 / 4xx first. The end-to-end tests use the real app instead."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import orjson
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route

from silica_protocol import wire
from silica_protocol.wire import codecs


class ContractServer:
    def __init__(self):
        self.script: list[tuple[int, dict, dict]] = []  # (status, headers, error body) answered first
        self.calls: list[dict] = []
        self.app = Starlette(routes=[Route("/v1/predict", self.predict, methods=["POST"])])

    async def predict(self, request: Request):
        form = await request.form()
        fields = {k: v for k, v in form.items() if isinstance(v, str)}
        files = {k: await v.read() for k, v in form.items() if not isinstance(v, str)}
        self.calls.append({"fields": fields, "files": files, "headers": dict(request.headers)})
        if self.script:
            status, headers, err = self.script.pop(0)
            return JSONResponse({"error": {"request_id": f"r{len(self.calls)}", **err}}, status, headers=headers)
        rgb = codecs.decode_image(files["image"])
        outs = {"mask": rgb[..., 0] > 127, "disparity": rgb[..., 1].astype(np.float32) / 255.0}
        if "depth" in files:
            d = files["depth"]
            depth = codecs.decode_depth_png16(d, float(fields.get("depth_scale", 1000))) if d.startswith(codecs.PNG_MAGIC) \
                else codecs.decode_depth_npy(d)
            outs["fused_depth"] = depth
        formats = dict(p.split(":") for p in fields["formats"].split(",")) if "formats" in fields else {}
        header = {"request_id": f"r{len(self.calls)}", "model": "contract-test", "image": {"height": rgb.shape[0],
                  "width": rgb.shape[1]}, "alignment": None, "glass_fraction": float(outs["mask"].mean()),
                  "timings_ms": {"decode": 1.0, "queue": 2.0, "compute": 3.0, "postprocess": 0.5, "encode": 0.5,
                                 "total": 7.0},
                  "frame": {k: fields.get(k) for k in ("frame_id", "seq", "stamp")}}
        metas, blobs = {}, {}
        for name, arr in outs.items():
            metas[name], blobs[name] = wire.encode_output(name, arr, formats.get(name))
        if request.headers.get("accept") == wire.MEDIA_TYPES["binary"]:
            return Response(wire.pack({**header, "outputs": metas}, blobs), media_type=wire.MEDIA_TYPES["binary"])
        header["outputs"] = {n: wire.output_to_json(metas[n], blobs[n]) for n in metas}
        return Response(orjson.dumps(header), media_type="application/json")


# ----------------------------------------------------------------------------------------------
# the real app: in-process (ASGI) and on loopback (uvicorn in a thread)



BOUND_S = 60.0  # the most any wait on a state may take (a loaded machine only makes the tests slower)


async def async_wait_until(cond, what: str, timeout: float = BOUND_S) -> None:
    """Poll ``cond()`` while the loop runs (a state the test waits for, not a time); fails after ``timeout`` s."""
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"{what}: not reached in {timeout} s")
        await asyncio.sleep(0.005)


def make_app(pipeline, **overrides):
    from app.main import create_app
    from app.settings import Settings

    opts = {"warmup": False, "access_log": False, "log_level": "warning", **overrides}
    return create_app(Settings(**opts), pipeline=pipeline)


