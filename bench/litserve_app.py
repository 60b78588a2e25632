"""LitServe serving the same ``SilicaPipeline`` as the service, for ``bench/compare_serving.py``.

Same model, same batch size and batch timeout as ours (``--max-batch-size``, ``--batch-timeout-s``),
same request (multipart ``image``) and the same outputs and encodings (mask png1, disparity f16.zst),
returned as LitServe returns things: a JSON document (base64 blobs, like our JSON format)::

    python bench/litserve_app.py --port 8101 --max-batch-size 4 --batch-timeout-s 0.005

For ``bench/ceiling.py``: ``--instant`` serves ``bench/instant.py``'s null model (cached maps) and ``--rgbd``
the ceiling's request: multipart ``image`` + ``depth`` (16-bit PNG) + ``intrinsics``, decoded, aligned,
fused and encoded with the service's own functions (mask png1 and fused_depth in their default encodings),
answered as the service's binary container (a starlette ``Response``, which LitServe passes through).
"""

from __future__ import annotations

import argparse
import time

import litserve as ls

from silica_protocol import wire
from silica_protocol.wire import codecs


def _file_bytes(f) -> bytes:
    return f.file.read() if hasattr(f, "file") else (f.encode("latin-1") if isinstance(f, str) else f)


class SilicaLitAPI(ls.LitAPI):
    def __init__(self, *args, instant: bool = False, **kw):
        super().__init__(*args, **kw)
        self.instant = instant  # an instance attribute: LitServe pickles the instance into its worker

    def setup(self, device):  # noqa: ARG002 (LitAPI's signature; the model runs on the CPU here)
        from silica_core.model.pipeline import SilicaPipeline

        self.pipe = SilicaPipeline.from_pretrained(device="cpu")
        self.pipe([codecs.decode_image(codecs.encode_png_rgb(__import__("numpy").zeros((480, 640, 3), "uint8")))])
        if self.instant:
            from instant import InstantPipeline  # bench/instant.py, beside this file

            self.pipe = InstantPipeline(self.pipe)

    def decode_request(self, request):
        data = _file_bytes(request["image"])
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


class SilicaRGBDLitAPI(SilicaLitAPI):
    """The ceiling's request: RGB-D in, mask + fused depth out, in the service's binary container."""

    def decode_request(self, request):
        from silica_protocol.maths.frame import check_sensor_depth
        from silica_protocol.maths.geometry import Intrinsics
        from silica_protocol.maths.units import UnitDepth

        # the service's own per-frame steps (app/service.py Service._decode), so that only the framework differs
        rgb, hw = codecs.decode_image_at_least(_file_bytes(request["image"]), self.pipe.draft_size, keep_pil=True)
        sensor = check_sensor_depth(UnitDepth(codecs.decode_units_png16(_file_bytes(request["depth"])), 1000.0), hw)
        k = Intrinsics.parse(request["intrinsics"])
        k.check_image(*hw)
        return (self.pipe.prepare(rgb, original_size=hw), sensor, k), 0.0

    def predict(self, batch):
        raw = self.pipe.forward([p for (p, _, _), _ in batch])
        return [(self.pipe.finish(p, r), sensor, k) for ((p, sensor, k), _), r in zip(batch, raw)]

    def encode_response(self, output):
        from starlette.responses import Response

        from silica_protocol.maths.frame import process_frame

        pred, sensor, k = output
        res = process_frame(pred.depth_map, pred.mask, sensor, k, want_points=False)
        metas, blobs = {}, {}
        for name, arr in (("mask", pred.mask), ("fused_depth", res.fused)):
            metas[name], blobs[name] = wire.encode_output(name, arr)
        h, w = pred.mask.shape
        doc = {"model": "silica-litserve", "image": {"height": h, "width": w},
               "alignment": res.alignment.to_dict(), "fusion": res.fusion}
        if hasattr(wire, "ResultDocument"):  # the typed document (issue 28)
            body = wire.encode_result(wire.ResultDocument(**doc, outputs=metas), blobs, "binary")
        else:  # a tree before it (ceiling.py --baseline)
            body = wire.encode_result(doc, metas, blobs, "binary")
        return Response(body, media_type="application/x-silica")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8101)
    ap.add_argument("--max-batch-size", type=int, default=4)
    ap.add_argument("--batch-timeout-s", type=float, default=0.005)
    ap.add_argument("--instant", action="store_true", help="the null model of bench/instant.py")
    ap.add_argument("--rgbd", action="store_true", help="bench/ceiling.py's RGB-D request and binary response")
    a = ap.parse_args()
    cls = SilicaRGBDLitAPI if a.rgbd else SilicaLitAPI
    api = cls(instant=a.instant, max_batch_size=a.max_batch_size, batch_timeout=a.batch_timeout_s, api_path="/v1/predict")
    server = ls.LitServer(api, accelerator="cpu", devices=1, workers_per_device=1, timeout=120, healthcheck_path="/readyz")
    server.run(host=a.host, port=a.port, num_api_servers=1, generate_client_file=False, log_level="warning")


if __name__ == "__main__":
    main()
