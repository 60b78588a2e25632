"""What a JPEG XL holds, read by libjxl itself before anything is decoded: its size and how many frames.

imagecodecs decodes JPEG XL with libjxl but says nothing of a file before decoding all of it (every frame:
a few KB can hold dozens of full-size frames). Here libjxl's decoder is driven through its C API
(``ctypes``, the library imagecodecs loads, or the system's) for its basic info and its frame headers only:
libjxl parses the container (``jxlc``, ``jxlp`` parts in any split, ``brob`` boxes) and the codestream's
headers itself and skips each frame's data through its table of contents, so measuring costs well under a
millisecond whatever the file holds. Coalescing is turned off, so that every layer counts as a frame (a
still image made of many layers costs as much to decode as that many frames).

:func:`read` returns a :class:`JxlHeader`, or None where libjxl cannot be loaded (the caller then falls
back on its own SizeHeader reading); a file libjxl refuses raises :class:`~silica_protocol.errors.CodecError`.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from silica_protocol.errors import CodecError

# JxlDecoderStatus and event values (libjxl's decode.h; stable since 0.7)
_SUCCESS, _ERROR, _NEED_MORE_INPUT = 0, 1, 2
_BASIC_INFO, _FRAME = 0x40, 0x400
#: the fields of JxlBasicInfo read here, by byte offset (the struct is 204 bytes; its layout is libjxl's ABI)
_XSIZE, _YSIZE, _BITS, _EXPONENT_BITS, _ANIMATION, _ORIENTATION, _COLOURS, _EXTRAS = 4, 8, 12, 16, 44, 48, 52, 56
_INFO_BYTES = 512  # room beyond the struct's size, whatever a later libjxl adds inside its padding


@dataclass(frozen=True)
class JxlHeader:
    """A JPEG XL's image as libjxl reads it from the headers."""

    width: int  # as decoded (after the orientation is applied)
    height: int
    frames: int  # frames counted before the reading stopped (it stops past ``max_frames``)
    bits: int  # bits per sample
    float_samples: bool
    colour_channels: int
    extra_channels: int
    animated: bool


def _candidates() -> list[str]:
    names = []
    try:
        import imagecodecs

        imagecodecs.jpegxl_version()  # loads imagecodecs' libjxl and what it needs (found through its rpath)
        here = Path(imagecodecs.__file__).resolve().parent
        for folder in (here, here.parent / "imagecodecs.libs", here / ".dylibs", here.parent / "imagecodecs.dylibs"):
            if folder.is_dir():
                names += sorted(str(p) for p in folder.iterdir()
                                if p.name.startswith("libjxl") and not p.name.startswith(("libjxl_", "libjxl-cms"))
                                and (".so" in p.name or p.suffix == ".dylib"))
    except (ImportError, AttributeError):  # pragma: no cover - depends on the install
        pass
    found = ctypes.util.find_library("jxl")
    if found:
        names.append(found)
    return names


@functools.lru_cache(None)
def _library():
    for name in _candidates():
        try:
            lib = ctypes.CDLL(name)
            lib.JxlDecoderCreate.restype = ctypes.c_void_p
            lib.JxlDecoderCreate.argtypes = [ctypes.c_void_p]
            lib.JxlDecoderDestroy.argtypes = [ctypes.c_void_p]
            lib.JxlDecoderSubscribeEvents.argtypes = [ctypes.c_void_p, ctypes.c_int]
            lib.JxlDecoderSetCoalescing.argtypes = [ctypes.c_void_p, ctypes.c_int]
            lib.JxlDecoderSetInput.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t]
            lib.JxlDecoderCloseInput.argtypes = [ctypes.c_void_p]
            lib.JxlDecoderProcessInput.argtypes = [ctypes.c_void_p]
            lib.JxlDecoderGetBasicInfo.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
            for fn in ("JxlDecoderSubscribeEvents", "JxlDecoderSetCoalescing", "JxlDecoderSetInput",
                       "JxlDecoderProcessInput", "JxlDecoderGetBasicInfo"):
                getattr(lib, fn).restype = ctypes.c_int
            return lib
        except (OSError, AttributeError):
            continue
    return None


def available() -> bool:
    """Whether libjxl could be loaded (else :func:`read` returns None)."""
    return _library() is not None


def read(data: bytes, *, max_frames: int = 1, max_pixels: Optional[int] = None) -> Optional[JxlHeader]:
    """The image a JPEG XL (bare codestream or container) holds, from its headers: size, and its frames
    counted up to ``max_frames + 1`` (enough to know there are too many). The reading stops at the size
    when the image is larger than ``max_pixels``. None when libjxl is not available."""
    lib = _library()
    if lib is None:
        return None
    dec = lib.JxlDecoderCreate(None)
    if not dec:
        raise MemoryError("JxlDecoderCreate failed")
    info = ctypes.create_string_buffer(_INFO_BYTES)
    u32 = lambda offset: int.from_bytes(info.raw[offset:offset + 4], "little")  # noqa: E731
    try:
        if lib.JxlDecoderSubscribeEvents(dec, _BASIC_INFO | _FRAME) != _SUCCESS or \
                lib.JxlDecoderSetCoalescing(dec, 0) != _SUCCESS or \
                lib.JxlDecoderSetInput(dec, data, len(data)) != _SUCCESS:
            raise CodecError("libjxl refused the JPEG XL decoder's settings")
        lib.JxlDecoderCloseInput(dec)
        header: Optional[dict] = None
        frames = 0
        while True:
            status = lib.JxlDecoderProcessInput(dec)
            if status == _BASIC_INFO:
                if lib.JxlDecoderGetBasicInfo(dec, info) != _SUCCESS:
                    raise CodecError("cannot read the JPEG XL's basic info")
                w, h = u32(_XSIZE), u32(_YSIZE)
                if u32(_ORIENTATION) > 4:  # orientations 5-8 transpose the image
                    w, h = h, w
                header = dict(width=w, height=h, bits=u32(_BITS), float_samples=u32(_EXPONENT_BITS) > 0,
                              colour_channels=u32(_COLOURS), extra_channels=u32(_EXTRAS),
                              animated=bool(u32(_ANIMATION)))
                if max_pixels is not None and w * h > max_pixels:
                    break
            elif status == _FRAME:
                frames += 1
                if frames > max_frames:
                    break
            elif status == _SUCCESS:
                break
            elif status == _NEED_MORE_INPUT:
                raise CodecError("the JPEG XL is truncated (libjxl needs more input)")
            else:
                raise CodecError("the JPEG XL's headers are invalid (libjxl refused them)")
        if header is None:
            raise CodecError("the JPEG XL has no image header")
        return JxlHeader(frames=frames, **header)
    finally:
        lib.JxlDecoderDestroy(dec)
