"""A fast reader for the PNGs depth comes in: single-channel 8/16-bit greyscale, not interlaced.

libpng inflates with zlib and then unfilters; for a 640x480 16-bit depth frame that is about 1.3 ms of
inflating and 1.3 ms of unfiltering. Here the chunks are walked and CRC-checked in Python, the IDAT
stream is inflated by libdeflate (``imagecodecs.deflate_decode``, which checks the zlib stream's adler32;
about 5x zlib's speed), and the rows are unfiltered by a numba kernel that writes the native-endian
units directly: about 1.6 ms in all against libpng's 2.5 here (alternating runs; docs/benchmarks.md).

:func:`read_grey` returns ``None`` for anything it does not take (colour, palette, 1/2/4-bit, interlaced,
a transparent value, an odd header or chunk order; no numba or imagecodecs installed), and for the damage
libpng reads past (extra bytes after the rows, a bad CRC in an ancillary chunk): the caller then decodes
with libpng or Pillow, as before. What it takes it reads exactly as libpng does, and what it refuses
(a :class:`~silica_protocol.errors.CodecError`, with what is wrong) libpng refuses too
(``tests/protocol/wire/test_png_grey.py``).
"""

from __future__ import annotations

import struct
import zlib
from typing import Optional

import numpy as np

from silica_protocol import jit
from silica_protocol.errors import CodecError, TooLargeError

try:
    import imagecodecs
except ImportError:  # pragma: no cover - depends on the install
    imagecodecs = None

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

_DEFLATE = imagecodecs is not None and hasattr(imagecodecs, "deflate_decode")


class _ForLibpng(Exception):
    """A stream the fast path leaves to libpng (:func:`read_grey` returns None)."""


def available() -> bool:
    """What the fast path needs (libdeflate through imagecodecs, and numba); without it :func:`read_grey`
    returns None."""
    return _DEFLATE and jit.AVAILABLE


def _unfilter_rows(buf, h, stride, bpp, rows, out16):  # pragma: no cover - compiled by numba (tested through it)
    """PNG's five row filters undone, row by row, into ``rows`` (``h x stride`` bytes); with ``out16``
    (``h x stride/2`` uint16) each row's big-endian pairs are also written there as numbers. Returns -1, or
    the first row whose filter byte is not 0-4."""
    step = stride + 1
    for y in range(h):
        f = buf[y * step]
        src = buf[y * step + 1:(y + 1) * step]
        cur = rows[y]
        if y == 0:  # the row above is all zeros: Up is None, Average halves the left, Paeth takes the left
            if f == 2:
                f = 0
            elif f == 4:
                f = 1
        if f == 0:
            cur[:] = src
        elif f == 1:
            for x in range(bpp):
                cur[x] = src[x]
            for x in range(bpp, stride):
                cur[x] = (src[x] + cur[x - bpp]) & 255
        elif f == 2:
            prev = rows[y - 1]
            for x in range(stride):
                cur[x] = (src[x] + prev[x]) & 255
        elif f == 3:
            if y == 0:
                for x in range(bpp):
                    cur[x] = src[x]
                for x in range(bpp, stride):
                    cur[x] = (src[x] + (cur[x - bpp] >> 1)) & 255
            else:
                prev = rows[y - 1]
                for x in range(bpp):
                    cur[x] = (src[x] + (prev[x] >> 1)) & 255
                for x in range(bpp, stride):
                    cur[x] = (src[x] + ((np.int16(cur[x - bpp]) + np.int16(prev[x])) >> 1)) & 255
        elif f == 4:
            prev = rows[y - 1]
            for x in range(bpp):  # left and upper-left are 0: the predictor is the byte above
                cur[x] = (src[x] + prev[x]) & 255
            for x in range(bpp, stride):
                a = np.int16(cur[x - bpp])
                b = np.int16(prev[x])
                c = np.int16(prev[x - bpp])
                pa = abs(b - c)
                pb = abs(a - c)
                pc = abs(a + b - c - c)
                p = a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
                cur[x] = (np.int16(src[x]) + p) & 255
        else:
            return y
        if out16.shape[0]:
            o = out16[y]
            for x in range(stride // 2):
                o[x] = (np.uint16(cur[2 * x]) << 8) | np.uint16(cur[2 * x + 1])
    return -1


_unfilter = jit.compiled(_unfilter_rows)


def _chunks(data: bytes):
    """``(type, body)`` of each chunk after the signature, CRCs checked; stops after IEND, or where the data
    ends between two chunks (libpng reads a PNG without its IEND too)."""
    view = memoryview(data)
    i, n = len(PNG_MAGIC), len(data)
    while i < n:
        if i + 8 > n:
            raise CodecError("PNG is truncated inside a chunk header")
        length, kind = struct.unpack_from(">I4s", data, i)
        end = i + 8 + length
        if length > 0x7FFFFFFF or end + 4 > n:
            raise CodecError(f"PNG chunk {kind!r} runs past the end of the data")
        body = view[i + 8:end]
        (crc,) = struct.unpack_from(">I", data, end)
        if zlib.crc32(body, zlib.crc32(kind)) != crc:
            if kind[0] & 0x20:  # an ancillary chunk: libpng warns and drops it
                raise _ForLibpng
            raise CodecError(f"PNG chunk {kind!r} fails its CRC")
        yield kind, body
        if kind == b"IEND":
            return
        i = end + 4


def read_grey(data: bytes, *, max_pixels: int) -> Optional[np.ndarray]:
    """A non-interlaced 8/16-bit greyscale PNG -> ``[H, W]`` uint8 / uint16 (native byte order), or None
    when the fast path does not take it (see the module's docstring). The pixel limit is checked from the
    header, before inflating."""
    if not available() or not data.startswith(PNG_MAGIC) or len(data) < 33 or data[8:16] != b"\0\0\0\x0dIHDR":
        return None
    width, height, bits, colour, compression, filtering, interlace = struct.unpack_from(">IIBBBBB", data, 16)
    if colour != 0 or bits not in (8, 16) or interlace != 0:
        return None  # libpng reads (or refuses) these
    if compression != 0 or filtering != 0:
        raise CodecError(f"PNG has an unknown compression ({compression}) or filter method ({filtering})")
    if width == 0 or height == 0:
        raise CodecError("PNG has zero size")
    if width * height > max_pixels:
        raise TooLargeError(f"image is {width}x{height} = {width * height} pixels, above the limit of {max_pixels}")
    try:
        return _read(data, width, height, bits // 8)
    except _ForLibpng:
        return None


def _read(data: bytes, width: int, height: int, bpp: int) -> np.ndarray:
    idat, after_idat = [], False
    for n, (kind, body) in enumerate(_chunks(data)):
        if kind == b"IHDR" and n:
            raise _ForLibpng  # a second header
        if kind == b"IDAT":
            if after_idat:  # IDAT chunks must follow one another
                raise _ForLibpng
            idat.append(body)
            continue
        after_idat = bool(idat)
        if kind == b"tRNS" or (not kind[0] & 0x20 and kind not in (b"IHDR", b"IEND")):
            # a transparent value (libpng adds an alpha channel, which depth may not have), or a critical
            # chunk greyscale has no use for (PLTE, or one unknown): libpng's verdict stands
            raise _ForLibpng
    if not idat:
        raise CodecError("PNG has no image data (IDAT)")
    stride = width * bpp
    size = height * (stride + 1)
    try:
        raw = imagecodecs.deflate_decode(b"".join(idat), out=size)
    except Exception as exc:
        if "INSUFFICIENT_SPACE" in str(exc):  # more data than the rows: libpng warns and reads the rows
            raise _ForLibpng from exc
        raise CodecError(f"cannot inflate the PNG's image data: {exc}") from exc
    if len(raw) != size:
        raise CodecError(f"the PNG's image data holds {len(raw)} bytes, not the {size} its header says")
    rows = np.empty((height, stride), np.uint8)
    out16 = np.empty((height, width) if bpp == 2 else (0, 0), np.uint16)
    bad = _unfilter(np.frombuffer(raw, np.uint8), height, stride, bpp, rows, out16)
    if bad >= 0:
        raise CodecError(f"PNG row {bad} has an unknown filter type {raw[bad * (stride + 1)]}")
    return out16 if bpp == 2 else rows
