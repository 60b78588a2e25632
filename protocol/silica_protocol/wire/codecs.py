"""Arrays <-> bytes: the wire and file formats of SILICA.

Formats (see docs/pipeline.md, "Wire formats"):

- ``png16``: depth as a 16-bit greyscale PNG of integer units (millimetres by default), 0 = invalid.
- ``u16.zst``: the same integer units as a zstd-compressed uint16 ``.npy`` (about 10x faster than PNG to
  encode and to decode, and smaller on real sensor depth).
- ``jxl16``: the same integer units as a lossless 16-bit JPEG XL (``imagecodecs``; the smallest at a
  few ms; optional on clients: ``pip install 'silica[codecs]'``).
- ``png1``: a boolean mask as a 1-bit PNG (browsers display it).
- ``png8``: a probability map in [0, 1] as an 8-bit greyscale PNG (value = round(p * 255)).
- ``rle``: COCO run-length encoding of a mask, column-major, in pycocotools' layout
  (``{"size": [h, w], "counts": str}``; ``counts`` may also be a list of ints).
- ``npy``/``npy.zst``: little-endian ``.npy`` bytes, optionally zstd-compressed; never pickled.

Decoding never trusts its input: every malformed payload raises :class:`CodecError` (or a more
specific :class:`InputError` subclass) with a message that says what was wrong.
"""

from __future__ import annotations

import io
import math
import re
import struct
import zlib
from typing import Iterable, Optional

import numpy as np
from PIL import ExifTags, Image, ImageOps

from silica_protocol.errors import CodecError, InputError, TooLargeError, UnsupportedFormatError, depth_size_mismatch
from silica_protocol.maths import units as depth_units
from silica_protocol.wire import jxl_header, png_grey

try:  # zstandard is a hard dependency of the package; keep import errors readable
    import zstandard
except ImportError as exc:  # pragma: no cover - installation problem
    raise ImportError("silica_protocol.wire.codecs needs the 'zstandard' package") from exc

try:  # the service always has imagecodecs (libpng, libjxl); a client install may not: Pillow then does PNG
    import imagecodecs
except ImportError:  # pragma: no cover - depends on the install
    imagecodecs = None

try:  # libjpeg-turbo's TurboJPEG, which says when a JPEG's data is corrupt or cut short (Pillow's libjpeg fills the
    import simplejpeg  # rest grey and says nothing); the service always has it, a client install may not
except ImportError:  # pragma: no cover - depends on the install
    simplejpeg = None

ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
NPY_MAGIC = b"\x93NUMPY"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: a JPEG XL codestream, and the ISO BMFF container that may wrap one
JXL_MAGICS = (b"\xff\x0a", b"\x00\x00\x00\x0cJXL \r\n\x87\n")

DEFAULT_MAX_PIXELS = 40_000_000
IMAGE_FORMATS = ("JPEG", "PNG", "WEBP")
#: most scans a JPEG may have: each costs libjpeg a pass over the whole image's coefficients (about 30 ms at
#: 40 Mpx on this 2-core machine, however few bytes the scan has), and a few bytes of markers can repeat one
#: thousands of times. A progressive JPEG from libjpeg, mozjpeg or jpegli has 6 to 12; a baseline one 1 per
#: component at most (bench/results/hostile.json: 32 flat scans at 40 Mpx cost about 1 s)
MAX_JPEG_SCANS = 32

# ----------------------------------------------------------------------------------------------
# images


def _open_image(data: bytes, *, max_pixels: int, formats: Iterable[str] | None) -> Image.Image:
    if not data:
        raise CodecError("empty image payload", code="empty_payload")
    try:
        img = Image.open(io.BytesIO(data), formats=list(formats) if formats else None)
    except Image.UnidentifiedImageError as exc:
        allowed = ", ".join(formats) if formats else "any"
        raise UnsupportedFormatError(f"bytes are not an image of an accepted format ({allowed})") from exc
    except Image.DecompressionBombError as exc:
        raise TooLargeError(f"image rejected as a decompression bomb: {exc}") from exc
    except Exception as exc:  # PIL raises a wide range of errors on garbage
        raise CodecError(f"cannot read image: {exc}") from exc
    w, h = img.size
    if w <= 0 or h <= 0:
        raise CodecError("image has zero size")
    if w * h > max_pixels:
        raise TooLargeError(f"image is {w}x{h} = {w * h} pixels, above the limit of {max_pixels}")
    return img


def decode_image(
    data: bytes,
    *,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    formats: Iterable[str] | None = IMAGE_FORMATS,
) -> np.ndarray:
    """Decode JPEG/PNG/WebP bytes to an ``[H, W, 3]`` uint8 RGB array.

    EXIF orientation is applied; grayscale, palette, CMYK, 16-bit and alpha images are converted
    to 8-bit RGB (alpha is dropped). The pixel limit is checked from the header, before decoding.
    """
    img = _open_image(data, max_pixels=max_pixels, formats=formats)
    strict = _strict_jpeg(img, data)
    if strict is not None:
        return strict(1)
    try:
        ImageOps.exif_transpose(img, in_place=True)  # without in_place, a copy of every image
        return pil_to_rgb_array(img)
    except InputError:
        raise
    except Exception as exc:  # truncated files fail here, at decode time
        raise CodecError(f"cannot decode image: {exc}") from exc


def decode_image_at_least(
    data: bytes,
    min_size,
    *,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    formats: Iterable[str] | None = IMAGE_FORMATS,
    keep_pil: bool = False,
):
    """:func:`decode_image`, but a JPEG may be decoded at a reduced scale (libjpeg's 1/2, 1/4, 1/8: less
    work, done in the DCT) as long as it stays at least ``min_size(H, W) -> (h, w)``; returns the array
    and the image's full ``(H, W)``. Images with an EXIF orientation and other formats decode in full.

    ``keep_pil``: an RGB picture comes back as the decoded PIL image (its EXIF orientation applied), for a
    consumer that resizes it with PIL anyway; other modes still come back as arrays."""
    img = _open_image(data, max_pixels=max_pixels, formats=formats)
    full = (img.height, img.width)
    strict = _strict_jpeg(img, data)
    if strict is not None:  # libjpeg-turbo's scale 1/2, 1/4 or 1/8, as Pillow's draft picks it (the same pixels)
        scale = 1
        if _orientation(img) == 1:
            h, w = min_size(*full)
            scale = next((s for s in (8, 4, 2) if min(full[1] // max(w, 1), full[0] // max(h, 1)) >= s), 1)
        rgb = strict(scale)
        return (Image.fromarray(rgb) if keep_pil else rgb), (full if scale > 1 else rgb.shape[:2])
    drafted = False
    try:
        if img.format == "JPEG" and img.mode in ("RGB", "L") and \
                img.getexif().get(ExifTags.Base.Orientation, 1) == 1:
            h, w = min_size(*full)
            if (h, w) != full:
                img.draft(img.mode, (w, h))
                drafted = img.size != (full[1], full[0])
        ImageOps.exif_transpose(img, in_place=True)
        if keep_pil and img.mode == "RGB":
            img.load()  # truncated files fail here, at decode time
            rgb = img
        else:
            rgb = pil_to_rgb_array(img)
    except InputError:
        raise
    except Exception as exc:  # truncated files fail here, at decode time
        raise CodecError(f"cannot decode image: {exc}") from exc
    return rgb, (full if drafted else (img.height, img.width))


def _orientation(img: Image.Image) -> int:
    try:
        value = int(img.getexif().get(ExifTags.Base.Orientation, 1))
    except Exception:  # noqa: BLE001 (an unreadable EXIF block: as Pillow's exif_transpose, no orientation)
        return 1
    return value if 1 <= value <= 8 else 1


#: EXIF orientation -> what makes the stored picture upright (as Pillow's ``ImageOps.exif_transpose``)
_UPRIGHT = {2: lambda a: a[:, ::-1], 3: lambda a: a[::-1, ::-1], 4: lambda a: a[::-1],
            5: lambda a: a.transpose(1, 0, 2), 6: lambda a: np.rot90(a, -1), 7: lambda a: a.transpose(1, 0, 2)[::-1, ::-1],
            8: lambda a: np.rot90(a, 1)}

_MARKER = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")  # in entropy-coded data: a marker, not a stuffed 0 or an RST


def jpeg_scans(data: bytes, *, stop_after: int = MAX_JPEG_SCANS) -> int:
    """How many scans (SOS markers) a JPEG has, from its markers alone (nothing is decoded): the segments are
    skipped by their lengths (so an EXIF thumbnail's markers are not counted) and each scan's entropy-coded
    data to the next marker. Stops counting past ``stop_after``.

    >>> from PIL import Image; import io; b = io.BytesIO(); Image.new("RGB", (8, 8)).save(b, "JPEG", progressive=True)
    >>> jpeg_scans(b.getvalue())
    10
    """
    n, i, end = 0, 2, len(data)
    while i + 4 <= end and n <= stop_after:
        if data[i] != 0xFF:
            raise CodecError(f"corrupt JPEG data: no marker at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill bytes before a marker
            i += 1
            continue
        if marker == 0xD9:  # EOI
            break
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:  # RSTn, TEM: no length
            i += 2
            continue
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
        if marker == 0xDA:
            n += 1
            m = _MARKER.search(data, i)
            if m is None:
                break
            i = m.start()
    return n


_BENIGN_JPEG_WARNINGS = ("extraneous bytes before marker", "unknown JFIF revision", "Unknown Adobe color transform")


def _strict_jpeg(img: Image.Image, data: bytes):
    """For a JPEG: its scans counted (more than :data:`MAX_JPEG_SCANS`: :class:`TooLargeError`, before any
    decoding), then, for the colour spaces TurboJPEG converts (YCbCr, RGB, greyscale), a decoder
    ``decode(scale) -> [H, W, 3]`` that refuses corrupt or truncated entropy-coded data (``decode_error``) and
    applies the EXIF orientation. None for other formats and modes (CMYK, YCCK: Pillow decodes those), or
    without simplejpeg. Its pixels are Pillow's (the same libjpeg-turbo, the same IDCT and upsampling; at
    1/2, 1/4 and 1/8 scale too: ``tests/protocol/wire/test_codecs_hostile.py``)."""
    if img.format != "JPEG":
        return None
    scans = jpeg_scans(data)
    if scans > MAX_JPEG_SCANS:
        raise TooLargeError(f"the JPEG has more than {MAX_JPEG_SCANS} scans (a progressive JPEG has about 10): each "
                            "costs a pass over the whole image, and none was decoded")
    if simplejpeg is None or img.mode not in ("RGB", "L"):
        return None
    orientation = _orientation(img)

    def decode(scale: int) -> np.ndarray:
        kw = {} if scale == 1 else dict(min_factor=scale, min_height=-(-img.height // scale),
                                        min_width=-(-img.width // scale))
        try:
            try:
                rgb = simplejpeg.decode_jpeg(data, colorspace="RGB", **kw)
            except ValueError as exc:
                if not any(w in str(exc) for w in _BENIGN_JPEG_WARNINGS):
                    raise
                rgb = simplejpeg.decode_jpeg(data, colorspace="RGB", strict=False, **kw)  # harmless: decode as it is
        except ValueError as exc:
            raise CodecError(f"cannot decode image: corrupt or truncated JPEG data: {exc}") from exc
        if orientation != 1:
            rgb = np.ascontiguousarray(_UPRIGHT[orientation](rgb))
        return rgb

    return decode


def pil_to_rgb_array(img: Image.Image) -> np.ndarray:
    """Any PIL image -> ``[H, W, 3]`` uint8 RGB (16-bit and float modes are rescaled)."""
    if img.mode in ("I;16", "I;16B", "I;16L", "I"):
        arr = np.asarray(img, dtype=np.float64)
        top = 65535.0 if img.mode.startswith("I;16") or arr.max(initial=0) > 255 else 255.0
        arr8 = np.clip(arr / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return np.repeat(arr8[..., None], 3, axis=2)
    if img.mode == "F":
        arr = np.nan_to_num(np.asarray(img, dtype=np.float64))
        lo, hi = float(arr.min(initial=0)), float(arr.max(initial=1))
        arr8 = np.clip((arr - lo) / max(hi - lo, 1e-12) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return np.repeat(arr8[..., None], 3, axis=2)
    if img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info):
        img = img.convert("RGBA").convert("RGB")
    elif img.mode != "RGB":
        img = img.convert("RGB")
    return np.ascontiguousarray(np.asarray(img, dtype=np.uint8))


def encode_png_rgb(arr: np.ndarray) -> bytes:
    """``[H, W, 3]`` uint8 -> PNG bytes."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(arr, dtype=np.uint8), mode="RGB").save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def encode_jpeg(arr: np.ndarray, quality: int = 90) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(arr, dtype=np.uint8)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------
# depth as 16-bit integer units: PNG, zstd .npy, JPEG XL


def depth_to_units(depth_m: np.ndarray, scale: float = 1000.0) -> np.ndarray:
    """Float metres ``[H, W]`` (NaN/<=0 = invalid) -> uint16 ``round(depth * scale)``, 0 where invalid or
    where the value does not fit in 16 bits (:func:`silica_protocol.maths.units.depth_to_units` for a 2-D map).

    >>> depth_to_units(np.array([[1.2344, np.nan, 0.0, 70.0]], np.float32)).tolist()
    [[1234, 0, 0, 0]]
    """
    d = np.asarray(depth_m)
    if d.ndim != 2:
        raise InputError(f"depth must be 2-D [H, W], got shape {d.shape}")
    return depth_units.depth_to_units(d, scale)


_units_to_metres = depth_units.units_to_metres  # uint16 (or 8-bit) units -> float32 metres, NaN where 0


def encode_depth_png16(depth_m: np.ndarray, scale: float = 1000.0) -> bytes:
    """Float metres ``[H, W]`` (NaN/<=0 = invalid) -> 16-bit PNG of ``round(depth * scale)``.

    Invalid pixels and values that do not fit in 16 bits are written as 0 (invalid).
    """
    return encode_units_png16(depth_to_units(depth_m, scale))


def encode_units_png16(units: np.ndarray) -> bytes:
    """uint16 ``[H, W]`` -> 16-bit greyscale PNG (libpng at level 1, Pillow without imagecodecs)."""
    units = np.ascontiguousarray(units, dtype=np.uint16)
    if imagecodecs is not None:
        return imagecodecs.png_encode(units, level=1)
    buf = io.BytesIO()
    Image.fromarray(units).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _png_units(data: bytes, max_pixels: int) -> np.ndarray:
    """A single-channel 8/16-bit PNG -> its integer units (the pixel limit checked from the header)."""
    try:  # empty or not a PNG: None, and _open_image says what is wrong
        units = png_grey.read_grey(data, max_pixels=max_pixels)  # libdeflate + a compiled unfilter, when it can
    except CodecError as exc:  # (TooLargeError is not one: it passes as it is)
        raise CodecError(f"cannot decode depth PNG: {exc}") from exc
    if units is not None:
        return units
    img = _open_image(data, max_pixels=max_pixels, formats=("PNG",))
    if img.mode not in ("I;16", "I;16B", "I;16L", "I", "L"):
        raise CodecError(f"depth PNG must be single-channel 16-bit (or 8-bit), got mode {img.mode}",
                         code="bad_depth")
    try:
        if imagecodecs is not None and img.mode != "I":  # libpng straight to uint16: no PIL image in between
            units = imagecodecs.png_decode(data)
        else:
            units = np.asarray(img)
    except Exception as exc:
        raise CodecError(f"cannot decode depth PNG: {exc}") from exc
    if units.ndim != 2:
        raise CodecError(f"depth PNG must be single-channel, got shape {units.shape}", code="bad_depth")
    if units.dtype.kind == "i":  # PIL's mode "I" (32-bit) PNGs
        if units.min(initial=0) < 0 or units.max(initial=0) > 65535:
            raise CodecError("depth PNG values outside the 16-bit range", code="bad_depth")
        units = units.astype(np.uint16)
    return units


def decode_depth_png16(data: bytes, scale: float = 1000.0, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """16-bit (or 8-bit) greyscale PNG of depth units -> float32 metres, NaN where the value is 0."""
    if not data.startswith(PNG_MAGIC):
        raise UnsupportedFormatError("depth PNG payload does not start with the PNG signature")
    if not (scale > 0 and np.isfinite(scale)):
        raise InputError(f"depth_scale must be a positive number, got {scale}")
    return _units_to_metres(_png_units(data, max_pixels), scale)


def decode_units_png16(data: bytes, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """16-bit (or 8-bit) greyscale PNG -> its integer units ``[H, W]`` (uint16, or uint8 for an 8-bit PNG)."""
    if not data.startswith(PNG_MAGIC):
        raise UnsupportedFormatError("depth PNG payload does not start with the PNG signature")
    return _png_units(data, max_pixels)


def encode_depth_u16zst(depth_m: np.ndarray, scale: float = 1000.0) -> bytes:
    """Float metres -> zstd-compressed uint16 ``.npy`` of ``round(depth * scale)``, 0 = invalid."""
    return encode_npy(depth_to_units(depth_m, scale), compress=True, level=1)


def decode_depth_u16zst(data: bytes, scale: float = 1000.0, *, shape: tuple[int, int] | None = None,
                        max_bytes: int = 1 << 30) -> np.ndarray:
    """Inverse of :func:`encode_depth_u16zst` -> float32 metres, NaN where the value is 0."""
    units = decode_npy(data, max_bytes=max_bytes, check_header=_depth_header_check(shape, kinds="u"))
    return _units_to_metres(units.reshape(units.shape[:2]), scale)


def depth_size(data: bytes) -> Optional[tuple[int, int]]:
    """``(H, W)`` of a depth payload from its header alone (PNG, JPEG XL, ``.npy`` plain or zstd), nothing
    decoded or inflated past the header; None when the header cannot be read (decoding says why). The
    service admits a frame by the larger of its image and its depth: its outputs are made at the depth's
    size."""
    try:
        if data.startswith(PNG_MAGIC) and len(data) >= 24:
            w, h = struct.unpack_from(">II", data, 16)
            return int(h), int(w)
        if data.startswith(JXL_MAGICS):
            head = jxl_header.read(data, max_frames=0)
            w, h = (head.width, head.height) if head is not None else _jxl_size(data)
            return h, w
        if data.startswith((ZSTD_MAGIC, NPY_MAGIC)):
            compressed = data.startswith(ZSTD_MAGIC)
            src = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data)) if compressed else io.BytesIO(data)
            with src:
                shape = _read_npy_header(src, compressed)[0]
            return (int(shape[0]), int(shape[1])) if len(shape) >= 2 else None
    except (InputError, ValueError, zstandard.ZstdError):
        return None
    return None


def _need_imagecodecs(what: str):
    if imagecodecs is None:
        raise UnsupportedFormatError(f"{what} needs the 'imagecodecs' package (pip install 'silica[codecs]')")
    return imagecodecs


def encode_units_jxl(units: np.ndarray, *, effort: int = 1) -> bytes:
    """A uint8/uint16 ``[H, W]`` array -> lossless JPEG XL."""
    return _need_imagecodecs("JPEG XL").jpegxl_encode(np.ascontiguousarray(units), lossless=True, effort=effort)


def encode_depth_jxl(depth_m: np.ndarray, scale: float = 1000.0, *, effort: int = 1) -> bytes:
    """Float metres -> lossless 16-bit JPEG XL of ``round(depth * scale)``, 0 = invalid."""
    return encode_units_jxl(depth_to_units(depth_m, scale), effort=effort)


def decode_depth_jxl(data: bytes, scale: float = 1000.0, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """A lossless single-channel JPEG XL of depth units -> float32 metres, NaN where the value is 0."""
    if not (scale > 0 and np.isfinite(scale)):
        raise InputError(f"depth_scale must be a positive number, got {scale}")
    return _units_to_metres(decode_units_jxl(data, max_pixels=max_pixels), scale)


def decode_units_jxl(data: bytes, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """A lossless single-channel 8/16-bit JPEG XL of one frame -> its integer units.

    Before anything is decoded, libjxl reads the headers (:mod:`silica_protocol.wire.jxl_header`: any
    container layout, ``jxlp`` parts split anywhere): more than ``max_pixels`` is :class:`TooLargeError`, more
    than one frame (an animation, or layers) or other than one integer channel of at most 16 bits is
    ``bad_depth``. Only the first frame is ever decoded. Without libjxl to ask, the SizeHeader is read here."""
    if not data.startswith(JXL_MAGICS):
        raise UnsupportedFormatError("JPEG XL payload does not start with a JPEG XL signature")
    codec = _need_imagecodecs("JPEG XL")
    head = jxl_header.read(data, max_frames=1, max_pixels=max_pixels)
    w, h = (head.width, head.height) if head is not None else _jxl_size(data)
    if w * h > max_pixels:
        raise TooLargeError(f"JPEG XL is {w}x{h} = {w * h} pixels, above the limit of {max_pixels}")
    if head is not None:
        if head.frames != 1:
            raise CodecError("a JPEG XL of depth units holds one frame; this one holds "
                             + ("none" if not head.frames else "more (an animation or layers), none was decoded"),
                             code="bad_depth")
        if head.colour_channels != 1 or head.extra_channels or head.float_samples or head.bits > 16:
            raise CodecError(f"a JPEG XL of units must be single-channel integers of at most 16 bits, got "
                             f"{head.colour_channels}+{head.extra_channels} channels of "
                             f"{head.bits}-bit {'float' if head.float_samples else 'integer'} samples", code="bad_depth")
    try:
        units = codec.jpegxl_decode(data, 0)  # the first frame only, whatever the headers said
    except Exception as exc:
        raise CodecError(f"cannot decode depth JPEG XL: {exc}") from exc
    if units.ndim != 2 or units.dtype.kind not in "u":
        raise CodecError(f"a JPEG XL of units must be single-channel 8/16-bit, got {units.shape} {units.dtype}",
                         code="bad_depth")
    if units.shape != (h, w):
        raise CodecError(f"the JPEG XL header says {w}x{h} but {units.shape[1]}x{units.shape[0]} was decoded")
    return units


def _jxl_codestream(data: bytes, need: int = 64) -> bytes:
    """The start of the JPEG XL codestream (``need`` bytes): the data itself, the ``jxlc`` box's payload, or the
    ``jxlp`` parts' payloads joined (a codestream may be split anywhere, even right after its signature)."""
    if data.startswith(JXL_MAGICS[0]):
        return data[:need]
    pos, parts = 0, b""
    while pos + 8 <= len(data) and len(parts) < need:
        size, kind = int.from_bytes(data[pos:pos + 4], "big"), data[pos + 4:pos + 8]
        head = 8
        if size == 1:  # a 64-bit size follows
            size, head = int.from_bytes(data[pos + 8:pos + 16], "big"), 16
        end = len(data) if size == 0 else pos + size  # 0 = "to the end of the file"
        if kind == b"jxlc":
            return data[pos + head:min(end, pos + head + need)]
        if kind == b"jxlp":
            parts += data[pos + head + 4:end]  # after the part's 4-byte index
        if size and size < head:
            break
        pos = end
    if parts:
        return parts[:need]
    raise CodecError("the JPEG XL container has no codestream box")


_JXL_RATIOS = {1: (1, 1), 2: (12, 10), 3: (4, 3), 4: (3, 2), 5: (16, 9), 6: (5, 4), 7: (2, 1)}


def _jxl_size(data: bytes) -> tuple[int, int]:
    """``(width, height)`` from a JPEG XL SizeHeader (ISO/IEC 18181-1), before anything is decoded."""
    code = _jxl_codestream(data)
    if not code.startswith(JXL_MAGICS[0]) or len(code) < 8:
        raise CodecError("cannot read the JPEG XL header: no codestream signature")
    bits = int.from_bytes(code[2:], "little")  # fields are packed from the least significant bit on
    pos = 0

    def read(n: int) -> int:
        nonlocal pos
        v = (bits >> pos) & ((1 << n) - 1)
        pos += n
        return v

    def size_u32() -> int:
        return read((9, 13, 18, 30)[read(2)]) + 1

    div8 = read(1)
    height = (read(5) + 1) * 8 if div8 else size_u32()
    ratio = read(3)
    if ratio:
        num, den = _JXL_RATIOS[ratio]
        width = height * num // den
    else:
        width = (read(5) + 1) * 8 if div8 else size_u32()
    return width, height


# ----------------------------------------------------------------------------------------------
# masks and probabilities as PNG


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def encode_mask_png1(mask: np.ndarray) -> bytes:
    """Boolean ``[H, W]`` -> 1-bit greyscale PNG (1 = glass).

    Written directly: each row's bits packed by numpy behind PNG's "no filter" byte, deflated at level 1.
    Pillow packed the bits itself and tried every filter, ten times slower for a larger file; Pillow and
    libpng read this one back (``tests/protocol/wire/test_codecs.py``)."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise InputError(f"mask must be 2-D [H, W], got shape {m.shape}")
    H, W = m.shape
    if H == 0 or W == 0:
        raise InputError(f"cannot encode an empty mask ({H}x{W})")
    rows = np.empty((H, 1 + (W + 7) // 8), np.uint8)
    rows[:, 0] = 0  # filter type None
    rows[:, 1:] = np.packbits(m.astype(bool, copy=False), axis=1)  # MSB first, the last byte zero-padded
    ihdr = struct.pack(">IIBBBBB", W, H, 1, 0, 0, 0, 0)  # 1-bit greyscale, deflate, adaptive filters, no interlace
    return (PNG_MAGIC + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib.compress(rows.tobytes(), 1))
            + _png_chunk(b"IEND", b""))


def decode_mask_png(data: bytes, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """A 1-bit or 8-bit PNG -> boolean ``[H, W]`` (any non-zero pixel is True)."""
    img = _open_image(data, max_pixels=max_pixels, formats=("PNG",))
    try:
        if img.mode not in ("1", "L", "P"):
            img = img.convert("L")
        return np.asarray(img).astype(bool)
    except Exception as exc:
        raise CodecError(f"cannot decode mask PNG: {exc}") from exc


def encode_prob_png8(prob: np.ndarray) -> bytes:
    """Float ``[H, W]`` in [0, 1] -> 8-bit PNG of ``round(p * 255)``."""
    p = np.asarray(prob, dtype=np.float32)
    if p.ndim != 2:
        raise InputError(f"probability map must be 2-D [H, W], got shape {p.shape}")
    q = np.rint(np.clip(np.nan_to_num(p), 0.0, 1.0) * 255.0).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(q, mode="L").save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def decode_prob_png8(data: bytes) -> np.ndarray:
    img = _open_image(data, max_pixels=DEFAULT_MAX_PIXELS, formats=("PNG",))
    if img.mode != "L":
        raise CodecError(f"probability PNG must be 8-bit greyscale, got mode {img.mode}")
    return np.asarray(img, dtype=np.float32) / 255.0


# ----------------------------------------------------------------------------------------------
# COCO RLE


def _rle_counts(mask: np.ndarray) -> list[int]:
    flat = np.asarray(mask, dtype=bool).ravel(order="F")
    if flat.size == 0:
        return [0]
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    if flat[0]:  # counts always start with a run of zeros
        runs = [0] + runs
    return runs


def _counts_to_string(counts: list[int]) -> str:
    """pycocotools' compressed counts: LEB128-like 5-bit groups, delta against counts[i-2]."""
    out = bytearray()
    for i, c in enumerate(counts):
        x = int(c)
        if i > 2:
            x -= int(counts[i - 2])
        more = True
        while more:
            ch = x & 0x1F
            x >>= 5
            more = (x != -1) if (ch & 0x10) else (x != 0)
            if more:
                ch |= 0x20
            out.append(ch + 48)
    return out.decode("ascii")


def _string_to_counts(s: str) -> list[int]:
    counts: list[int] = []
    data = s.encode("ascii")
    p = 0
    while p < len(data):
        x, k, more = 0, 0, True
        while more:
            if p >= len(data):
                raise CodecError("truncated RLE counts string")
            c = data[p] - 48
            if c < 0 or c > 63:
                raise CodecError("RLE counts string has a character outside pycocotools' alphabet")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def encode_mask_rle(mask: np.ndarray, *, compressed: bool = True) -> dict:
    """Boolean ``[H, W]`` -> ``{"size": [H, W], "counts": str | list[int]}`` (COCO layout)."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise InputError(f"mask must be 2-D [H, W], got shape {m.shape}")
    counts = _rle_counts(m)
    return {"size": [int(m.shape[0]), int(m.shape[1])],
            "counts": _counts_to_string(counts) if compressed else counts}


def decode_mask_rle(rle: dict) -> np.ndarray:
    """COCO RLE (compressed string or list counts) -> boolean ``[H, W]``."""
    try:
        h, w = (int(v) for v in rle["size"])
        counts = rle["counts"]
    except Exception as exc:
        raise CodecError("RLE must be a mapping with 'size': [h, w] and 'counts'") from exc
    if h < 0 or w < 0:
        raise CodecError("RLE size must be non-negative")
    if isinstance(counts, (bytes, str)):
        if isinstance(counts, bytes):
            counts = counts.decode("latin-1")  # any byte: the check below tells what is not ASCII
        if not counts.isascii():
            raise CodecError("RLE counts must be an ASCII string (COCO's compressed counts)")
        counts = _string_to_counts(counts)
    counts = np.asarray(counts, dtype=np.int64)
    if (counts < 0).any() or int(counts.sum()) != h * w:
        raise CodecError(f"RLE counts sum to {int(counts.sum())}, expected {h * w}")
    values = np.zeros(len(counts), dtype=bool)
    values[1::2] = True
    flat = np.repeat(values, counts)
    return flat.reshape((w, h)).T.copy()


# ----------------------------------------------------------------------------------------------
# npy (+ zstd)

_ZSTD_LEVEL = 3


def encode_npy(arr: np.ndarray, *, dtype: str | np.dtype | None = None, compress: bool = True,
               level: int = _ZSTD_LEVEL) -> bytes:
    """Array -> little-endian ``.npy`` bytes, zstd-compressed (at ``level``) unless ``compress=False``."""
    a = np.asarray(arr)
    if dtype is not None:
        a = a.astype(np.dtype(dtype).newbyteorder("<"), copy=False)
    elif a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    if a.dtype.kind == "O":
        raise InputError("object arrays cannot be encoded")
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    raw = buf.getvalue()
    return zstandard.ZstdCompressor(level=level).compress(raw) if compress else raw


def _read_full(src, n: int) -> bytes:
    """Up to ``n`` bytes from a stream that may return short reads (zstd)."""
    parts, got = [], 0
    while got < n:
        b = src.read(n - got)
        if not b:
            break
        parts.append(b)
        got += len(b)
    return b"".join(parts)


def _read_npy_header(src, compressed: bool = False) -> tuple[tuple, bool, np.dtype]:
    """Read a ``.npy`` preamble and header from ``src``: ``(shape, fortran_order, dtype)``. A zstd stream that
    ends before the preamble is cut short or corrupt (``decode_error``), not another format."""
    from numpy.lib import format as npy_format

    pre = _read_full(src, 8)
    if compressed and len(pre) < 8:
        raise CodecError("the zstd payload ends before its .npy header: it is cut short or corrupt")
    if len(pre) < 8 or not pre.startswith(NPY_MAGIC):
        raise UnsupportedFormatError("payload is not .npy bytes (bad magic)")
    major, minor = pre[6], pre[7]
    if (major, minor) not in ((1, 0), (2, 0)):
        raise CodecError(f"unsupported .npy format version {major}.{minor}")
    len_bytes = _read_full(src, 2 if major == 1 else 4)
    hlen = int.from_bytes(len_bytes, "little")
    if len(len_bytes) < (2 if major == 1 else 4) or hlen > 1 << 16:
        raise CodecError("cannot read .npy payload: bad header length")
    header = _read_full(src, hlen)
    if len(header) < hlen:
        raise CodecError("cannot read .npy payload: the header is cut short")
    f = io.BytesIO(pre + len_bytes + header)
    npy_format.read_magic(f)
    reader = npy_format.read_array_header_1_0 if major == 1 else npy_format.read_array_header_2_0
    try:
        shape, fortran, dtype = reader(f)
    except ValueError as exc:  # numpy's reason, but never a parser object's repr, and not the whole header
        why = str(exc)
        if "malformed node" in why or " at 0x" in why:
            why = "the header dictionary holds something other than literals"
        raise CodecError(f"cannot read .npy payload: {why[:200]}") from exc
    return tuple(shape), bool(fortran), dtype


def decode_npy(data: bytes, *, max_bytes: int = 1 << 30, check_header=None) -> np.ndarray:
    """``.npy`` bytes (optionally zstd-compressed) -> a writeable array. Pickled payloads are refused.

    The header is checked before anything is inflated or allocated: an object dtype
    (``pickle_refused``), more data than an uncompressed payload carries (``decode_error``), whatever
    ``check_header(shape, dtype)`` raises and more than ``max_bytes`` of data (:class:`TooLargeError`)
    are refused first, so a few KB of zstd cannot make the caller allocate more than ``max_bytes``.
    """
    compressed = data.startswith(ZSTD_MAGIC)
    try:
        src = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data)) if compressed else io.BytesIO(data)
        with src:
            shape, fortran, dtype = _read_npy_header(src, compressed)
            if dtype.hasobject:
                raise CodecError("pickled / object .npy payloads are refused", code="pickle_refused")
            count = math.prod(shape)  # Python ints: a crafted shape cannot wrap around
            need = count * dtype.itemsize
            if not compressed and need > len(data) - src.tell():
                raise CodecError(f"cannot read .npy payload: the header says {shape} {dtype} but the payload is "
                                 "shorter")
            if check_header is not None:
                check_header(shape, dtype)
            if need > max_bytes:
                raise TooLargeError(f".npy payload declares {shape} {dtype} = {need} bytes, above the limit of "
                                    f"{max_bytes}")
            buf = bytearray(need)
            got = 0
            view = memoryview(buf)
            while got < need:
                n = src.readinto(view[got:])
                if not n:
                    break
                got += n
    except zstandard.ZstdError as exc:
        raise CodecError(f"cannot decompress zstd payload: {exc}") from exc
    if got < need:
        raise CodecError(f"cannot read .npy payload: the header says {shape} {dtype} but the payload is shorter")
    try:
        arr = np.frombuffer(buf, dtype=dtype, count=count)
        return arr.reshape(shape, order="F" if fortran else "C")
    except (ValueError, TypeError) as exc:
        raise CodecError(f"cannot read .npy payload: {exc}") from exc


def _depth_header_check(shape_hw, kinds: str = "fui"):
    """``shape_hw``: the ``(H, W)`` the depth must have, or a callable that takes the header's ``(H, W)``
    and raises if the depth may not have it."""

    def check(shape: tuple, dtype: np.dtype) -> None:
        if not (len(shape) == 2 or (len(shape) == 3 and shape[-1] == 1)):
            raise CodecError(f"depth array must be 2-D [H, W], got shape {shape}", code="bad_depth")
        if dtype.kind not in kinds or (kinds == "u" and dtype.itemsize > 2):
            want = "uint8 or uint16 units" if kinds == "u" else "numeric"
            raise CodecError(f"depth array must be {want}, got dtype {dtype}", code="bad_depth")
        if callable(shape_hw):
            shape_hw(tuple(shape[:2]))
        elif shape_hw is not None and tuple(shape[:2]) != tuple(shape_hw):
            raise depth_size_mismatch(shape[:2], shape_hw)
        if dtype.itemsize > 8:  # at most float64 / int64: more bytes per pixel is a bomb, not depth
            raise TooLargeError(f"depth array of {dtype} ({dtype.itemsize} bytes per pixel): at most 8 are read")

    return check


def decode_depth_npy(data: bytes, *, shape=None, max_bytes: int = 1 << 30,
                     scale: float = 1000.0, keep_units: bool = False):
    """``.npy`` depth (optionally zstd-compressed) -> float32 metres, NaN invalid. A float array is metres
    (NaN, 0 or negative = invalid); an integer array is ``scale`` units per metre (0 = invalid), as
    :func:`encode_depth_u16zst` writes them; ``keep_units``: an 8/16-bit one comes back as a
    :class:`~silica_protocol.maths.units.UnitDepth`.

    ``shape``: the ``(H, W)`` the depth must have (or a callable that refuses a header's ``(H, W)``);
    checked from the header, before inflating.
    """
    arr = decode_npy(data, max_bytes=max_bytes, check_header=_depth_header_check(shape))
    if arr.ndim == 3:
        arr = arr[..., 0]
    if arr.dtype.kind in "ui":
        if arr.dtype.kind == "i" and arr.min(initial=0) < 0:
            raise CodecError("integer depth has negative values (use 0 for invalid pixels)", code="bad_depth")
        if keep_units and arr.dtype in (np.uint8, np.uint16):
            return depth_units.UnitDepth(arr, scale)
        return _units_to_metres(arr, scale)
    d = arr.astype(np.float32)
    d[~np.isfinite(d) | (d <= 0)] = np.nan
    return d
