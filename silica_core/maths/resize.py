"""Resizing the model's maps to the image size in numpy, as the pipeline does it with torch.

The service can answer with the maps at the model's resolution (``resolution=model``) and let the robot
bring them to its depth's resolution (edge fusion, no torch there). These functions give what
``torch.nn.functional.interpolate`` gives for the modes the checkpoint families use when **enlarging**
(the service itself shrinks the maps when the image is smaller than the model's resolution, so a client
never has to): ``bilinear`` (``align_corners=False``; antialiasing does nothing when enlarging) and
``nearest-exact``. ``tests/core/test_resize.py`` holds them to torch's output within 1e-5 (torch computes its
bilinear weights in its own order; nearest-exact is exact).
"""

from __future__ import annotations

import numpy as np

from silica_core.errors import InputError

#: the resize modes a map description may name
RESIZE_MODES = ("bilinear", "nearest-exact")


def _bilinear_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source indices (low, high) and the weight of the high one, per output index (torch's rule)."""
    scale = np.float32(n_in) / np.float32(n_out)  # in float32, as torch computes it for float maps
    src = scale * (np.arange(n_out, dtype=np.float32) + np.float32(0.5)) - np.float32(0.5)
    src = np.maximum(src, np.float32(0.0))
    lo = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    hi = np.minimum(lo + 1, n_in - 1)
    return lo, hi, (src - lo.astype(np.float32)).astype(np.float32)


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
    if mode == "nearest-exact":
        out = a[:, _nearest_exact_index(h, H)][:, :, _nearest_exact_index(w, W)]
    else:
        r0, r1, rw = _bilinear_taps(h, H)
        c0, c1, cw = _bilinear_taps(w, W)
        rows = a[:, r0] * (1 - rw)[None, :, None] + a[:, r1] * rw[None, :, None]  # [C, H, w]
        out = rows[:, :, c0] * (1 - cw)[None, None, :] + rows[:, :, c1] * cw[None, None, :]
    out = np.ascontiguousarray(out, dtype=np.float32)
    return out[0] if squeeze else out
