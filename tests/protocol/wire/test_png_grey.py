"""The fast greyscale PNG reader (silica_protocol.wire.png_grey) reads what libpng and Pillow read.

The PNGs are written here with every row filter PNG has (a filter written from the specification's
definition), and libpng and Pillow, not this reader, say what they hold; the real depth frames of
../shared/data are read by all three too.
"""

from __future__ import annotations

import io
import struct
import zlib

import imagecodecs  # a server dependency: the fast path is the service's
import numpy as np
import pytest
from PIL import Image

from silica_protocol.errors import CodecError, TooLargeError
from silica_protocol.wire import codecs, png_grey


def _paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else (b if pb <= pc else c)


def _filter_row(kind: int, row: bytes, prev: bytes, bpp: int) -> bytes:
    """PNG's filter ``kind`` applied to ``row`` (bytes), the row above being ``prev``."""
    out = bytearray(len(row))
    for x, v in enumerate(row):
        a = row[x - bpp] if x >= bpp else 0
        b = prev[x]
        c = prev[x - bpp] if x >= bpp else 0
        pred = (0, a, b, (a + b) // 2, _paeth(a, b, c))[kind]
        out[x] = (v - pred) & 255
    return bytes([kind]) + bytes(out)


def _chunk(kind: bytes, body: bytes, crc: int | None = None) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) if crc is None else crc)


def _png(units: np.ndarray, filters, *, idat_parts: int = 1, extra: bytes = b"", interlace: int = 0) -> bytes:
    """A greyscale PNG of ``units`` (uint8 or uint16) with row ``y`` filtered by ``filters[y % len]``."""
    h, w = units.shape
    bits = units.dtype.itemsize * 8
    data = units.astype(f">u{units.dtype.itemsize}").tobytes()
    stride = w * units.dtype.itemsize
    prev, rows = bytes(stride), []
    for y in range(h):
        row = data[y * stride:(y + 1) * stride]
        rows.append(_filter_row(filters[y % len(filters)], row, prev, units.dtype.itemsize))
        prev = row
    z = zlib.compress(b"".join(rows), 6)
    cut = [len(z) * i // idat_parts for i in range(idat_parts + 1)]
    idats = b"".join(_chunk(b"IDAT", z[cut[i]:cut[i + 1]]) for i in range(idat_parts))
    ihdr = struct.pack(">IIBBBBB", w, h, bits, 0, 0, 0, interlace)
    return png_grey.PNG_MAGIC + _chunk(b"IHDR", ihdr) + extra + idats + _chunk(b"IEND", b"")


#: Adam7's seven passes: (first column, first row, column step, row step)
_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))


def _adam7_png(units: np.ndarray) -> bytes:
    """An interlaced 16-bit greyscale PNG (no filters)."""
    rows = []
    for x0, y0, dx, dy in _ADAM7:
        sub = units[y0::dy, x0::dx]
        if sub.size:
            rows += [b"\0" + r.astype(">u2").tobytes() for r in sub]
    ihdr = struct.pack(">IIBBBBB", units.shape[1], units.shape[0], 16, 0, 0, 0, 1)
    return (png_grey.PNG_MAGIC + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(b"".join(rows)))
            + _chunk(b"IEND", b""))


def _both_references(png: bytes) -> np.ndarray:
    ref = imagecodecs.png_decode(png)
    pil = np.asarray(Image.open(io.BytesIO(png)))
    np.testing.assert_array_equal(pil.astype(np.int64), ref.astype(np.int64))
    return ref


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("filters", [[0], [1], [2], [3], [4], [4, 2, 3, 1, 0], [2, 4, 4, 3]],
                         ids=["none", "sub", "up", "average", "paeth", "mixed", "up-first"])
def test_every_filter_reads_as_libpng_and_pillow_read_it(dtype, filters):
    rng = np.random.default_rng(len(filters) * 7 + np.dtype(dtype).itemsize)
    top = np.iinfo(dtype).max
    smooth = np.cumsum(rng.integers(-3, 4, (23, 37)), axis=1) + 2000  # like depth: neighbours close
    units = np.where(rng.random((23, 37)) < 0.5, smooth % (top + 1), rng.integers(0, top + 1, (23, 37))).astype(dtype)
    png = _png(units, filters)
    ref = _both_references(png)
    np.testing.assert_array_equal(ref, units)  # the PNG written here is what it was meant to be
    got = png_grey.read_grey(png, max_pixels=10 ** 6)
    assert got.dtype == dtype and got.shape == units.shape and got.flags.c_contiguous and got.flags.writeable
    np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize("shape", [(1, 1), (1, 9), (7, 1), (3, 2), (2, 1001)])
def test_edge_sizes_and_split_image_data(shape):
    rng = np.random.default_rng(shape[1])
    units = rng.integers(0, 65536, shape).astype(np.uint16)
    extra = _chunk(b"tEXt", b"Software\0test") + _chunk(b"gAMA", struct.pack(">I", 45455))
    png = _png(units, [4, 3, 1], idat_parts=min(3, len(zlib.compress(units.tobytes()))), extra=extra)
    np.testing.assert_array_equal(png_grey.read_grey(png, max_pixels=10 ** 6), _both_references(png))


def test_the_shared_depth_frames_read_as_libpng_reads_them(shared_data):
    paths = sorted(shared_data.glob("**/*depth*.png"))
    assert len(paths) >= 4
    for p in paths:
        data = p.read_bytes()
        got = png_grey.read_grey(data, max_pixels=10 ** 8)
        assert got is not None, p
        np.testing.assert_array_equal(got, imagecodecs.png_decode(data), err_msg=str(p))


def test_the_service_decoder_takes_the_fast_path(shared_data, monkeypatch):
    data = (shared_data / "rgbd" / "tum_depth_x5000.png").read_bytes()
    ref = imagecodecs.png_decode(data)
    calls = []
    real = png_grey.read_grey
    monkeypatch.setattr(png_grey, "read_grey", lambda d, **kw: calls.append(1) or real(d, **kw))
    np.testing.assert_array_equal(codecs.decode_units_png16(data), ref)
    assert calls == [1]
    # an interlaced PNG is left to libpng, which reads it
    units = np.arange(35, dtype=np.uint16).reshape(5, 7) * 1000
    adam7 = _adam7_png(units)
    assert png_grey.read_grey(adam7, max_pixels=100) is None
    np.testing.assert_array_equal(codecs.decode_units_png16(adam7), units)
    assert calls == [1, 1, 1]


def test_what_the_fast_path_leaves_to_libpng():
    rgb = imagecodecs.png_encode(np.zeros((4, 5, 3), np.uint8))
    assert png_grey.read_grey(rgb, max_pixels=100) is None
    buf = io.BytesIO()
    Image.new("1", (5, 4)).save(buf, format="PNG")  # 1-bit
    assert png_grey.read_grey(buf.getvalue(), max_pixels=100) is None
    assert png_grey.read_grey(b"GIF89a" + bytes(40), max_pixels=100) is None
    # a transparent value: libpng gives the frame an alpha channel, and the service refuses a depth with two
    units = np.arange(20, dtype=np.uint16).reshape(4, 5)
    trns = _png(units, [0], extra=_chunk(b"tRNS", b"\x00\x07"))
    assert png_grey.read_grey(trns, max_pixels=100) is None
    np.testing.assert_array_equal(png_grey.read_grey(_png(units, [0]), max_pixels=100), units)
    assert refused_by_service(trns).code == "bad_depth"


def _good() -> tuple[np.ndarray, bytes]:
    units = (np.arange(12 * 10, dtype=np.uint16).reshape(12, 10) * 97) % 4000
    return units, _png(units, [4, 1, 2])


def _good_parts() -> tuple[np.ndarray, bytes, int, bytes]:
    """:func:`_good`, where its header ends, and its rows as they were filtered (inflated)."""
    units, png = _good()
    ihdr_end = 8 + 12 + 13
    return units, png, ihdr_end, zlib.decompress(png[ihdr_end + 8:png.index(b"IEND") - 8])


def _with_idat(png: bytes, body: bytes, crc: int | None = None) -> bytes:
    i = png.index(b"IDAT") - 4
    n = struct.unpack(">I", png[i:i + 4])[0]
    return png[:i] + _chunk(b"IDAT", body, crc) + png[i + 12 + n:]


def refused_by_service(data: bytes) -> CodecError:
    with pytest.raises(CodecError) as e:
        codecs.decode_units_png16(data)
    return e.value


def test_malformed_streams_are_codec_errors_as_libpng_refuses_them():
    units, png, ihdr_end, idat = _good_parts()
    cases = {
        "truncated": png[:-20],
        "a chunk CRC": png[:ihdr_end - 1] + bytes([png[ihdr_end - 1] ^ 1]) + png[ihdr_end:],
        "a data CRC": _with_idat(png, zlib.compress(idat), crc=0),
        "not zlib": _with_idat(png, b"\x00" * 40),
        "adler32": _with_idat(png, zlib.compress(idat)[:-1] + b"\x00"),
        "short data": _with_idat(png, zlib.compress(idat[:-5])),
        "filter 5": _with_idat(png, zlib.compress(idat[:21] + b"\x05" + idat[22:])),
        "no IDAT": png[:ihdr_end] + _chunk(b"IEND", b""),
        "huge chunk": png[:ihdr_end] + struct.pack(">I", 0xFFFFFFF0) + b"IDAT" + bytes(20),
    }
    for name, bad in cases.items():
        with pytest.raises(CodecError) as e:
            png_grey.read_grey(bad, max_pixels=10 ** 6)
        assert e.value.code == "decode_error", name
        with pytest.raises(Exception):  # libpng refuses each too (its error types vary)
            imagecodecs.png_decode(bad)
        e = refused_by_service(bad)
        assert str(e).startswith("cannot decode depth PNG: ") and e.code == "decode_error", name
    with pytest.raises(CodecError, match="row 1 has an unknown filter type 5"):
        png_grey.read_grey(cases["filter 5"], max_pixels=10 ** 6)
    np.testing.assert_array_equal(png_grey.read_grey(png, max_pixels=10 ** 6), units)
    # what libpng reads, this reads: data that ends without its IEND chunk
    np.testing.assert_array_equal(png_grey.read_grey(png[:-12], max_pixels=10 ** 6), imagecodecs.png_decode(png[:-12]))


def test_what_libpng_reads_past_or_refuses_by_its_chunk_rules_is_left_to_it():
    """The fast path returns None, and the service answers as libpng does: reads the frame, or refuses it."""
    units, png, ihdr_end, idat = _good_parts()
    z = zlib.compress(idat)
    iend = png.index(b"IEND") - 4
    read = {  # libpng warns and reads the rows its header says
        "long data": _with_idat(png, zlib.compress(idat + b"\x00" * 11)),
        "an ancillary chunk's CRC": png[:iend] + _chunk(b"tEXt", b"k\x00v", crc=1) + png[iend:],
    }
    refused = {  # libpng's chunk-order and critical-chunk rules
        "IDATs apart": png[:ihdr_end] + _chunk(b"IDAT", z[:9]) + _chunk(b"tEXt", b"k\x00v") + _chunk(b"IDAT", z[9:])
        + _chunk(b"IEND", b""),
        "an unknown critical chunk": png[:ihdr_end] + _chunk(b"ABCD", b"x") + png[ihdr_end:],
        "a second header": png[:ihdr_end] + png[8:ihdr_end] + png[ihdr_end:],
    }
    for name, data in {**read, **refused}.items():
        assert png_grey.read_grey(data, max_pixels=10 ** 6) is None, name
    for name, data in read.items():
        np.testing.assert_array_equal(imagecodecs.png_decode(data), units, err_msg=name)
        np.testing.assert_array_equal(codecs.decode_units_png16(data), units, err_msg=name)
    for name, data in refused.items():
        with pytest.raises(Exception):
            imagecodecs.png_decode(data)
        assert isinstance(refused_by_service(data), CodecError), name


def test_the_pixel_limit_is_checked_before_inflating():
    units, png = _good()
    with pytest.raises(TooLargeError):
        png_grey.read_grey(png, max_pixels=119)
    assert png_grey.read_grey(png, max_pixels=120).shape == (12, 10)
    bomb = png_grey.PNG_MAGIC + _chunk(b"IHDR", struct.pack(">IIBBBBB", 100000, 100000, 16, 0, 0, 0, 0))
    with pytest.raises(TooLargeError):
        codecs.decode_units_png16(bomb + _chunk(b"IEND", b""), max_pixels=10 ** 8)
