"""Helpers of the client tests.

A small real ASGI server speaking the /v1/predict contract, for the SDK's request-building and
retry-policy tests: it decodes what the SDK sent with silica_core's codecs and answers with arrays
derived from it (so a wrong encoding on either side fails a test), and can be scripted to answer
503 / 4xx first. The end-to-end tests use the real app instead."""

from __future__ import annotations

import numpy as np
import orjson
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route

from silica_core import codecs, wire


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
        if request.headers.get("accept") == wire.BINARY_MEDIA_TYPE:
            return Response(wire.pack({**header, "outputs": metas}, blobs), media_type=wire.BINARY_MEDIA_TYPE)
        header["outputs"] = {n: wire.output_to_json(metas[n], blobs[n]) for n in metas}
        return Response(orjson.dumps(header), media_type="application/json")


# ----------------------------------------------------------------------------------------------
# the real app: in-process (ASGI) and on loopback (uvicorn in a thread)

import contextlib  # noqa: E402
import socket  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402


def make_app(pipeline, **overrides):
    from app.main import create_app
    from app.settings import Settings

    opts = {"warmup": False, "access_log": False, "log_level": "warning", **overrides}
    return create_app(Settings(**opts), pipeline=pipeline)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LoopbackServer:
    """The real app under uvicorn on 127.0.0.1 in a background thread."""

    def __init__(self, app, port: int | None = None):
        import uvicorn

        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        cfg = uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning", access_log=False,
                             lifespan="on", ws_ping_interval=5, ws_ping_timeout=5, timeout_graceful_shutdown=1)
        self.server = uvicorn.Server(cfg)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def start(self, timeout: float = 30.0) -> "LoopbackServer":
        import httpx

        self.thread.start()
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.05)
        raise RuntimeError(f"app on {self.url} not ready after {timeout} s")

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(15)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
