"""Payloads that pass the size checks and cost the decoder more than their bytes say (issue 26), built
deterministically and cached, for the corpus (:mod:`silica_harness.corpus`), the memory tests and
``bench/hostile.py``:

- :func:`jxl_frames`: a lossless JPEG XL holding many full-size frames in a few KB;
- :func:`jxl_split_container`: a JPEG XL container whose codestream is split into ``jxlp`` boxes right
  after its signature, so that the size header is in the second box;
- :func:`progressive_scan_bomb`: a flat progressive JPEG with one of its scans repeated many times;
- :func:`jpeg_cut_with_eoi`, :func:`jpeg_header_lies`: JPEGs whose entropy-coded data ends early;
- :func:`overlapping_blob_frame`: a stream frame whose blob table lists one range many times;
- :func:`npy_header_with_call`: a ``.npy`` whose header dictionary holds a call;
- :func:`u16zst_truncated`: a zstd ``.npy`` of depth units cut in half.
"""

from __future__ import annotations

import functools
import io
import struct

import numpy as np
import orjson
from PIL import Image

from silica_protocol import wire


@functools.lru_cache(None)
def jxl_frames(frames: int = 16, side: int = 2000) -> bytes:
    """``frames`` flat ``side`` x ``side`` 16-bit frames, lossless (about 4 KB for 16 of 2000 x 2000)."""
    import imagecodecs

    return imagecodecs.jpegxl_encode(np.zeros((frames, side, side), np.uint16), lossless=True, effort=1,
                                     photometric="gray")


def _box(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", 8 + len(payload)) + kind + payload


@functools.lru_cache(None)
def jxl_split_container(side: int = 7000, first_part: int = 2) -> bytes:
    """A flat ``side`` x ``side`` 16-bit lossless JPEG XL in the ISO BMFF container, its codestream split into two
    ``jxlp`` boxes after ``first_part`` bytes (the signature alone): the SizeHeader is in the second box.
    libjxl reads it as a normal image (ISO/IEC 18181-2: the parts concatenated are the codestream)."""
    import imagecodecs

    data = imagecodecs.jpegxl_encode(np.zeros((side, side), np.uint16), lossless=True, effort=1)
    kept = b""  # a 16-bit image comes in a container with its level box (jxll) before the codestream
    code = data
    if not data.startswith(b"\xff\x0a"):
        pos, code = 0, None
        while pos + 8 <= len(data):
            size, kind = int.from_bytes(data[pos:pos + 4], "big"), data[pos + 4:pos + 8]
            if kind == b"jxlc":
                code = data[pos + 8:pos + size] if size else data[pos + 8:]
            elif kind == b"jxll":
                kept += data[pos:pos + size]
            pos += size if size else len(data)
        assert code is not None and code.startswith(b"\xff\x0a"), "a codestream box"
    signature = _box(b"JXL ", b"\r\n\x87\n")
    ftyp = _box(b"ftyp", b"jxl \x00\x00\x00\x00jxl ") + kept
    parts = [code[:first_part], code[first_part:]]
    boxes = [_box(b"jxlp", struct.pack(">I", i | (0x80000000 if i == len(parts) - 1 else 0)) + part)
             for i, part in enumerate(parts)]
    return signature + ftyp + b"".join(boxes)


def jpeg_segments(data: bytes) -> list[tuple[int, int, int]]:
    """``(marker, start, end)`` of each segment of a JPEG after SOI, a scan with its entropy-coded data."""
    out, i = [], 2
    while i + 4 <= len(data):
        marker = data[i + 1]
        if marker == 0xD9:
            out.append((marker, i, i + 2))
            break
        length = int.from_bytes(data[i + 2:i + 4], "big")
        end = i + 2 + length
        if marker == 0xDA:  # the entropy-coded data runs to the next marker that is not a stuffed 0 or an RST
            while True:
                end = data.index(b"\xff", end)
                if data[end + 1] == 0 or 0xD0 <= data[end + 1] <= 0xD7:
                    end += 2
                    continue
                break
        out.append((marker, i, end))
        i = end
    return out


@functools.lru_cache(None)
def progressive_scan_bomb(side: int = 4000, scans: int = 1500) -> bytes:
    """A flat ``side`` x ``side`` progressive JPEG whose last refinement scan is repeated until the file has
    ``scans`` scans (about 140 KB for 1500 scans of 4000 x 4000); libjpeg decodes every one of them, each
    costing a pass over the whole image's coefficients."""
    buf = io.BytesIO()
    Image.new("RGB", (side, side), (120, 130, 140)).save(buf, "JPEG", progressive=True, quality=90)
    data = buf.getvalue()
    segments = jpeg_segments(data)
    sos = [s for s in segments if s[0] == 0xDA]
    _, start, end = sos[-1]
    eoi = segments[-1][1]
    return data[:eoi] + data[start:end] * (scans - len(sos)) + data[eoi:]


def _photo_jpeg(h: int, w: int) -> bytes:
    rng = np.random.default_rng(26)
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([xx * 255 // w, yy * 255 // h, (xx ^ yy) & 255], -1) + rng.integers(0, 40, (h, w, 3))
    buf = io.BytesIO()
    Image.fromarray(np.clip(rgb, 0, 255).astype(np.uint8)).save(buf, "JPEG", quality=90)
    return buf.getvalue()


@functools.lru_cache(None)
def jpeg_cut_with_eoi(h: int = 480, w: int = 640, keep: float = 0.05) -> bytes:
    """A JPEG cut at ``keep`` of its bytes, with an end-of-image marker appended: libjpeg fills the missing
    rows with grey and says so only as a warning."""
    data = _photo_jpeg(h, w)
    return data[: int(len(data) * keep)] + b"\xff\xd9"


@functools.lru_cache(None)
def jpeg_header_lies(h: int = 48, w: int = 64, says: tuple[int, int] = (3000, 3000)) -> bytes:
    """A ``w`` x ``h`` JPEG whose frame header says ``says`` (height, width): its data covers a corner."""
    data = bytearray(_photo_jpeg(h, w))
    sof = data.index(b"\xff\xc0")
    data[sof + 5:sof + 9] = struct.pack(">HH", *says)
    return bytes(data)


def overlapping_blob_frame(image: bytes, copies: int = 300, blob_bytes: int = 1 << 20) -> bytes:
    """A stream frame (``SLF1``) of one ``blob_bytes`` body whose blob table names that range ``copies``
    times (``image`` is the first, a real image at the start of the range): unpacked naively, the body is
    copied ``copies`` times."""
    body = image + b"\x00" * max(0, blob_bytes - len(image))
    table = {"image": {"offset": 0, "length": len(body)}}
    table.update({f"x{i}": {"offset": 0, "length": len(body)} for i in range(copies - 1)})
    head = orjson.dumps({"seq": 1, "frame_id": "overlap", "blobs": table})
    return wire.FRAME_MAGIC + struct.pack("<I", len(head)) + head + body


def npy_header_with_call() -> bytes:
    """A ``.npy`` whose header dictionary holds a call (``ast.literal_eval`` refuses it; its message used to
    name the parser's node object and its address)."""
    header = b"{'descr': '<f4', 'fortran_order': False, 'shape': __import__('os').getpid(), }"
    header += b" " * (63 - (10 + len(header)) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + b"\x00" * 64


def u16zst_truncated(h: int = 48, w: int = 64) -> bytes:
    """A zstd ``.npy`` of 16-bit depth units, cut in half."""
    from silica_protocol.wire.codecs import encode_depth_u16zst

    rng = np.random.default_rng(26)
    data = encode_depth_u16zst(1.5 + rng.random((h, w), dtype=np.float32))
    return data[: len(data) // 2]
