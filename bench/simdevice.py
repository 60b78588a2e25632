"""A simulated GPU: a ``forward`` whose cost follows a batch-latency curve ``t(b)``, and the real service around it.

No GPU has been lent to this project, so the batch scheduler has only ever fed a CPU model that holds both
cores for its whole step. On a GPU the step runs asynchronously while the host decodes, prepares, fuses and
encodes the other frames; :class:`SimPipeline` stands for that:

- ``prepare`` and ``finish`` are the real pipeline's (the embedded model's, at the processing resolution the
  bench sets), so every CPU stage of the frame path is the real one;
- ``forward(batch)`` does the host work a GPU step has around it (stacking the prepared batch and staging it
  in the compute dtype, bf16; copying each frame's output maps into host memory), and in between holds the
  :class:`SimDevice` for ``curve.seconds(b, size)``, sleeping, so the GIL is free while the "device" runs;
- the maps are the real model's for that padded size (one real call per size, cached), so ``finish``, the
  alignment, the fusion and the encoders see real maps.

:class:`SimDevice` is one device's timeline: steps run one at a time in the order they are handed over (a
CUDA stream), each starts when it is handed over or when the one before ends, whichever is later, and
lasts exactly ``t(b)`` on that timeline; the host thread that handed it over sleeps until its end. Host
lateness (a thread woken late on a loaded machine) delays the host, never the device: the next step still
starts at the previous one's end if it was handed over by then. So the busy fraction measures what the
scheduler and the CPU stages let the device do.

The curves (``t(b, size)`` in seconds, ``size`` the padded processing size, i.e. the batch key):

- :class:`FloorCurve`: the FLOP floor of ``bench/NOTES.md``: the step's FLOPs (``bench/results/flops_sd2.json``,
  counted on the SD2 configs) at 800 TFLOP/s, linear in the batch (a 480x640 frame: 11.5 ms unpadded, 12.25 ms
  as the 512x640 step the pipeline pads it to);
- :class:`AffineCurve` ``predicted``: the NOTES' predictions for 512x640 in bf16 (batch 1 ~40 ms, ~30 ms a
  frame at batch 8: ``t(b) = 11.4 + 28.6 b`` ms), scaled to other sizes by their FLOPs;
- :class:`TableCurve`: fitted from ``bench/gpu.py``'s JSON (the matrix cells' p50 of ``pipe.forward``, per
  dtype, size and batch): piecewise linear in the batch, scaled by FLOPs to a size it did not measure.

Served as the app under test by ``bench/simgpu.py``::

    python bench/simdevice.py --port 8123 --curve floor [--processing-resolution 0] [--warm 480x640,720x1280]

Scheduler settings come from the environment (``SILICA_MAX_BATCH_SIZE`` ...). The process reads commands on
stdin, one a line, and answers each with one JSON line on stdout: ``stats T0 T1`` (the device's steps in that
``time.monotonic()`` window: this clock is the same in every process of the machine), ``steps T0 T1`` (the
steps themselves), ``cpu 0 0`` (CPU seconds of the process's threads so far, by role: :func:`thread_cpu`),
``quit``.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

REPO = Path(__file__).resolve().parents[1]
FLOPS_FILE = REPO / "bench" / "results" / "flops_sd2.json"
#: the size the NOTES' predictions are given at: a 480x640 frame processed natively, padded to 512x640
ANCHOR = (512, 640)
H100_TFLOPS = 800.0

Size = tuple[int, int]


def size_key(size: Size) -> str:
    return f"{int(size[0])}x{int(size[1])}"


def parse_size(text: str) -> Size:
    h, w = str(text).lower().split("x")
    return int(h), int(w)


# ----------------------------------------------------------------------------------------------
# FLOPs of one step per padded size (the full-size SD2 model)

_FLOPS: dict[str, float] = {}


def step_flops(size: Size) -> float:
    """FLOPs of one frame's step at padded ``size``: ``bench/results/flops_sd2.json``, else counted on meta-device
    copies of the SD2 configs (``bench/flops.py``, about a second)."""
    key = size_key(size)
    if not _FLOPS and FLOPS_FILE.exists():
        for k, v in json.loads(FLOPS_FILE.read_text())["sizes"].items():
            _FLOPS[k] = float(v["per_image_flops"]["total"])
    if key not in _FLOPS:
        import importlib.util

        import torch
        from diffusers import AutoencoderKL, UNet2DConditionModel

        from silica_core.model.factory import sd2_configs

        spec = importlib.util.spec_from_file_location("flops_bench", REPO / "bench" / "flops.py")
        flops = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(flops)
        cfg = sd2_configs()
        with torch.device("meta"):
            unet, vae = UNet2DConditionModel(**cfg["unet"]), AutoencoderKL(**cfg["vae"])
        _FLOPS[key] = float(flops.count_flops_modules(unet, vae, 1, *size)["total"])
    return _FLOPS[key]


# ----------------------------------------------------------------------------------------------
# curves


class Curve:
    """``seconds(batch, size)``: one step's time on the device for ``batch`` frames of padded ``size``."""

    name = "curve"

    def seconds(self, batch: int, size: Size) -> float:
        raise NotImplementedError

    def capacity(self, batch: int, size: Size) -> float:
        """Frames/s of back-to-back steps of ``batch``."""
        return batch / self.seconds(batch, size)

    def params(self) -> dict:
        return {}

    def to_json(self, sizes=(ANCHOR,), batches=(1, 2, 4, 8, 16)) -> dict:
        return {"name": self.name, "kind": type(self).__name__, **self.params(),
                "ms": {size_key(s): {str(b): round(self.seconds(b, s) * 1e3, 3) for b in batches} for s in sizes}}


class FloorCurve(Curve):
    """The step's FLOPs at ``tflops`` TFLOP/s, linear in the batch: the fastest any GPU of that rate could be."""

    def __init__(self, tflops: float = H100_TFLOPS, name: str = "floor"):
        self.tflops, self.name = float(tflops), name

    def seconds(self, batch: int, size: Size) -> float:
        return batch * step_flops(size) / (self.tflops * 1e12)

    def params(self) -> dict:
        return {"tflops": self.tflops, "rule": "batch x FLOPs(size) / rate"}


class AffineCurve(Curve):
    """``t(b) = fixed + per_frame * b`` at ``anchor``, scaled to another size by its FLOPs."""

    def __init__(self, fixed_s: float, per_frame_s: float, *, anchor: Size = ANCHOR, name: str = "affine"):
        if fixed_s < 0 or per_frame_s <= 0:
            raise ValueError("an affine curve needs fixed >= 0 and per_frame > 0")
        self.fixed_s, self.per_frame_s, self.anchor, self.name = float(fixed_s), float(per_frame_s), anchor, name

    @classmethod
    def through(cls, b1_s: float, b8_per_frame_s: float, **kw) -> "AffineCurve":
        """The line through batch 1 taking ``b1_s`` and batch 8 taking ``8 * b8_per_frame_s``."""
        per = (8 * b8_per_frame_s - b1_s) / 7
        return cls(b1_s - per, per, **kw)

    def seconds(self, batch: int, size: Size) -> float:
        scale = 1.0 if tuple(size) == tuple(self.anchor) else step_flops(size) / step_flops(self.anchor)
        return (self.fixed_s + self.per_frame_s * batch) * scale

    def params(self) -> dict:
        return {"fixed_ms": round(self.fixed_s * 1e3, 3), "per_frame_ms": round(self.per_frame_s * 1e3, 3),
                "anchor": size_key(self.anchor), "rule": "(fixed + per_frame x batch) x FLOPs(size) / FLOPs(anchor)"}


def predicted_curve() -> AffineCurve:
    """bench/NOTES.md's prediction for an H100 in bf16 at 512x640: batch 1 ~35-45 ms, ~25-35 ms a frame at
    batch 8; the middle of each range."""
    return AffineCurve.through(0.040, 0.030, name="predicted")


class TableCurve(Curve):
    """Measured step times ``{size: {batch: seconds}}``: piecewise linear in the batch between measured batches,
    the last segment's slope beyond them (the first's below); a size not measured is the nearest measured one
    (by pixels) scaled by the two sizes' FLOPs."""

    def __init__(self, points: dict[str, dict[int, float]], *, name: str = "table", source: str = ""):
        self.points = {k: dict(sorted((int(b), float(s)) for b, s in v.items())) for k, v in points.items() if v}
        if not self.points:
            raise ValueError("a table curve needs at least one measured step")
        self.name, self.source = name, source

    @classmethod
    def from_gpu_json(cls, path: str | Path, dtype: Optional[str] = None) -> "TableCurve":
        """The ``matrix`` of a ``bench/gpu.py`` JSON (``gpu_bench.json``): each cell's ``p50_s`` for one dtype
        (``dtype``, else bf16 where measured, else the first measured), cells with an error or skipped left out."""
        data = json.loads(Path(path).read_text())
        cells = [c for c in data.get("matrix", []) if c.get("p50_s") and not c.get("error")]
        if not cells:
            raise ValueError(f"{path}: no measured matrix cell")
        dtypes = [c["dtype"] for c in cells]
        pick = dtype or ("bf16" if "bf16" in dtypes else dtypes[0])
        points: dict[str, dict[int, float]] = {}
        for c in cells:
            if c["dtype"] == pick:
                points.setdefault(c["size"], {})[int(c["batch"])] = float(c["p50_s"])
        if not points:
            raise ValueError(f"{path}: no measured cell of dtype {pick}")
        device = (data.get("env") or {}).get("device", "?")
        return cls(points, name=f"fitted ({pick}, {device})", source=str(path))

    def _at(self, table: dict[int, float], batch: int) -> float:
        bs = list(table)
        if len(bs) == 1:
            return table[bs[0]] * batch / bs[0]
        i = bisect.bisect_left(bs, batch)
        if i < len(bs) and bs[i] == batch:
            return table[batch]
        lo, hi = (bs[0], bs[1]) if i == 0 else (bs[-2], bs[-1]) if i >= len(bs) else (bs[i - 1], bs[i])
        slope = max(0.0, (table[hi] - table[lo]) / (hi - lo))
        return max(1e-6, table[lo] + slope * (batch - lo))

    def seconds(self, batch: int, size: Size) -> float:
        key = size_key(size)
        if key in self.points:
            return self._at(self.points[key], batch)
        pixels = size[0] * size[1]
        near = min(self.points, key=lambda k: abs(math.log(pixels / math.prod(parse_size(k)))))
        return self._at(self.points[near], batch) * step_flops(size) / step_flops(parse_size(near))

    def params(self) -> dict:
        return {"source": self.source, "measured_ms": {k: {str(b): round(s * 1e3, 3) for b, s in v.items()}
                                                       for k, v in self.points.items()},
                "rule": "piecewise linear in batch; other sizes scaled by FLOPs"}


def make_curve(spec: str, tflops: float = H100_TFLOPS) -> Curve:
    """``floor``, ``predicted``, or ``fitted=PATH[:DTYPE]`` (a bench/gpu.py JSON)."""
    if spec == "floor":
        return FloorCurve(tflops)
    if spec == "predicted":
        return predicted_curve()
    if spec.startswith("fitted="):
        path, _, dtype = spec[len("fitted="):].partition(":")
        return TableCurve.from_gpu_json(path, dtype or None)
    raise ValueError(f"unknown curve {spec!r}: floor, predicted or fitted=PATH[:DTYPE]")


# ----------------------------------------------------------------------------------------------
# the device


@dataclass
class Step:
    batch: int
    size: Size
    entered: float  # forward() called (time.monotonic())
    submitted: float  # handed to the device, after the host staged the batch
    start: float  # on the device's timeline
    end: float
    woke: float = 0.0  # the host thread saw the end
    returned: float = 0.0  # forward() returned, the outputs copied
    oldest_ready: float = 0.0  # the oldest frame of the batch was prepared (its decode ended)


class SimDevice:
    """One device's timeline; :meth:`run` blocks the calling host thread (sleeping: no GIL) for its step."""

    def __init__(self, curve: Curve, *, clock=time.monotonic):
        self.curve = curve
        self.clock = clock
        self._lock = threading.Lock()
        self._free_at = 0.0
        self.steps: list[Step] = []

    def run(self, batch: int, size: Size, *, entered: Optional[float] = None) -> Step:
        now = self.clock()
        with self._lock:
            start = max(now, self._free_at)
            end = start + self.curve.seconds(batch, size)
            self._free_at = end
            step = Step(batch, tuple(size), entered if entered is not None else now, now, start, end)
            self.steps.append(step)
        while (left := end - self.clock()) > 0:
            time.sleep(left)
        step.woke = self.clock()
        return step

    def window(self, t0: float, t1: float) -> list[Step]:
        with self._lock:
            return [s for s in self.steps if s.end > t0 and s.start < t1]

    def stats(self, t0: float, t1: float) -> dict:
        """What the device did in ``[t0, t1)``: busy fraction, frames/s (a step the window cuts counts for its
        share), the batch histogram and frames of the steps it overlaps, the host's side of the steps (its
        staging, the copy back, how late its thread woke after a step's end), idle gaps."""
        steps = self.window(t0, t1)
        span = max(t1 - t0, 1e-9)
        share = [(min(s.end, t1) - max(s.start, t0)) / (s.end - s.start) if s.end > s.start else 1.0 for s in steps]
        busy = sum(x * (s.end - s.start) for s, x in zip(steps, share))
        # a step the window cuts counts for its share of the window (its frames, its time)
        done = sum(x * s.batch for s, x in zip(steps, share))
        frames = sum(s.batch for s in steps)
        hist: dict[str, int] = {}
        for s in steps:
            hist[str(s.batch)] = hist.get(str(s.batch), 0) + 1
        gaps = [b.start - a.end for a, b in zip(steps, steps[1:]) if b.start > a.end]
        ms = lambda xs, q: round(float(np.percentile(xs, q)) * 1e3, 3) if len(xs) else None  # noqa: E731
        late = [s.woke - s.end for s in steps if s.woke]
        queued = [s.start - s.submitted for s in steps]
        stage = [s.submitted - s.entered for s in steps]
        copy = [s.returned - s.woke for s in steps if s.returned]
        waited = [s.entered - s.oldest_ready for s in steps if s.oldest_ready]
        return {"window_s": round(span, 3), "steps": len(steps), "frames": frames,
                "device_busy": round(busy / span, 4), "frames_per_s": round(done / span, 2),
                "capacity_at_batches_used": round(done / busy, 2) if busy else None,
                "batch_histogram": dict(sorted(hist.items(), key=lambda kv: int(kv[0]))),
                "mean_batch": round(frames / len(steps), 3) if steps else None,
                "idle_gaps": {"count": len(gaps), "total_ms": round(sum(gaps) * 1e3, 1), "p50_ms": ms(gaps, 50),
                              "p99_ms": ms(gaps, 99)},
                "host_stage_ms": {"p50": ms(stage, 50), "p99": ms(stage, 99)},
                "host_copy_ms": {"p50": ms(copy, 50), "p99": ms(copy, 99)},
                "waiting_for_device_ms": {"p50": ms(queued, 50), "p99": ms(queued, 99)},
                "host_wake_lateness_ms": {"p50": ms(late, 50), "p99": ms(late, 99),
                                          "max": round(max(late) * 1e3, 3) if late else None},
                "wait_before_step_ms": {"p50": ms(waited, 50), "p99": ms(waited, 99),
                                        "max": round(max(waited) * 1e3, 3) if waited else None}}


# ----------------------------------------------------------------------------------------------
# the pipeline around it


class SimPipeline:
    """The real pipeline (``prepare``, ``finish``, ``info``, the profile) with a simulated device's ``forward``."""

    def __init__(self, pipe, device: SimDevice, *, stage_dtype=None):
        import torch

        self._pipe = pipe
        self.device_sim = device
        self.device = "sim"  # not the CPU: the service hands it 2 batches at once (SILICA_BATCHES_IN_FLIGHT=0)
        self.stage_dtype = stage_dtype or torch.bfloat16
        self._maps: dict = {}
        self._lock = threading.Lock()

    def __getattr__(self, name):
        return getattr(self._pipe, name)

    def info(self) -> dict:
        d = dict(self._pipe.info())
        d["device"] = f"simulated ({self.device_sim.curve.name})"
        d["simulated_curve"] = self.device_sim.curve.to_json()
        return d

    def prepare(self, image, **kw):
        p = self._pipe.prepare(image, **kw)
        p.ready_at = time.monotonic()  # the frame is ready for its step (its decode's last stage ended)
        return p

    def maps(self, prepared) -> np.ndarray:
        """``[planes, Hp, Wp]`` float32: the real model's maps for one frame of this padded size (computed on
        the first call of the size, kept)."""
        key = prepared.batch_key
        with self._lock:
            if key not in self._maps:
                raw = self._pipe.forward([prepared])[0]
                planes = [raw.depth] if raw.glass is None else [raw.glass, raw.depth]
                if raw.glass_lo is not None:
                    planes.append(raw.glass_lo)
                self._maps[key] = np.ascontiguousarray(np.stack(planes), dtype=np.float32)
            return self._maps[key]

    def warm(self, frame_sizes) -> None:
        """Compute the maps for frames of these ``(H, W)`` before traffic (a real call per padded size)."""
        for h, w in frame_sizes:
            self.maps(self._pipe.prepare(np.zeros((h, w, 3), np.uint8)))

    def forward(self, batch, **kw):  # noqa: ARG002 (the pipeline's split_on_oom: a simulated device has no memory)
        import torch

        from silica_core.model.pipeline import RawMaps

        entered = time.monotonic()
        keys = {p.batch_key for p in batch}
        if len(keys) != 1:
            raise ValueError(f"one forward batch needs one padded size, got {sorted(keys)}")
        one = self.maps(batch[0])
        # the host's part of the step before the device: the batch stacked and staged in the compute dtype
        staged = torch.stack([p.tensor for p in batch]).to(self.stage_dtype)
        step = self.device_sim.run(len(batch), batch[0].batch_key, entered=entered)
        del staged
        # ... and after it: every frame's maps copied into host memory, one array per batch, as `.cpu()` does
        out = np.empty((len(batch),) + one.shape, np.float32)
        out[...] = one
        step.oldest_ready = min(getattr(p, "ready_at", entered) for p in batch)
        glass, lo = self._pipe.profile.has_mask, one.shape[0] == 3
        res = [RawMaps(o[0], o[1], o[2] if lo else None) if glass else RawMaps(None, o[0]) for o in out]
        step.returned = time.monotonic()
        return res


# ----------------------------------------------------------------------------------------------
# the server bench/simgpu.py starts


#: a thread's role in the service, by its name: the event loop (HTTP, multipart, the WebSocket, the scheduler),
#: the CPU pool (decode + prepare, finish + encode), the model threads (a step's host staging and copy back)
ROLES = (("MainThread", "event_loop"), ("silica-cpu", "cpu_pool"), ("silica-model", "model_threads"))


def thread_cpu() -> dict:
    """CPU seconds (user + system) of this process's threads so far, summed by role (:data:`ROLES`; the rest:
    ``other``), read from the kernel's per-thread counters (psutil), so no stage is timed by the wall clock."""
    import psutil

    names = {t.native_id: t.name for t in threading.enumerate()}
    out = {role: 0.0 for _, role in ROLES} | {"other": 0.0}
    for t in psutil.Process().threads():
        name = names.get(t.id, "")
        role = next((r for prefix, r in ROLES if name.startswith(prefix)), "other")
        out[role] += t.user_time + t.system_time
    return {k: round(v, 4) for k, v in out.items()}


def _control(device: SimDevice) -> None:
    """stdin commands -> one JSON line each on stdout (see the module docstring)."""
    for line in sys.stdin:
        cmd, *args = line.split()
        if cmd == "quit":
            break
        try:
            t0, t1 = float(args[0]), float(args[1])
            if cmd == "cpu":
                out = thread_cpu()
            elif cmd == "stats":
                out = device.stats(t0, t1)
            elif cmd == "steps":
                out = [[s.batch, round(s.start, 6), round(s.end, 6)] for s in device.window(t0, t1)]
            else:
                out = {"error": f"unknown command {cmd!r}"}
        except Exception as exc:  # noqa: BLE001 (answered, never fatal)
            out = {"error": repr(exc)}
        sys.stdout.write(json.dumps(out) + "\n")
        sys.stdout.flush()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--curve", default="floor", help="floor, predicted, or fitted=PATH[:DTYPE] (bench/gpu.py JSON)")
    ap.add_argument("--tflops", type=float, default=H100_TFLOPS, help="the floor curve's rate")
    ap.add_argument("--processing-resolution", type=int, default=0,
                    help="the model's long edge (0 = native: a 480x640 frame is a 512x640 step, as bench/NOTES.md plans)")
    ap.add_argument("--warm", default="480x640,720x1280", help="frame sizes HxW whose maps are computed first")
    a = ap.parse_args()

    import uvicorn

    from app.http.connection import uvicorn_config
    from app.main import create_app
    from app.settings import Settings
    from silica_core.model.pipeline import SilicaPipeline

    settings = Settings(host=a.host, port=a.port, log_level="warning", access_log=False,
                        processing_resolution=a.processing_resolution)
    device = SimDevice(make_curve(a.curve, a.tflops))
    pipe = SimPipeline(SilicaPipeline.from_pretrained(device="cpu", processing_resolution=a.processing_resolution),
                       device)
    pipe.warm([parse_size(s) for s in a.warm.split(",") if s])
    threading.Thread(target=_control, args=(device,), daemon=True, name="simdevice-control").start()
    uvicorn.Server(uvicorn_config(create_app(settings, pipeline=pipe), settings)).run()


if __name__ == "__main__":
    main()
