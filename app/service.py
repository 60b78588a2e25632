"""One frame's path, shared by HTTP and WebSocket: options -> decode -> schedule -> finish -> encode.

CPU stages (image / depth decoding and validation, ``pipeline.prepare``, ``pipeline.finish``,
alignment / fusion / back-projection, output encoding) run in a thread pool; the model's
``forward`` runs in the scheduler's single model thread. The event loop only moves bytes.
"""

from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from silica_core import wire
from silica_core.errors import CodecError, InputError, UnsupportedFormatError
from silica_core.maths.frame import check_sensor_depth, process_frame
from silica_core.maths.geometry import Intrinsics
from silica_core.wire.codecs import NPY_MAGIC, PNG_MAGIC, ZSTD_MAGIC, decode_depth_npy, decode_depth_png16, decode_image
from silica_core.wire.options import FrameFields

from .errors import ServiceError
from .metrics import Metrics
from .scheduler import BatchScheduler, Job
from .settings import Settings

log = logging.getLogger("app.service")

#: response kinds and their media types
MEDIA_TYPES = wire.RESULT_MEDIA_TYPES
_ACCEPT_ALIASES = {"application/json": "json", wire.BINARY_MEDIA_TYPE: "binary", "application/msgpack": "msgpack",
                   "application/x-msgpack": "msgpack", "application/vnd.msgpack": "msgpack"}


# ----------------------------------------------------------------------------------------------
# options


@dataclass(frozen=True)
class FrameOptions:
    """What the client asked for, validated (from :mod:`silica_core.wire.options`, where the request fields
    are declared). ``outputs=None`` means the default for each frame."""

    outputs: Optional[tuple[str, ...]] = None
    formats: dict = field(default_factory=dict)
    intrinsics: Optional[Intrinsics] = None
    depth_scale: float = 1000.0
    timeout_s: float = 30.0
    fusion: str = "replace"

    @classmethod
    def from_fields(cls, fields: FrameFields, default_ms: float, max_ms: float) -> "FrameOptions":
        return cls(outputs=fields.outputs, formats=dict(fields.formats), intrinsics=fields.intrinsics_obj(),
                   depth_scale=fields.depth_scale, timeout_s=fields.deadline_s(default_ms, max_ms),
                   fusion=fields.fusion)

    def check(self, available: tuple[str, ...] = tuple(wire.OUTPUTS)) -> None:
        """What holds for every frame: the outputs are the model's (else ``output_unavailable``) and
        points come with intrinsics (``intrinsics_required``)."""
        missing = [o for o in (self.outputs or ()) if o not in available]
        if missing:
            raise InputError(f"this model cannot give {', '.join(missing)}: "
                             + ("it has no glass head (a depth-only checkpoint); " if "mask" not in available else "")
                             + f"available: {', '.join(available)}", code="output_unavailable")
        if self.outputs is not None and "points" in self.outputs and self.intrinsics is None:
            raise InputError("points need intrinsics 'fx,fy,cx,cy'", code="intrinsics_required")

    def resolve_outputs(self, has_depth: bool, available: tuple[str, ...] = tuple(wire.OUTPUTS),
                        base: tuple[str, ...] = ("mask", "disparity")) -> tuple[str, ...]:
        """The outputs for one frame: :meth:`check`, then metric outputs need depth (``depth_required``).
        ``available`` and ``base`` (the default without depth) are the model's (:attr:`Service.outputs`)."""
        self.check(available)
        if self.outputs is None:
            outs = list(base)
            if has_depth:
                outs.append("fused_depth")
                if self.intrinsics is not None:
                    outs.append("points")
            return tuple(outs)
        missing_depth = [o for o in self.outputs if o in wire.METRIC_OUTPUTS]
        if missing_depth and not has_depth:
            raise InputError(f"{', '.join(missing_depth)} need sensor depth: send `depth` with the image",
                             code="depth_required")
        return self.outputs

    def public(self) -> dict:
        i = self.intrinsics
        return {"outputs": list(self.outputs) if self.outputs is not None else None, "formats": dict(self.formats),
                "intrinsics": [i.fx, i.fy, i.cx, i.cy] if i else None, "depth_scale": self.depth_scale,
                "deadline_ms": round(self.timeout_s * 1000.0, 3), "fusion": self.fusion}


def choose_kind(accept: Optional[str]) -> str:
    """Response kind from an ``Accept`` header (q-values honoured); JSON when anything goes."""
    if not accept or not accept.strip():
        return "json"
    best, best_q, wildcard = None, -1.0, False
    for part in accept.split(","):
        bits = [b.strip() for b in part.split(";")]
        media = bits[0].lower()
        q = 1.0
        for b in bits[1:]:
            if b.startswith("q="):
                try:
                    q = float(b[2:])
                except ValueError:
                    q = 0.0
        if q <= 0:
            continue
        if media in _ACCEPT_ALIASES and q > best_q:
            best, best_q = _ACCEPT_ALIASES[media], q
        elif media in ("*/*", "application/*"):
            wildcard = True
    if best is not None:
        return best
    if wildcard:
        return "json"
    raise ServiceError("not_acceptable", f"cannot answer with {accept!r}; accept one of {', '.join(_ACCEPT_ALIASES)}")


# ----------------------------------------------------------------------------------------------
# the frame path


@dataclass
class Decoded:
    prepared: Any  # silica_core.model.pipeline.PreparedImage
    height: int
    width: int
    sensor: Optional[np.ndarray]
    outputs: tuple[str, ...]
    options: FrameOptions
    decode_s: float


class Service:
    """The model plus the scheduler plus the CPU pool; one per process."""

    def __init__(self, settings: Settings, pipeline, metrics: Metrics):
        self.settings = settings
        self.pipe = pipeline
        self.metrics = metrics
        self.model_name = getattr(getattr(pipeline, "config", None), "name", "silica")
        has_mask, kind = getattr(pipeline, "has_mask", True), getattr(pipeline, "depth_kind", "disparity")
        #: what this model can give, and its default outputs before depth-dependent ones
        self.outputs = (wire.model_outputs(has_mask, kind), wire.base_outputs(has_mask, kind))
        self.cpu = ThreadPoolExecutor(max_workers=settings.cpu_threads, thread_name_prefix="silica-cpu")
        self.scheduler = BatchScheduler(
            pipeline.forward,
            max_batch_size=settings.max_batch_size,
            max_batch_delay_s=settings.max_batch_delay_ms / 1000.0,
            max_queue=settings.max_queue,
            isolate_failures=settings.isolate_failures,
            observer=metrics,
        )
        metrics.bind_queue(lambda: self.scheduler.depth, lambda: self.scheduler.running)

    # --- the queue, for the runtime and the stream sessions (nobody else reaches into the scheduler)

    @property
    def queued(self) -> int:
        """Frames waiting for the model."""
        return self.scheduler.depth

    def cancel_lane(self, lane: str, reason: str = "cancelled") -> int:
        """Drop a lane's queued frames (their futures raise); returns how many."""
        return self.scheduler.cancel_lane(lane, reason)

    async def wait_idle(self) -> None:
        """Until nothing is queued or in the model."""
        await self.scheduler.wait_idle()

    def close_queue(self) -> None:
        """Refuse new frames from now on (draining is over)."""
        self.scheduler.close()

    async def start(self) -> None:
        await self.scheduler.start()

    async def stop(self) -> None:
        await self.scheduler.stop()
        self.cpu.shutdown(wait=False, cancel_futures=True)

    async def _in_pool(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self.cpu, fn, *args)

    # --- 1. decode (thread pool)

    def _decode_depth(self, data: bytes, scale: float, image_hw: tuple[int, int]) -> np.ndarray:
        if data.startswith(PNG_MAGIC):
            return decode_depth_png16(data, scale, max_pixels=self.settings.max_pixels)
        if data.startswith((ZSTD_MAGIC, NPY_MAGIC)):
            # the header is checked before inflating: at most a float64 map of the image's size
            return decode_depth_npy(data, shape=image_hw, max_bytes=image_hw[0] * image_hw[1] * 8)
        raise UnsupportedFormatError("depth must be a 16-bit PNG (depth_scale units per metre) or a float32 .npy "
                                     "in metres")

    def _decode(self, image: bytes, depth: Optional[bytes], options: FrameOptions) -> Decoded:
        t0 = time.perf_counter()
        outputs = options.resolve_outputs(depth is not None, *self.outputs)
        rgb = decode_image(image, max_pixels=self.settings.max_pixels, formats=self.settings.image_formats)
        H, W = rgb.shape[:2]
        if options.intrinsics is not None:
            options.intrinsics.check_image(H, W)
        sensor = None
        if depth is not None:
            if not depth:
                raise CodecError("the depth part is empty", code="empty_payload")
            sensor = check_sensor_depth(self._decode_depth(depth, options.depth_scale, (H, W)), (H, W))
        prepared = self.pipe.prepare(rgb)
        dt = time.perf_counter() - t0
        self.metrics.observe_stage("decode", dt)
        return Decoded(prepared, H, W, sensor, outputs, options, dt)

    async def decode(self, image: bytes, depth: Optional[bytes], options: FrameOptions) -> Decoded:
        return await self._in_pool(self._decode, image, depth, options)

    # --- 2. schedule

    def submit(self, decoded: Decoded, *, lane: str, deadline: float, latest_wins: bool = False) -> Job:
        return self.scheduler.submit(decoded.prepared, key=decoded.prepared.batch_key, lane=lane, deadline=deadline,
                                     latest_wins=latest_wins)

    # --- 3. finish + encode (thread pool)

    def _finish(self, decoded: Decoded, raw, job: Job, kind: str, head: dict, arrival: float,
                loop_now) -> bytes:
        t0 = time.perf_counter()
        pred = self.pipe.finish(decoded.prepared, raw)
        want_points = "points" in decoded.outputs
        res = process_frame(pred.depth_map, pred.mask, decoded.sensor, decoded.options.intrinsics,
                            want_points=want_points, point_stride=self.settings.point_stride, space=pred.depth_kind,
                            fusion=decoded.options.fusion)
        t1 = time.perf_counter()
        arrays = {"mask": pred.mask, "glass_prob": pred.glass_prob, "disparity": pred.disparity,
                  "depth_map": pred.depth_map,
                  "aligned_depth": res.aligned_depth, "fused_depth": res.fused_depth, "points": res.points}
        metas, blobs = {}, {}
        for name in decoded.outputs:
            metas[name], blobs[name] = wire.encode_output(name, arrays[name], decoded.options.formats.get(name))
        t2 = time.perf_counter()
        self.metrics.observe_stage("postprocess", t1 - t0)
        self.metrics.observe_stage("encode", t2 - t1)
        timings = {"decode": decoded.decode_s * 1e3, "queue": job.queue_s * 1e3, "compute": job.compute_s * 1e3,
                   "postprocess": (t1 - t0) * 1e3, "encode": (t2 - t1) * 1e3,
                   "total": (loop_now() - arrival) * 1e3}
        doc = {
            **head,
            "model": self.model_name,
            "image": {"height": decoded.height, "width": decoded.width},
            "alignment": res.alignment.to_dict() if res.alignment is not None else None,
            "fusion": res.fusion,
            "glass_fraction": float(np.mean(pred.mask)) if pred.mask is not None else None,
            "depth_kind": pred.depth_kind,
            "batch_size": job.batch_size,
            "timings_ms": {k: round(v, 3) for k, v in timings.items()},
        }
        return wire.encode_result(doc, metas, blobs, kind)

    async def finish(self, decoded: Decoded, raw, job: Job, *, kind: str, head: dict, arrival: float) -> bytes:
        loop = asyncio.get_running_loop()
        return await self._in_pool(self._finish, decoded, raw, job, kind, head, arrival, loop.time)

    # --- the whole path for one HTTP request

    async def predict(self, image: bytes, depth: Optional[bytes], options: FrameOptions, *, kind: str, head: dict,
                      arrival: float, lane: str = "http") -> bytes:
        if self.scheduler.full:  # refuse before spending CPU on decoding
            self.metrics.on_reject("queue_full")
            raise ServiceError("queue_full", f"the queue is full ({self.settings.max_queue} frames waiting); "
                                             "retry later")
        decoded = await self.decode(image, depth, options)
        job = self.submit(decoded, lane=lane, deadline=arrival + options.timeout_s)
        raw = await job.future
        return await self.finish(decoded, raw, job, kind=kind, head=head, arrival=arrival)

    async def warmup(self, height: int = 480, width: int = 640) -> float:
        """Synthetic frames (with depth and intrinsics) through the whole path, alone and then as a full
        batch (the first calls of each batch shape set kernels up and are several times slower); returns
        seconds."""
        from silica_core.wire.codecs import encode_depth_png16, encode_jpeg

        t0 = time.perf_counter()
        yy, xx = np.mgrid[0:height, 0:width]
        rgb = np.stack([xx * 255 // width, yy * 255 // height, np.full_like(xx, 128)], -1).astype(np.uint8)
        depth = encode_depth_png16(np.full((height, width), 1.5, np.float32) + yy / height)
        opts = FrameOptions(intrinsics=Intrinsics(500.0, 500.0, width / 2, height / 2), timeout_s=600.0)
        loop = asyncio.get_running_loop()
        jpeg = await self._in_pool(encode_jpeg, rgb)
        n = min(self.settings.max_batch_size, self.settings.max_queue)
        for size in dict.fromkeys((1, n)):
            await asyncio.gather(*(self.predict(jpeg, depth, opts, kind="binary", head={}, arrival=loop.time(),
                                                lane="warmup") for _ in range(size)))
        return time.perf_counter() - t0
