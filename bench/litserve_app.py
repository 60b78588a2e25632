"""LitServe serving the same ``SilicaPipeline`` as the service, for ``bench/compare_serving.py``.

Same model, same batch size and batch timeout as ours (``--max-batch-size``, ``--batch-timeout-s``),
same request (multipart ``image``) and the same outputs and encodings (mask png1, disparity f16.zst),
returned as LitServe returns things: a JSON document (base64 blobs, like our JSON format)::

    python bench/litserve_app.py --port 8101 --max-batch-size 4 --batch-timeout-s 0.005
"""

from __future__ import annotations

import argparse
import time

import litserve as ls

from silica_core import wire
from silica_core.wire import codecs


class SilicaLitAPI(ls.LitAPI):
    def setup(self, device):  # noqa: ARG002 (LitAPI's signature; the model runs on the CPU here)
        from silica_core.model.pipeline import SilicaPipeline

        self.pipe = SilicaPipeline.from_pretrained(device="cpu")
        self.pipe([codecs.decode_image(codecs.encode_png_rgb(__import__("numpy").zeros((480, 640, 3), "uint8")))])

    def decode_request(self, request):
        f = request["image"]
        data = f.file.read() if hasattr(f, "file") else (f.encode("latin-1") if isinstance(f, str) else f)
        t0 = time.perf_counter()
        prepared = self.pipe.prepare(codecs.decode_image(data))
        return prepared, (time.perf_counter() - t0) * 1000.0

    def batch(self, inputs):
        return list(inputs)

    def predict(self, batch):
        t0 = time.perf_counter()
        groups: dict = {}
        for i, (p, _) in enumerate(batch):
            groups.setdefault(p.batch_key, []).append(i)
        raw = [None] * len(batch)
        for idx in groups.values():
            for i, r in zip(idx, self.pipe.forward([batch[i][0] for i in idx])):
                raw[i] = r
        compute = (time.perf_counter() - t0) * 1000.0
        return [(self.pipe.finish(p, r), dec, compute) for (p, dec), r in zip(batch, raw)]

    def unbatch(self, output):
        return list(output)

    def encode_response(self, output):
        pred, decode_ms, compute_ms = output
        outs = {}
        for name, arr in (("mask", pred.mask), ("disparity", pred.disparity)):
            meta, blob = wire.encode_output(name, arr)
            outs[name] = wire.output_to_json(meta, blob)
        h, w = pred.mask.shape
        return {"model": "silica-litserve", "image": {"height": h, "width": w}, "outputs": outs,
                "timings_ms": {"decode": decode_ms, "compute": compute_ms}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8101)
    ap.add_argument("--max-batch-size", type=int, default=4)
    ap.add_argument("--batch-timeout-s", type=float, default=0.005)
    a = ap.parse_args()
    api = SilicaLitAPI(max_batch_size=a.max_batch_size, batch_timeout=a.batch_timeout_s, api_path="/v1/predict")
    server = ls.LitServer(api, accelerator="cpu", devices=1, workers_per_device=1, timeout=120, healthcheck_path="/readyz")
    server.run(host=a.host, port=a.port, num_api_servers=1, generate_client_file=False, log_level="warning")


if __name__ == "__main__":
    main()
