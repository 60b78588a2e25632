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
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from silica_protocol import wire
from silica_protocol.errors import CodecError, UnsupportedFormatError
from silica_protocol.maths.frame import check_sensor_depth, process_frame
from silica_protocol.maths.geometry import SensorDepth
from silica_protocol.maths.units import UnitDepth
from silica_protocol.wire.codecs import (
    JXL_MAGICS,
    NPY_MAGIC,
    PNG_MAGIC,
    ZSTD_MAGIC,
    decode_depth_npy,
    decode_image,
    decode_image_at_least,
    decode_units_jxl,
    decode_units_png16,
    depth_size,
    encode_depth_png16,
    encode_jpeg,
)
from silica_protocol.wire.options import FrameFields, PredictFields
from silica_protocol.wire.sizes import MAX_DOWNSIZE, frame_size

from .admission import Admission, image_pixels
from .errors import ServiceError
from .metrics import Metrics
from .scheduler import BatchScheduler, DeadlineExceeded, Job, StepTimes
from .settings import Settings

log = logging.getLogger("app.service")

# ----------------------------------------------------------------------------------------------
# the frame path


def _in_time(until: Optional[float]) -> None:
    if until is not None and time.monotonic() >= until:
        raise DeadlineExceeded("the deadline passed before the frame could be decoded (it waited for a CPU worker)")


def batches_in_flight(settings: Settings, pipeline) -> int:
    """``SILICA_BATCHES_IN_FLIGHT``, or for 0: 1 when the model runs on the CPU (its forward takes every core, a
    second one would only compete), 2 on any other device (``pipeline.device``), whose steps run while the host
    stages the next batch.

    >>> batches_in_flight(Settings(), type("P", (), {"device": "cuda:0"})())
    2
    """
    if settings.batches_in_flight:
        return settings.batches_in_flight
    return 1 if str(getattr(pipeline, "device", "cpu")).startswith("cpu") else 2


@dataclass
class Decoded:
    prepared: Any  # silica_core.model.pipeline.PreparedImage
    height: int
    width: int
    sensor: Optional[SensorDepth]  # a 16-bit frame stays integer units (UnitDepth)
    outputs: tuple[str, ...]
    options: FrameFields  # the request's options, its deadline resolved (silica_protocol.wire.options)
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
        self.model_outputs = wire.ModelOutputs.of(has_mask, kind)
        # each pool thread runs torch kernels on itself alone (SilicaPipeline.init_cpu_thread): the model's
        # threads keep the cores
        self.cpu = ThreadPoolExecutor(max_workers=settings.cpu_threads, thread_name_prefix="silica-cpu",
                                      initializer=getattr(pipeline, "init_cpu_thread", None))
        self.scheduler = BatchScheduler(
            pipeline.forward,
            max_batch_size=settings.max_batch_size,
            max_batch_delay_s=settings.max_batch_delay_ms / 1000.0,
            max_queue=settings.max_queue,
            isolate_failures=settings.isolate_failures,
            observer=metrics,
            max_in_flight=batches_in_flight(settings, pipeline),
            adaptive_delay=settings.adaptive_batch_delay,
            max_queue_s=settings.max_queue_ms / 1000.0,
        )
        metrics.bind_queue(lambda: self.scheduler.depth, lambda: self.scheduler.running)
        #: admission by image pixels in flight, for HTTP and the stream alike (:meth:`admit`, :meth:`done`)
        self.admission = Admission(settings.max_pixels_in_flight, settings.max_pixels, settings.trim_after_pixels,
                                   self.cpu, observer=metrics, on_trim=lambda: metrics.malloc_trims.inc())
        metrics.bind_admission(self.admission)

    # --- 0. admission (HTTP: predict does it; the stream holds a frame's ticket across its tasks)

    async def admit(self, image: bytes, deadline: Optional[float], depth: Optional[bytes] = None) -> tuple[int, int]:
        """Wait for room for the frame's pixels (``SILICA_MAX_PIXELS_IN_FLIGHT``, from the headers): its
        image's, or its depth's when that is larger (the outputs are made at the depth's size, the image may
        be sent downsized). A frame holds them from before it is decoded until its answer is encoded. Returns
        the ticket for :meth:`done`; raises :class:`~app.admission.Overloaded` or
        :class:`~app.scheduler.DeadlineExceeded`."""
        at = depth_size(depth) if depth else None
        px = image_pixels(image)  # (its header, read once)
        # (a depth more than MAX_DOWNSIZE times the image per side is refused at decoding: never counted beyond)
        pixels = max(px, min(at[0] * at[1], px * MAX_DOWNSIZE ** 2)) if at else px
        return await self.admission.admit(pixels, deadline)

    def done(self, ticket: tuple[int, int]) -> None:
        """The frame is answered (or failed): its pixels back (and the heap trimmed after large frames)."""
        self.admission.done(ticket)

    @property
    def pixels(self):
        """The pixel budget (:class:`~app.admission.PixelBudget`): in flight, waiting, peak."""
        return self.admission.pixels

    @property
    def trims(self) -> int:
        """How often the heap was handed back after large frames."""
        return self.admission.trims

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

    def _decode_depth(self, data: bytes, scale: float, image_hw: tuple[int, int]) -> SensorDepth:
        """Integer depth (PNG, JPEG XL, an 8/16-bit .npy) as its units, a float .npy as metres."""
        if data.startswith(PNG_MAGIC):
            return UnitDepth(decode_units_png16(data, max_pixels=self.settings.max_pixels), scale)
        if data.startswith((ZSTD_MAGIC, NPY_MAGIC)):
            # the header is checked before inflating: at most a float64 map of 64x the image's pixels (an
            # image sent downsized to the model's size, up to 8x per side)
            # the header's size is checked first: the image's, or the image's at up to MAX_DOWNSIZE per side
            limit = min(self.settings.max_pixels, image_hw[0] * image_hw[1] * MAX_DOWNSIZE ** 2)
            return decode_depth_npy(data, shape=lambda hw: frame_size(image_hw, hw), max_bytes=limit * 8, scale=scale,
                                    keep_units=True)
        if data.startswith(JXL_MAGICS):
            return UnitDepth(decode_units_jxl(data, max_pixels=self.settings.max_pixels), scale)
        raise UnsupportedFormatError("depth must be a 16-bit PNG or a lossless JPEG XL (depth_scale units per "
                                     "metre), a uint16 .npy(.zst) of the same units, or a float32 .npy(.zst) in "
                                     "metres")

    def _decode(self, image: bytes, depth: Optional[bytes], options: FrameFields, until: Optional[float] = None
                ) -> Decoded:
        """``until``: the frame's deadline in ``time.monotonic()``; a frame past it when its decoding would
        begin (it waited for a CPU worker) is not decoded: the worker is free for the next."""
        t0 = time.perf_counter()
        outputs = options.outputs_for(depth is not None, self.model_outputs)
        _in_time(until)
        draft = getattr(self.pipe, "draft_size", None) if self.settings.jpeg_draft else None
        if draft is not None:  # only the model looks at the RGB: a JPEG needs no more than its input size
            margin = self.settings.jpeg_draft_margin
            rgb, (H, W) = decode_image_at_least(image, lambda h, w: draft(h, w, margin),
                                                max_pixels=self.settings.max_pixels,
                                                formats=self.settings.image_formats, keep_pil=True)
        else:
            rgb = decode_image(image, max_pixels=self.settings.max_pixels, formats=self.settings.image_formats)
            H, W = rgb.shape[:2]
        sensor = None
        if depth is not None:
            if not depth:
                raise CodecError("the depth part is empty", code="empty_payload")
            _in_time(until)
            sensor = self._decode_depth(depth, options.depth_scale, (H, W))
            H, W = frame_size((H, W), sensor.shape[:2])  # the depth's, when the image was sent downsized
            sensor = check_sensor_depth(sensor, (H, W), copy=False)
        if options.intrinsics is not None:
            options.intrinsics_obj().check_image(H, W)
        # the maps come back at (H, W): the image's, or the depth's when the image was sent (or decoded) smaller
        prepared = self.pipe.prepare(rgb, original_size=(H, W))
        dt = time.perf_counter() - t0
        self.metrics.observe_stage("decode", dt)
        return Decoded(prepared, H, W, sensor, outputs, options, dt)

    async def decode(self, image: bytes, depth: Optional[bytes], options: FrameFields,
                     deadline: Optional[float] = None) -> Decoded:
        """Decoded in the CPU pool; ``deadline`` (``loop.time()``): not started past it
        (:class:`~app.scheduler.DeadlineExceeded`)."""
        until = None if deadline is None else time.monotonic() + (deadline - asyncio.get_running_loop().time())
        return await self._in_pool(self._decode, image, depth, options, until)

    # --- 2. schedule

    def submit(self, decoded: Decoded, *, lane: str, deadline: float, latest_wins: bool = False) -> Job:
        return self.scheduler.submit(decoded.prepared, key=decoded.prepared.batch_key, lane=lane, deadline=deadline,
                                     latest_wins=latest_wins)

    # --- 3. finish + encode (thread pool)

    def _finish(self, decoded: Decoded, raw, job: Job, kind: str, head: dict, arrival: float,
                loop_now) -> bytes:
        t0 = time.perf_counter()
        at_model = decoded.options.resolution == "model"
        pred = self.pipe.finish(decoded.prepared, raw, at=decoded.options.resolution,
                                mask_threshold=decoded.options.mask_threshold)
        want_points = "points" in decoded.outputs
        res = process_frame(pred.depth_map, pred.mask, None if at_model else decoded.sensor,
                            decoded.options.intrinsics_obj(),
                            want_points=want_points, point_stride=self.settings.point_stride, space=pred.depth_kind,
                            fusion=decoded.options.fusion, fit_select=self.pipe.profile.fit_select,
                            alignment=decoded.options.alignment)
        t1 = time.perf_counter()
        arrays = {"mask": lambda: pred.mask, "glass_prob": lambda: pred.glass_prob, "disparity": lambda: pred.disparity,
                  "depth_map": lambda: pred.depth_map, "aligned_depth": lambda: res.aligned_depth,
                  "fused_depth": lambda: res.fused, "points": lambda: res.points}  # made only when asked for
        metas, blobs = {}, {}
        for name in decoded.outputs:
            metas[name], blobs[name] = wire.encode_output(name, arrays[name](), decoded.options.formats.get(name))
        t2 = time.perf_counter()
        self.metrics.observe_stage("postprocess", t1 - t0)
        self.metrics.observe_stage("encode", t2 - t1)
        timings = {"decode": decoded.decode_s * 1e3, "queue": job.queue_s * 1e3, "compute": job.compute_s * 1e3,
                   "postprocess": (t1 - t0) * 1e3, "encode": (t2 - t1) * 1e3,
                   "total": (loop_now() - arrival) * 1e3}
        extra = {}
        if at_model:  # how the robot brings the maps to the image size (silica_protocol.maths.resize.enlarge)
            extra["maps"] = {"size": list(pred.depth_map.shape), "for_size": [decoded.height, decoded.width],
                             "resize": self.pipe.map_resize,
                             "mask_threshold": self.pipe.resolve_mask_threshold(decoded.options.mask_threshold),
                             "fit_select": self.pipe.profile.fit_select, "alignment": decoded.options.alignment}
        doc = wire.ResultDocument(
            **head, model=self.model_name, image={"height": decoded.height, "width": decoded.width}, outputs=metas,
            alignment=res.alignment.to_dict() if res.alignment is not None else None, fusion=res.fusion,
            glass_fraction=np.count_nonzero(pred.mask) / pred.mask.size if pred.mask is not None else None,
            depth_kind=pred.depth_kind, batch_size=job.batch_size,
            timings_ms={k: round(v, 3) for k, v in timings.items()}, **extra)
        return wire.encode_result(doc, blobs, kind)

    async def finish(self, decoded: Decoded, raw, job: Job, *, kind: str, head: dict, arrival: float) -> bytes:
        loop = asyncio.get_running_loop()
        return await self._in_pool(self._finish, decoded, raw, job, kind, head, arrival, loop.time)

    # --- the whole path for one HTTP request

    async def predict(self, image: bytes, depth: Optional[bytes], options: FrameFields, *, kind: str, head: dict,
                      arrival: float, lane: str = "http") -> bytes:
        """One frame, admitted, decoded, computed and encoded (an HTTP request; the stream runs the same
        steps itself, a frame's ticket held across its tasks)."""
        ticket = await self.admit(image, arrival + options.timeout_s, depth)
        try:
            if self.scheduler.full:  # refuse before spending CPU on decoding
                self.metrics.on_reject("queue_full")
                why = (f"{self.settings.max_queue} frames waiting" if self.scheduler.depth >= self.settings.max_queue
                       else f"its frames would keep the model busy for over {self.settings.max_queue_ms:.0f} ms")
                raise ServiceError("queue_full", f"the queue is full ({why}); retry later")
            decoded = await self.decode(image, depth, options, deadline=arrival + options.timeout_s)
            job = self.submit(decoded, lane=lane, deadline=arrival + options.timeout_s)
            raw = await job.future
            return await self.finish(decoded, raw, job, kind=kind, head=head, arrival=arrival)
        finally:
            self.done(ticket)

    async def warmup(self, height: int = 480, width: int = 640) -> float:
        """Synthetic frames (with depth and intrinsics) through the whole path, alone and then as a full
        batch (the first calls of each batch shape set kernels up and are several times slower); returns
        seconds."""
        t0 = time.perf_counter()
        yy, xx = np.mgrid[0:height, 0:width]
        rgb = np.stack([xx * 255 // width, yy * 255 // height, np.full_like(xx, 128)], -1).astype(np.uint8)
        depth = encode_depth_png16(np.full((height, width), 1.5, np.float32) + yy / height)
        opts = PredictFields.parse({"intrinsics": (500.0, 500.0, width / 2, height / 2), "timeout_ms": 600_000.0})
        loop = asyncio.get_running_loop()
        jpeg = await self._in_pool(encode_jpeg, rgb)
        n = min(self.settings.max_batch_size, self.settings.max_queue)
        bound, self.scheduler.max_queue_s = self.scheduler.max_queue_s, 0.0  # (the set-up calls' times would trip it)
        try:
            for size in dict.fromkeys((1, n)):
                await asyncio.gather(*(self.predict(jpeg, depth, opts, kind="binary", head={}, arrival=loop.time(),
                                                    lane="warmup") for _ in range(size)))
        finally:
            self.scheduler.max_queue_s = bound
            self.scheduler.step_times = StepTimes()  # served frames' times from now on, not the set-up calls'
        return time.perf_counter() - t0
