"""Caller inputs -> what goes on the wire: image bytes, depth bytes + ``depth_scale``, intrinsics text.

Images: a path, bytes (JPEG / PNG / WebP, sent untouched), a PIL image or a numpy array (``[H, W]``
grey or ``[H, W, 3|4]`` uint8, or float in [0, 1]); arrays and PIL images are encoded as PNG
(lossless) or JPEG (smaller; ``image_encoding="jpeg"``).

Depth: a path to a 16-bit PNG or ``.npy``, bytes of either, or a numpy array whose units the caller
states (``depth_units="m"`` or ``"mm"``, or ``depth_scale`` units per metre). Arrays travel as a
16-bit PNG of millimetres (what RGB-D sensors produce; 0 = invalid) or, with ``depth_encoding="npy"``,
as float32 metres ``.npy`` (NaN = invalid) to keep sub-millimetre values.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Optional, Sequence, Union

import numpy as np
from PIL import Image

from silica_protocol.wire import codecs
from silica_protocol.wire.sizes import downsized_hw

ImageInput = Union[str, os.PathLike, bytes, bytearray, memoryview, np.ndarray, Image.Image]
DepthInput = Union[str, os.PathLike, bytes, bytearray, memoryview, np.ndarray]
IntrinsicsInput = Union[str, Sequence[float], dict, Any]

_IMAGE_MAGICS = {b"\xff\xd8\xff": ("image/jpeg", "jpg"), codecs.PNG_MAGIC: ("image/png", "png")}
UNITS_PER_METRE = {"m": 1.0, "mm": 1000.0}


def _image_kind(data: bytes) -> tuple[str, str]:
    for magic, kind in _IMAGE_MAGICS.items():
        if data.startswith(magic):
            return kind
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "image/webp", "webp"
    return "application/octet-stream", "bin"


def _array_to_rgb(arr: np.ndarray) -> np.ndarray:
    a = np.asarray(arr)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"image array must be [H, W], [H, W, 1], [H, W, 3] or [H, W, 4]; got shape {a.shape}")
    a = a[..., :3]
    if a.dtype.kind == "f":
        a = np.clip(np.nan_to_num(a) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    elif a.dtype != np.uint8:
        if a.max(initial=0) > 255 or a.min(initial=0) < 0:
            raise ValueError(f"integer image arrays must be uint8 in [0, 255]; got {a.dtype} values outside")
        a = a.astype(np.uint8)
    return np.ascontiguousarray(a)


def downsize(arr: np.ndarray, long_edge: int) -> np.ndarray:
    """``[H, W, 3]`` uint8 with its long edge brought down to ``long_edge`` (aspect kept; never enlarged)."""
    h, w = downsized_hw(arr.shape[:2], long_edge)
    if (h, w) == arr.shape[:2]:
        return arr
    return np.asarray(Image.fromarray(arr).resize((w, h), Image.BILINEAR))


def load_pixels(image: ImageInput) -> Union[np.ndarray, Image.Image]:
    """A path's or bytes' image decoded; an array or a PIL image as it is."""
    if isinstance(image, (str, os.PathLike, bytes, bytearray, memoryview)):
        return codecs.decode_image(Path(image).read_bytes() if isinstance(image, (str, os.PathLike)) else bytes(image))
    return image


def encode_image(image: ImageInput, *, image_encoding: str = "png", jpeg_quality: int = 90,
                 max_long_edge: Optional[int] = None) -> tuple[bytes, str, str]:
    """-> ``(bytes, media type, file extension)``. Bytes and files are passed through untouched, unless
    ``max_long_edge`` asks for an image downsized to that long edge (then they are decoded first)."""
    if max_long_edge:
        image = load_pixels(image)
    if isinstance(image, (str, os.PathLike)):
        data = Path(image).read_bytes()
        return (data, *_image_kind(data))
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        if not data:
            raise ValueError("image bytes are empty")
        return (data, *_image_kind(data))
    if isinstance(image, Image.Image):
        arr = codecs.pil_to_rgb_array(image)
    elif isinstance(image, np.ndarray):
        arr = _array_to_rgb(image)
    else:
        raise TypeError(f"image must be a path, bytes, a PIL image or a numpy array, not {type(image).__name__}")
    if max_long_edge:
        arr = downsize(arr, int(max_long_edge))
    if image_encoding == "png":
        return codecs.encode_png_rgb(arr), "image/png", "png"
    if image_encoding in ("jpeg", "jpg"):
        return codecs.encode_jpeg(arr, quality=jpeg_quality), "image/jpeg", "jpg"
    raise ValueError(f"image_encoding must be 'png' or 'jpeg', not {image_encoding!r}")


def resolve_depth_scale(depth_units: Optional[str], depth_scale: Optional[float]) -> Optional[float]:
    if depth_units is not None and depth_scale is not None:
        raise ValueError("give depth_units or depth_scale, not both")
    if depth_units is not None:
        if depth_units not in UNITS_PER_METRE:
            raise ValueError(f"depth_units must be 'm' or 'mm', not {depth_units!r}")
        return UNITS_PER_METRE[depth_units]
    if depth_scale is not None:
        s = float(depth_scale)
        if not (s > 0 and np.isfinite(s)):
            raise ValueError(f"depth_scale must be a positive number of units per metre, got {depth_scale}")
        return s
    return None


#: how depth arrays can travel: integer units (``png16``, ``u16.zst``, ``jxl16``: lossless, in the frame's
#: depth_scale) or float metres (``npy``)
DEPTH_ENCODINGS = ("png16", "u16.zst", "jxl16", "npy")


def encode_depth(depth: DepthInput, *, depth_units: Optional[str] = None, depth_scale: Optional[float] = None,
                 depth_encoding: str = "png16") -> tuple[bytes, float, str]:
    """-> ``(bytes, depth_scale to send, file extension)``.

    Files and bytes are sent as they are: a 16-bit PNG's or JPEG XL's units are ``depth_scale`` per
    metre (default 1000 = millimetres, e.g. 5000 for TUM); an ``.npy`` of floats is metres, of integers
    units. Arrays need their units stated: ``depth_units="m"|"mm"`` or ``depth_scale``. ``depth_encoding``
    (arrays): ``png16`` (default), ``u16.zst`` (zstd uint16: the cheapest to encode), ``jxl16`` (lossless
    JPEG XL: the fewest bytes; needs ``imagecodecs``, ``pip install 'silica[codecs]'``) or ``npy`` (float32
    metres).
    """
    if depth_encoding not in DEPTH_ENCODINGS:
        raise ValueError(f"depth_encoding must be one of {', '.join(DEPTH_ENCODINGS)}, not {depth_encoding!r}")
    scale = resolve_depth_scale(depth_units, depth_scale)
    if isinstance(depth, (str, os.PathLike)):
        depth = Path(depth).read_bytes()
    if isinstance(depth, (bytes, bytearray, memoryview)):
        data = bytes(depth)
        if data.startswith(codecs.PNG_MAGIC):
            return data, (1000.0 if scale is None else scale), "png"
        if data.startswith(codecs.JXL_MAGICS):
            return data, (1000.0 if scale is None else scale), "jxl"
        if data.startswith(codecs.NPY_MAGIC) or data.startswith(codecs.ZSTD_MAGIC):
            return data, (1000.0 if scale is None else scale), "npy"  # floats: metres; integers: these units
        raise ValueError("depth bytes must be a 16-bit PNG, a JPEG XL or .npy")
    if not isinstance(depth, np.ndarray):
        raise TypeError(f"depth must be a path, bytes or a numpy array, not {type(depth).__name__}")
    if scale is None:
        raise ValueError("depth arrays need their units: pass depth_units='m' or 'mm' (or depth_scale)")
    d = np.asarray(depth)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise ValueError(f"depth must be [H, W], got shape {d.shape}")
    if depth_encoding == "npy":
        metres = d.astype(np.float32) / np.float32(scale)
        metres[~np.isfinite(metres) | (metres <= 0)] = np.nan
        return codecs.encode_npy(metres, dtype="float32", compress=False), 1000.0, "npy"
    if d.dtype == np.uint16:  # already sensor units: sent untouched, in their own scale
        units, sent_scale = d, scale
    else:
        units, sent_scale = codecs.depth_to_units(d.astype(np.float64) / scale, 1000.0), 1000.0
    if depth_encoding == "png16":
        return codecs.encode_units_png16(units), sent_scale, "png"
    if depth_encoding == "u16.zst":
        return codecs.encode_npy(units, level=1), sent_scale, "npy"
    return codecs.encode_units_jxl(units), sent_scale, "jxl"


def format_intrinsics(intrinsics: IntrinsicsInput) -> str:
    """``(fx, fy, cx, cy)``, ``{"fx":…}``, an ``Intrinsics`` or ``"fx,fy,cx,cy"`` -> ``"fx,fy,cx,cy"``."""
    if isinstance(intrinsics, str):
        vals = [float(v) for v in intrinsics.split(",")]
    elif isinstance(intrinsics, dict):
        vals = [float(intrinsics[k]) for k in ("fx", "fy", "cx", "cy")]
    elif all(hasattr(intrinsics, k) for k in ("fx", "fy", "cx", "cy")):
        vals = [float(getattr(intrinsics, k)) for k in ("fx", "fy", "cx", "cy")]
    else:
        vals = [float(v) for v in np.asarray(intrinsics, dtype=np.float64).ravel()]
    if len(vals) != 4 or not all(np.isfinite(vals)):
        raise ValueError(f"intrinsics must be four finite numbers fx, fy, cx, cy; got {intrinsics!r}")
    return ",".join(repr(v) for v in vals)


def intrinsics_list(intrinsics: Optional[IntrinsicsInput]) -> Optional[list[float]]:
    if intrinsics is None:
        return None
    return [float(v) for v in format_intrinsics(intrinsics).split(",")]


def join_list(items: Union[None, str, Sequence[str]]) -> Optional[str]:
    if items is None:
        return None
    if isinstance(items, str):
        return items
    return ",".join(items)


def join_formats(formats: Union[None, str, dict]) -> Optional[str]:
    if formats is None:
        return None
    if isinstance(formats, str):
        return formats
    return ",".join(f"{k}:{v}" for k, v in formats.items())


def check_options(options: dict, accepted: tuple[str, ...], where: str) -> None:
    """A keyword that is no request option is a TypeError that names the accepted ones (a typo never passes)."""
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise TypeError(f"{where} got unexpected keyword arguments {unknown}; the request options are: "
                        f"{', '.join(accepted)}")
