"""Optional accelerations of :class:`~silica_core.model.pipeline.SilicaPipeline`'s device step.

``accelerate_pipeline(pipe, ...)`` puts an :class:`AcceleratedForward` on one pipeline *instance*
in place of its ``_forward_tensor``; ``pipe.forward`` / ``pipe(...)`` (and the OOM splitting there)
stay as they are. The accelerated step computes exactly what ``SilicaPipeline._forward_tensor``
computes (the paper's single step: VAE encode once, one U-Net call over both tasks, one VAE decode
of both outputs, clamp, channel mean, map to [0, 1]); only *how* it runs changes:

- ``pinned``: the batch is staged in page-locked host memory, already in the compute dtype (half the
  bytes for fp16/bf16; CPU and GPU round fp32 -> bf16/fp16 the same way), copied asynchronously, and
  the maps come back into page-locked memory. CUDA only; a no-op elsewhere.
- ``channels_last``: NHWC activations and weights (``None`` = on CUDA only, like the pipeline).
- ``attention``: which fused scaled-dot-product-attention kernels may run (``auto`` = PyTorch's
  dispatcher: flash / memory-efficient / cuDNN / math as the shape and dtype allow).
- ``fuse_qkv``: diffusers' fused QKV (self-attention) and KV (cross-attention) projections.
- ``compile``: ``torch.compile`` of the whole step with static shapes (one graph per batch bucket).
- ``cuda_graphs``: replay the step as a CUDA graph per ``(batch, height, width)`` bucket. Alone it
  captures the eager step by hand (``torch.cuda.CUDAGraph``); with ``compile`` it is
  ``mode="reduce-overhead"`` (inductor's CUDA graph trees). CUDA only; a no-op elsewhere.
- ``batch_buckets``: pad a batch up to the next bucket size (repeating its last image) so compiled
  graphs / captured CUDA graphs are reused instead of rebuilt for every batch size.

Every option that cannot apply on this device is recorded in :attr:`AcceleratedForward.applied` as
``"no-op: <why>"`` rather than raising, so the same service settings run on CPU and GPU.

What only the GPU bench needs lives beside it: the step's FLOP count in ``bench/flops.py``
(``count_flops``, ``count_flops_modules``, ``meta_modules``) and the accuracy tolerance and output
comparison in ``bench/accuracy.py`` (``TOLERANCE``, ``output_error``).
"""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import torch

log = logging.getLogger(__name__)

_ATTENTION = ("auto", "flash", "efficient", "cudnn", "math")


def _sdpa_backends(name: str):
    from torch.nn.attention import SDPBackend

    return {
        # flash where the head dim allows it (<= 256); the VAE's single 512-d head falls back to efficient
        "flash": [SDPBackend.FLASH_ATTENTION, SDPBackend.EFFICIENT_ATTENTION],
        "efficient": [SDPBackend.EFFICIENT_ATTENTION],
        "cudnn": [SDPBackend.CUDNN_ATTENTION, SDPBackend.FLASH_ATTENTION, SDPBackend.EFFICIENT_ATTENTION],
        "math": [SDPBackend.MATH],
    }[name]


def _is_channels_last(module) -> bool:
    """Whether the module's first 4-d weight is stored channels_last (and not trivially both)."""
    for prm in module.parameters():
        if prm.ndim == 4 and prm.shape[1] > 1 and (prm.shape[2] > 1 or prm.shape[3] > 1):
            return prm.is_contiguous(memory_format=torch.channels_last) and not prm.is_contiguous()
    return False


@dataclass
class _Bucket:
    """Per ``(batch, height, width)`` state: constant conditionings and, when used, a CUDA graph."""

    n: int
    cond: torch.Tensor  # [2n, L, C]
    t: torch.Tensor  # [2n] long
    labels: torch.Tensor | None  # [2n, 4] or None
    graph: Any = None  # torch.cuda.CUDAGraph
    static_in: torch.Tensor | None = None
    static_out: torch.Tensor | None = None
    graph_failed: bool = False
    calls: int = 0
    warmup_s: float | None = None  # first call (compile / capture included)


@dataclass
class AcceleratedForward:
    """A drop-in replacement for ``pipe._forward_tensor``: ``[N, 3, Hp, Wp]`` in [-1, 1] (CPU or
    device) -> ``[2N, Hp, Wp]`` float32 in [0, 1] on the CPU (N glass maps, then N disparity maps).

    Build it with :func:`accelerate_pipeline`. ``applied`` says, per option, ``"on"``, ``"off"`` or
    ``"no-op: <why>"``; ``first_call_s`` gives, per bucket ``"NxHxW"``, the seconds the first call
    took (that is where compilation and graph capture happen).
    """

    pipe: Any
    compile: bool = False
    compile_mode: str | None = None
    compile_backend: str = "inductor"
    cuda_graphs: bool = False
    cuda_graphs_max_batch: int = 16
    max_graphs: int = 16
    pinned: bool = True
    fuse_qkv: bool = False
    channels_last: bool | None = None
    attention: str = "auto"
    batch_buckets: Sequence[int] | None = None
    applied: dict = field(default_factory=dict)
    first_call_s: dict = field(default_factory=dict)

    def __post_init__(self):
        p = self.pipe
        self.device: torch.device = p.device
        self.dtype: torch.dtype = p.dtype
        self.is_cuda = self.device.type == "cuda"
        if self.attention not in _ATTENTION:
            raise ValueError(f"attention must be one of {_ATTENTION}, got {self.attention!r}")
        if self.batch_buckets is not None:
            buckets = sorted({int(b) for b in self.batch_buckets})
            if not buckets or buckets[0] < 1:
                raise ValueError("batch_buckets must be positive batch sizes")
            self.batch_buckets = tuple(buckets)
        self._buckets: dict[tuple[int, int, int], _Bucket] = {}
        self._pool = None
        self._n_graphs = 0

        # memory format of weights (the pipeline already uses channels_last on CUDA); restore() puts back
        self._orig_channels_last = {"unet": _is_channels_last(p.unet), "vae": _is_channels_last(p.vae)}
        if self.channels_last is None:
            self.channels_last = self.is_cuda
        fmt = torch.channels_last if self.channels_last else torch.contiguous_format
        p.unet.to(memory_format=fmt)
        p.vae.to(memory_format=fmt)
        self.applied["channels_last"] = "on" if self.channels_last else "off"

        self._fused = False
        if self.fuse_qkv:
            p.unet.fuse_qkv_projections()
            p.vae.fuse_qkv_projections()
            self._fused = True
        self.applied["fuse_qkv"] = "on" if self.fuse_qkv else "off"
        self.applied["attention"] = self.attention
        self.applied["attention_processors"] = sorted(
            {type(a).__name__ for m in (p.unet, p.vae) for a in m.attn_processors.values()})

        if self.pinned and not self.is_cuda:
            self.applied["pinned"] = "no-op: pinned host memory needs CUDA"
            self._pinned = False
        else:
            self._pinned = bool(self.pinned)
            self.applied["pinned"] = "on" if self.pinned else "off"

        self._manual_graphs = False
        self._reduce_overhead = False
        if self.cuda_graphs and not self.is_cuda:
            self.applied["cuda_graphs"] = "no-op: CUDA graphs need CUDA"
        elif self.cuda_graphs and self.compile:
            if self.compile_mode not in (None, "reduce-overhead", "max-autotune"):
                raise ValueError(f"cuda_graphs with compile needs compile_mode reduce-overhead or max-autotune, "
                                 f"got {self.compile_mode!r}")
            self.compile_mode = self.compile_mode or "reduce-overhead"
            self._reduce_overhead = True
            self.applied["cuda_graphs"] = f"on (torch.compile mode={self.compile_mode})"
        elif self.cuda_graphs:
            self._manual_graphs = True
            self.applied["cuda_graphs"] = f"on (captured per bucket, batch <= {self.cuda_graphs_max_batch})"
        else:
            self.applied["cuda_graphs"] = "off"

        self._step = self._core
        if self.compile:
            self._step = torch.compile(self._core, mode=self.compile_mode, backend=self.compile_backend,
                                       dynamic=False)
            self.applied["compile"] = f"on (backend={self.compile_backend}, mode={self.compile_mode or 'default'})"
        else:
            self.applied["compile"] = "off"
        self.applied["batch_buckets"] = list(self.batch_buckets) if self.batch_buckets else "off"

    # ------------------------------------------------------------------------------------------

    def restore(self) -> None:
        """Take the acceleration off the pipe again (the pipeline's own ``_forward_tensor``)."""
        p = self.pipe
        if p.__dict__.get("_forward_tensor") is self:
            del p.__dict__["_forward_tensor"]
        if self._fused:
            p.unet.unfuse_qkv_projections()
            p.vae.unfuse_qkv_projections()
            self._fused = False
        for name, was in self._orig_channels_last.items():
            getattr(p, name).to(memory_format=torch.channels_last if was else torch.contiguous_format)
        self._buckets.clear()
        self._pool = None

    def _attention_ctx(self):
        if self.attention == "auto":
            return contextlib.nullcontext()
        from torch.nn.attention import sdpa_kernel

        return sdpa_kernel(_sdpa_backends(self.attention), set_priority=True)

    def _bucket(self, n: int, h: int, w: int) -> _Bucket:
        key = (n, h, w)
        b = self._buckets.get(key)
        if b is None:
            p = self.pipe
            cond = torch.cat([p.seg_embedding.expand(n, -1, -1), p.depth_embedding.expand(n, -1, -1)]).contiguous()
            t = torch.full((2 * n,), p.config.timestep, device=self.device, dtype=torch.long)
            labels = None
            if p.uses_class_labels:
                labels = torch.cat([p.switch_labels[0:1].expand(n, -1), p.switch_labels[1:2].expand(n, -1)]).contiguous()
            b = self._buckets[key] = _Bucket(n, cond, t, labels)
        return b

    def _core(self, x: torch.Tensor, cond: torch.Tensor, t: torch.Tensor, labels: torch.Tensor | None) -> torch.Tensor:
        """The single step on a device tensor, as ``SilicaPipeline._forward_tensor`` computes it."""
        p = self.pipe
        z = p.vae.encode(x).latent_dist.mode() * p.scaling_factor  # [N, 4, h, w]
        z = torch.cat([z, z], dim=0)  # [2N, 4, h, w]: glass, then depth
        if p.unet_in_channels == 2 * p.latent_channels:
            z = torch.cat([z, torch.zeros_like(z)], dim=1)  # [2N, 8, h, w]
        pred = p.unet(z, t, encoder_hidden_states=cond, class_labels=labels, return_dict=False)[0]
        img = p.vae.decode(pred / p.scaling_factor, return_dict=False)[0]  # [2N, 3, Hp, Wp], one decode
        return p.reduce_decoded(img)  # [P*N, Hp, Wp]: the profile's planes

    def _upload(self, x: torch.Tensor, into: torch.Tensor | None = None) -> torch.Tensor:
        """Host batch -> device tensor in the compute dtype and memory format."""
        if self._pinned and x.device.type == "cpu":
            host = torch.empty(x.shape, dtype=self.dtype, pin_memory=True)
            host.copy_(x)  # fp32 -> compute dtype on the CPU: half the bytes over PCIe for bf16/fp16
            if into is not None:
                into.copy_(host, non_blocking=True)
                return into
            xd = host.to(self.device, non_blocking=True)
        else:
            xd = x.to(self.device, dtype=self.dtype, non_blocking=True)
            if into is not None:
                into.copy_(xd)
                return into
        if self.channels_last:
            xd = xd.contiguous(memory_format=torch.channels_last)
        return xd

    def _download(self, maps: torch.Tensor) -> torch.Tensor:
        if maps.device.type == "cpu":
            return maps.clone() if self._manual_graphs else maps
        if self._pinned:
            out = torch.empty(maps.shape, dtype=maps.dtype, pin_memory=True)
            out.copy_(maps, non_blocking=True)
            torch.cuda.current_stream(self.device).synchronize()
            return out
        return maps.cpu()

    def _capture(self, b: _Bucket, shape: tuple[int, ...]) -> None:
        """Capture the eager step for one bucket (after warm-up runs on a side stream)."""
        fmt = torch.channels_last if self.channels_last else torch.contiguous_format
        b.static_in = torch.zeros(shape, device=self.device, dtype=self.dtype).contiguous(memory_format=fmt)
        side = torch.cuda.Stream(self.device)
        side.wait_stream(torch.cuda.current_stream(self.device))
        with torch.cuda.stream(side):
            for _ in range(2):  # cuBLAS / cuDNN workspaces and algorithm choice happen outside capture
                self._core(b.static_in, b.cond, b.t, b.labels)
        torch.cuda.current_stream(self.device).wait_stream(side)
        if self._pool is None:
            self._pool = torch.cuda.graph_pool_handle()
        g = torch.cuda.CUDAGraph()
        # buckets share one memory pool: they are replayed one at a time on one stream, and each
        # replay's output is copied out before the next replay
        with torch.cuda.graph(g, pool=self._pool):
            b.static_out = self._core(b.static_in, b.cond, b.t, b.labels)
        b.graph = g
        self._n_graphs += 1

    def _padded_n(self, n: int) -> int:
        if not self.batch_buckets:
            return n
        for size in self.batch_buckets:
            if size >= n:
                return size
        return n  # larger than every bucket: run as is

    @torch.inference_mode()
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"expected [N, 3, H, W], got {tuple(x.shape)}")
        n = int(x.shape[0])
        m = self._padded_n(n)
        if m != n:
            x = torch.cat([x, x[-1:].expand(m - n, -1, -1, -1)], dim=0)
        h, w = int(x.shape[2]), int(x.shape[3])
        b = self._bucket(m, h, w)
        t0 = time.perf_counter()
        with self._attention_ctx():
            use_graph = (self._manual_graphs and not b.graph_failed and m <= self.cuda_graphs_max_batch
                         and (b.graph is not None or self._n_graphs < self.max_graphs))
            if use_graph:
                if b.graph is None:
                    try:
                        self._capture(b, tuple(x.shape))
                    except Exception as exc:
                        b.graph_failed, b.graph, b.static_in, b.static_out = True, None, None, None
                        from silica_core.model.pipeline import _is_oom

                        if _is_oom(exc):
                            raise
                        log.warning("CUDA graph capture failed for bucket %dx%dx%d (%s); running eager",
                                    m, h, w, exc)
                        use_graph = False
            if use_graph:
                self._upload(x, into=b.static_in)
                b.graph.replay()
                maps = b.static_out
            else:
                xd = self._upload(x)
                if self._reduce_overhead:
                    torch.compiler.cudagraph_mark_step_begin()
                maps = self._step(xd, b.cond, b.t, b.labels)
            out = self._download(maps)
        if b.calls == 0:
            b.warmup_s = time.perf_counter() - t0
            self.first_call_s[f"{m}x{h}x{w}"] = round(b.warmup_s, 4)
        b.calls += 1
        if m != n:  # the padded bucket's rows dropped from each plane
            out = out.view(-1, m, *out.shape[1:])[:, :n].reshape(-1, *out.shape[1:])
        return out

    def warmup(self, batch: int, height: int, width: int) -> float:
        """Run (and so compile / capture) one bucket on a dummy batch; returns the seconds it took."""
        t0 = time.perf_counter()
        self(torch.zeros(batch, 3, height, width))
        return time.perf_counter() - t0

    def report(self) -> dict:
        return {"applied": dict(self.applied), "first_call_s": dict(self.first_call_s),
                "cuda_graphs_captured": self._n_graphs}


def accelerate_pipeline(pipe, *, compile: bool = False, cuda_graphs: bool = False, pinned: bool = True,
                        fuse_qkv: bool = False, channels_last: bool | None = None, attention: str = "auto",
                        compile_mode: str | None = None, compile_backend: str = "inductor",
                        batch_buckets: Sequence[int] | None = None, cuda_graphs_max_batch: int = 16,
                        max_graphs: int = 16) -> AcceleratedForward:
    """Install an :class:`AcceleratedForward` as ``pipe._forward_tensor`` (this instance only).

    Returns it; ``.restore()`` takes it off again. Options that need CUDA are no-ops elsewhere and
    say so in ``.applied``. ``compile_mode`` defaults to torch's default mode (``"reduce-overhead"``
    when ``cuda_graphs`` is set too); ``"max-autotune-no-cudagraphs"`` trades minutes of start-up
    for autotuned GEMM / convolution kernels.
    """
    if pipe.profile.family != "silica":
        from silica_protocol.errors import ModelLoadError

        raise ModelLoadError(f"the accelerated forward computes the silica family's step only; a "
                             f"{pipe.profile.family} checkpoint runs on the pipeline's own forward")
    prev = pipe.__dict__.get("_forward_tensor")
    if isinstance(prev, AcceleratedForward):
        prev.restore()
    acc = AcceleratedForward(pipe, compile=compile, compile_mode=compile_mode, compile_backend=compile_backend,
                             cuda_graphs=cuda_graphs, cuda_graphs_max_batch=cuda_graphs_max_batch,
                             max_graphs=max_graphs, pinned=pinned, fuse_qkv=fuse_qkv,
                             channels_last=channels_last, attention=attention, batch_buckets=batch_buckets)
    pipe._forward_tensor = acc
    return acc

