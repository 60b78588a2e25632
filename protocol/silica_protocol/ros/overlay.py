"""The glass overlay image (the paper authors' node publishes it for a person watching in RViz): the colour
image with the glass tinted red at alpha 0.4 and a green border, the ring that a 9x9 dilation of the mask
adds around it."""

from __future__ import annotations

import numpy as np

ALPHA = 0.4
TINT = np.array([255, 0, 0], np.float64)
BORDER = np.array([0, 255, 0], np.uint8)
BORDER_KERNEL = 9


def dilate(mask: np.ndarray, size: int = BORDER_KERNEL) -> np.ndarray:
    """Binary dilation by a ``size`` x ``size`` square (odd), pixels beyond the image counting as not set."""
    m = np.asarray(mask, dtype=bool)
    r = size // 2
    out = m.copy()
    for axis in (0, 1):  # a square is a row of ``size`` then a column of ``size``
        padded = np.pad(out, [(r, r) if a == axis else (0, 0) for a in (0, 1)])
        out = np.lib.stride_tricks.sliding_window_view(padded, size, axis=axis).any(axis=-1)
    return out


def overlay(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``[H, W, 3]`` uint8: glass pixels ``(1 - 0.4) * rgb + 0.4 * red`` (truncated), the border green."""
    glass = np.asarray(mask, dtype=bool)
    out = np.array(rgb, dtype=np.uint8, copy=True)
    out[glass] = ((1 - ALPHA) * out[glass] + ALPHA * TINT).astype(np.uint8)
    out[dilate(glass) & ~glass] = BORDER
    return out
