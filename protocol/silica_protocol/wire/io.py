"""Reading inputs from files: RGB images, depth maps (16-bit PNG or .npy) and intrinsics."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from silica_protocol.errors import InputError
from silica_protocol.wire.codecs import decode_depth_npy, decode_depth_png16, decode_image, decode_mask_png


def read_image(path: str | Path) -> np.ndarray:
    """Any image file PIL reads (JPEG, PNG, WebP, PPM, ...) -> ``[H, W, 3]`` uint8 RGB."""
    return decode_image(Path(path).read_bytes(), formats=None)


def read_depth(path: str | Path, scale: float = 1000.0) -> np.ndarray:
    """Depth file -> float32 metres, NaN invalid: ``.npy`` (metres) or a 16-bit PNG (``scale`` units/m)."""
    p = Path(path)
    data = p.read_bytes()
    if p.suffix.lower() in (".npy", ".zst"):
        return decode_depth_npy(data)
    if p.suffix.lower() == ".png":
        return decode_depth_png16(data, scale)
    raise InputError(f"{p}: depth must be a 16-bit .png or a float .npy")


def read_mask(path: str | Path) -> np.ndarray:
    """A mask image -> bool ``[H, W]`` (any non-zero pixel is glass)."""
    return decode_mask_png(Path(path).read_bytes())
