"""Pictures for people: disparity colour maps, mask overlays and picture grids (uint8 RGB arrays)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np


@lru_cache(maxsize=8)
def _lut(name: str) -> np.ndarray:
    import matplotlib

    cmap = matplotlib.colormaps[name]
    return (cmap(np.linspace(0.0, 1.0, 256))[:, :3] * 255.0 + 0.5).astype(np.uint8)  # [256, 3]


def colorize(values: np.ndarray, *, cmap: str = "Spectral", vmin: float | None = None,
             vmax: float | None = None, invalid_rgb=(0, 0, 0)) -> np.ndarray:
    """``[H, W]`` float -> ``[H, W, 3]`` uint8; NaN pixels get ``invalid_rgb``.

    Without ``vmin``/``vmax`` the 2nd and 98th percentiles of the finite values are used.
    """
    v = np.asarray(values, dtype=np.float32)
    ok = np.isfinite(v)
    if vmin is None or vmax is None:
        finite = v[ok]
        lo, hi = (np.percentile(finite, [2, 98]) if finite.size else (0.0, 1.0))
        vmin = float(lo) if vmin is None else vmin
        vmax = float(hi) if vmax is None else vmax
    span = max(float(vmax) - float(vmin), 1e-12)
    idx = np.clip((np.nan_to_num(v, nan=vmin) - vmin) / span * 255.0, 0, 255).astype(np.uint8)
    out = _lut(cmap)[idx]
    out[~ok] = invalid_rgb
    return out


def colorize_disparity(disparity: np.ndarray) -> np.ndarray:
    """Near = warm (red), far = cool (blue). Disparity in [0, 1] (larger = nearer)."""
    return colorize(disparity, cmap="Spectral_r", vmin=0.0, vmax=1.0)


def colorize_depth(depth_m: np.ndarray) -> np.ndarray:
    """Metric depth with near = warm (red), far = cool (blue), percentile-scaled, invalid = black."""
    return colorize(depth_m, cmap="Spectral")


def overlay_mask(image: np.ndarray, mask: np.ndarray, *, color=(0, 200, 255), alpha: float = 0.5) -> np.ndarray:
    """Blend ``color`` over ``image`` where ``mask`` is True, with a 1-pixel outline."""
    img = np.asarray(image, dtype=np.float32).copy()
    m = np.asarray(mask, dtype=bool)
    col = np.asarray(color, dtype=np.float32)
    img[m] = img[m] * (1 - alpha) + col * alpha
    edge = m ^ _erode(m)
    img[edge] = col
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def _erode(m: np.ndarray) -> np.ndarray:
    out = m.copy()
    out[1:, :] &= m[:-1, :]
    out[:-1, :] &= m[1:, :]
    out[:, 1:] &= m[:, :-1]
    out[:, :-1] &= m[:, 1:]
    return out


def grid(rows: list[list[np.ndarray]], *, pad: int = 4, height: int = 160) -> np.ndarray:
    """Tile ``[H, W, 3]`` (or ``[H, W]`` bool/float) pictures into one picture, rows of equal height."""
    from PIL import Image

    def as_rgb(a: np.ndarray) -> np.ndarray:
        a = np.asarray(a)
        if a.dtype == bool:
            a = a.astype(np.uint8) * 255
        if a.ndim == 2:
            if a.dtype != np.uint8:
                a = colorize(a)
            else:
                a = np.repeat(a[..., None], 3, axis=2)
        return a

    rendered = []
    for row in rows:
        cells = []
        for a in row:
            a = as_rgb(a)
            w = max(1, round(a.shape[1] * height / a.shape[0]))
            cells.append(np.asarray(Image.fromarray(a).resize((w, height), Image.BILINEAR)))
        rendered.append(cells)
    width = max(sum(c.shape[1] for c in r) + pad * (len(r) + 1) for r in rendered)
    canvas = np.full((len(rendered) * (height + pad) + pad, width, 3), 255, np.uint8)
    for i, r in enumerate(rendered):
        x = pad
        y = pad + i * (height + pad)
        for c in r:
            canvas[y:y + height, x:x + c.shape[1]] = c
            x += c.shape[1] + pad
    return canvas
