"""Resizing the model's maps to the image size in numpy, as the pipeline does it with torch.

The service can answer with the maps at the model's resolution (``resolution=model``) and let the robot
bring them to its depth's resolution (edge fusion, no torch there). These functions give what
``torch.nn.functional.interpolate`` gives for the modes the checkpoint families use when **enlarging**
(the service itself shrinks the maps when the image is smaller than the model's resolution, so a client
never has to): ``bilinear`` (``align_corners=False``; antialiasing does nothing when enlarging) and
``nearest-exact``.

With numba (the service) bilinear enlargement is one compiled pass that computes each pixel as torch's CPU
kernel does (each source row interpolated across, then the two rows mixed, each step one fused multiply-add),
so the pipeline's ``finish`` uses it instead of torch (a quarter of the CPU time): bitwise torch's output at
the service's shapes, and within 2 float32 ulps where torch's own kernel rounds otherwise (some outputs of a
few thousand pixels or fewer). numpy's path (a client without numba) is within 1e-5.
``tests/protocol/maths/test_resize.py`` holds both to torch.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from silica_protocol import jit
from silica_protocol.errors import InputError
from silica_protocol.jit import fma

#: the resize modes a map description may name
RESIZE_MODES = ("bilinear", "nearest-exact")


@lru_cache(maxsize=64)
def _bilinear_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Source indices (low, high) and their weights, per output index (torch's rule, read-only arrays)."""
    scale = np.float32(n_in) / np.float32(n_out)  # in float32, as torch computes it for float maps
    # torch's ``scale * (i + 0.5) - 0.5`` is one fused multiply-add: exact in float64, then rounded once
    src = (np.float64(scale) * (np.arange(n_out) + 0.5) - 0.5).astype(np.float32)
    src = np.maximum(src, np.float32(0.0))
    lo = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    hi = np.minimum(lo + 1, n_in - 1)
    w1 = np.clip(src - lo.astype(np.float32), np.float32(0.0), np.float32(1.0))
    taps = (lo, hi, np.float32(1.0) - w1, w1)
    for t in taps:
        t.flags.writeable = False
    return taps


def _nearest_exact_index(n_in: int, n_out: int) -> np.ndarray:
    scale = np.float32(n_in) / np.float32(n_out)
    return np.minimum(np.floor((np.arange(n_out, dtype=np.float32) + np.float32(0.5)) * scale).astype(np.int64),
                      n_in - 1)


def enlarge(maps: np.ndarray, size: tuple[int, int], mode: str = "bilinear") -> np.ndarray:
    """``[C, h, w]`` (or ``[h, w]``) float maps -> ``[C, H, W]`` float32 with ``H >= h`` and ``W >= w``."""
    if mode not in RESIZE_MODES:
        raise InputError(f"resize mode must be one of {', '.join(RESIZE_MODES)}, got {mode!r}")
    a = np.asarray(maps, dtype=np.float32)
    squeeze = a.ndim == 2
    if squeeze:
        a = a[None]
    if a.ndim != 3:
        raise InputError(f"maps must be [C, h, w] or [h, w], got shape {a.shape}")
    H, W = int(size[0]), int(size[1])
    h, w = a.shape[1:]
    if H < h or W < w:
        raise InputError(f"enlarge() only enlarges: {h}x{w} -> {H}x{W}")
    if h == 0 or w == 0:
        raise InputError(f"maps of {h}x{w} pixels have nothing to enlarge")
    if mode == "nearest-exact":
        out = a[:, _nearest_exact_index(h, H)][:, :, _nearest_exact_index(w, W)]
    elif jit.AVAILABLE:
        out = np.empty((a.shape[0], H, W), np.float32)
        # contiguous: one compiled signature for every map (an unpadded view would be a second one)
        _enlarge_kernel(np.ascontiguousarray(a), *_bilinear_taps(h, H), *_bilinear_taps(w, W), out)
    else:
        r0, r1, rw0, rw1 = _bilinear_taps(h, H)
        c0, c1, cw0, cw1 = _bilinear_taps(w, W)
        rows = a[:, r0] * rw0[None, :, None] + a[:, r1] * rw1[None, :, None]  # [C, H, w]
        out = rows[:, :, c0] * cw0[None, None, :] + rows[:, :, c1] * cw1[None, None, :]
    out = np.ascontiguousarray(out, dtype=np.float32)
    return out[0] if squeeze else out


def _enlarge_pass(src, r0, r1, rw0, rw1, c0, c1, cw0, cw1, out):  # pragma: no cover - compiled by numba
    """Bilinear ``src [C, h, w]`` -> ``out [C, H, W]`` in torch's order: every source row interpolated across
    once (``fma(left, w0, right * w1)``), then each output row ``fma(upper, h0, lower * h1)``."""
    h = src.shape[1]
    W = out.shape[2]
    across = np.empty((h, W), np.float32)
    for c in range(src.shape[0]):
        for i in range(h):
            row = src[c, i]
            dst = across[i]
            for x in range(W):
                dst[x] = fma(row[c0[x]], cw0[x], row[c1[x]] * cw1[x])
        for y in range(out.shape[1]):
            upper = across[r0[y]]
            lower = across[r1[y]]
            h0 = rw0[y]
            h1 = rw1[y]
            dst = out[c, y]
            for x in range(W):
                dst[x] = fma(upper[x], h0, lower[x] * h1)


_enlarge_kernel = jit.compiled(_enlarge_pass)
