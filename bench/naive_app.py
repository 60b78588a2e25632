"""The naive baseline for ``bench/compare_serving.py``: a FastAPI endpoint that runs one forward per
request (no batching, no queue bound) and answers JSON lists, as a first attempt usually looks::

    python bench/naive_app.py --port 8102
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import uvicorn
from fastapi import FastAPI, File, UploadFile

from silica_protocol.wire import codecs


def create_app() -> FastAPI:
    from silica_core.model.pipeline import SilicaPipeline

    pipe = SilicaPipeline.from_pretrained(device="cpu")
    pipe([np.zeros((480, 640, 3), np.uint8)])  # warm up
    app = FastAPI()

    @app.get("/readyz")
    def ready():
        return {"status": "ready"}

    @app.post("/v1/predict")
    def predict(image: UploadFile = File(...)):  # sync: FastAPI runs it in its thread pool
        rgb = codecs.decode_image(image.file.read())
        t0 = time.perf_counter()
        out = pipe([rgb])
        compute = (time.perf_counter() - t0) * 1000.0
        return {"mask": out.mask[0].tolist(), "disparity": out.disparity[0].tolist(),
                "timings_ms": {"compute": compute}}

    return app


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8102)
    a = ap.parse_args()
    uvicorn.run(create_app(), host=a.host, port=a.port, log_level="warning", access_log=False)


if __name__ == "__main__":
    main()
