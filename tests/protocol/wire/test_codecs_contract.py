"""The codecs (protocol/silica_protocol/wire/codecs.py) through their public functions: what every image mode decodes to,
the reduced-scale JPEG decode, integer depth units and their limits, the JPEG XL size header (bare and in
its container), masks, probabilities, COCO RLE and .npy, and every refusal word for word. Expected values
are worked out here from the inputs; pycocotools and imagecodecs are the independent references where
they apply. The round trips and the bomb defences are tests/protocol/wire/test_codecs.py."""

from __future__ import annotations

import io
import math
import struct

import numpy as np
import pytest
from PIL import Image

from silica_protocol.errors import CodecError, InputError, TooLargeError, UnsupportedFormatError
from silica_protocol.wire import codecs

ic = codecs.imagecodecs  # the server extra's libpng / libjxl (the tests run on it)


def png(img: Image.Image, **kw) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG", **kw)
    return buf.getvalue()


def refused(call, kind=InputError):
    with pytest.raises(kind) as ei:
        call()
    return ei.value


# ----------------------------------------------------------------------------------------------
# images


def test_opening_refusals():
    e = refused(lambda: codecs.decode_image(b""), CodecError)
    assert (e.code, str(e)) == ("empty_payload", "empty image payload")
    e = refused(lambda: codecs.decode_image(b"GIF89a not accepted"), UnsupportedFormatError)
    assert str(e) == "bytes are not an image of an accepted format (JPEG, PNG, WEBP)"
    e = refused(lambda: codecs.decode_image(b"neither", formats=None), UnsupportedFormatError)
    assert str(e) == "bytes are not an image of an accepted format (any)"
    ok = png(Image.new("RGB", (10, 5)))
    assert codecs.decode_image(ok, max_pixels=50).shape == (5, 10, 3)  # exactly the limit
    e = refused(lambda: codecs.decode_image(ok, max_pixels=49), TooLargeError)
    assert str(e) == "image is 10x5 = 50 pixels, above the limit of 49"
    bomb = bytearray(ok)
    bomb[16:24] = struct.pack(">II", 40000, 40000)  # the header says 1.6 Gpx: PIL's own bomb check
    bomb[29:33] = struct.pack(">I", __import__("zlib").crc32(bytes(bomb[12:29])))
    e = refused(lambda: codecs.decode_image(bytes(bomb), max_pixels=10 ** 10), TooLargeError)
    assert str(e).startswith("image rejected as a decompression bomb: ")
    j = codecs.encode_jpeg(np.random.default_rng(0).integers(0, 255, (40, 60, 3), dtype=np.uint8))
    e = refused(lambda: codecs.decode_image(j[: len(j) * 7 // 10]), CodecError)  # the header reads, the pixels do not
    assert e.code == "decode_error" and str(e) == "cannot decode image: corrupt or truncated JPEG data: Premature end " \
        "of JPEG file"  # libjpeg-turbo's own words (simplejpeg's strict decoding)
    flat = codecs.encode_jpeg(np.zeros((40, 60, 3), np.uint8))
    e = refused(lambda: codecs.decode_image(flat[: len(flat) // 2]), CodecError)  # not even the header
    assert e.code == "decode_error" and str(e).startswith("cannot read image: ")


def test_every_image_mode_becomes_8_bit_rgb():
    grey = np.array([[0, 128, 255]], np.uint8)
    got = codecs.decode_image(png(Image.fromarray(grey)))
    np.testing.assert_array_equal(got, np.repeat(grey[..., None], 3, axis=2))
    deep = np.array([[0, 32768, 65535]], np.uint16)
    img16 = Image.fromarray(deep)
    assert img16.mode.startswith("I;16")
    np.testing.assert_array_equal(codecs.pil_to_rgb_array(img16)[..., 0], [[0, 128, 255]])  # /65535 * 255, rounded
    small_i = Image.fromarray(np.array([[0, 100, 255]], np.int32))
    assert small_i.mode == "I"
    np.testing.assert_array_equal(codecs.pil_to_rgb_array(small_i)[..., 0], [[0, 100, 255]])  # fits 8 bits: as is
    big_i = Image.fromarray(np.array([[0, 256, 65535]], np.int32))
    np.testing.assert_array_equal(codecs.pil_to_rgb_array(big_i)[..., 0], [[0, 1, 255]])  # else over 16 bits
    f = Image.fromarray(np.array([[2.0, 3.0, 4.0, np.nan]], np.float32))
    assert f.mode == "F"
    np.testing.assert_array_equal(codecs.pil_to_rgb_array(f)[..., 0], [[128, 191, 255, 0]])  # min..max, NaN as 0
    flat = Image.fromarray(np.full((1, 2), 0.5, np.float32))
    np.testing.assert_array_equal(codecs.pil_to_rgb_array(flat)[..., 0], [[128, 128]])  # 0..max when constant
    rgba = np.array([[[10, 20, 30, 0], [40, 50, 60, 255]]], np.uint8)
    np.testing.assert_array_equal(codecs.decode_image(png(Image.fromarray(rgba, "RGBA"))), rgba[..., :3])
    la = Image.fromarray(np.array([[[7, 0], [9, 255]]], np.uint8), "LA")
    np.testing.assert_array_equal(codecs.pil_to_rgb_array(la), [[[7, 7, 7], [9, 9, 9]]])
    pal = Image.fromarray(np.array([[0, 1]], np.uint8), "P")
    pal.putpalette([255, 0, 0, 0, 0, 255])
    np.testing.assert_array_equal(codecs.pil_to_rgb_array(pal), [[[255, 0, 0], [0, 0, 255]]])
    pal.info["transparency"] = 0
    np.testing.assert_array_equal(codecs.pil_to_rgb_array(pal), [[[255, 0, 0], [0, 0, 255]]])  # alpha dropped
    cmyk = Image.new("CMYK", (1, 1), (0, 0, 0, 0))
    np.testing.assert_array_equal(codecs.pil_to_rgb_array(cmyk), [[[255, 255, 255]]])
    out = codecs.pil_to_rgb_array(Image.new("RGB", (3, 2), (1, 2, 3)))
    assert out.dtype == np.uint8 and out.flags["C_CONTIGUOUS"] and out.shape == (2, 3, 3)


def jpeg(w: int, h: int, exif_orientation: int | None = None) -> bytes:
    yy, xx = np.mgrid[0:h, 0:w]
    arr = np.stack([xx * 255 // w, yy * 255 // h, np.full_like(xx, 90)], -1).astype(np.uint8)
    buf = io.BytesIO()
    kw = {}
    if exif_orientation:
        ex = Image.Exif()
        ex[0x0112] = exif_orientation
        kw["exif"] = ex
    Image.fromarray(arr).save(buf, format="JPEG", quality=95, **kw)
    return buf.getvalue()


def test_a_jpeg_decodes_at_a_reduced_scale_but_never_below_what_is_asked():
    data = jpeg(320, 240)
    rgb, full = codecs.decode_image_at_least(data, lambda h, w: (h // 4, w // 4))
    assert full == (240, 320) and rgb.shape == (60, 80, 3)  # libjpeg's 1/4
    rgb, full = codecs.decode_image_at_least(data, lambda h, w: (h // 3, w // 3))
    assert rgb.shape == (120, 160, 3) and full == (240, 320)  # 1/3 is not a libjpeg scale: 1/2 is the next
    rgb, full = codecs.decode_image_at_least(data, lambda h, w: (h, w))
    assert rgb.shape == (240, 320, 3) and full == (240, 320)  # no smaller size asked: full
    whole = codecs.decode_image(data)
    assert np.abs(codecs.decode_image_at_least(data, lambda h, w: (h, w))[0].astype(int) - whole).max() == 0
    turned = jpeg(320, 240, exif_orientation=6)
    rgb, full = codecs.decode_image_at_least(turned, lambda h, w: (h // 4, w // 4))
    assert rgb.shape == (320, 240, 3) and full == (320, 240)  # EXIF-rotated: decoded in full, then turned
    p = png(Image.new("RGB", (64, 48)))
    rgb, full = codecs.decode_image_at_least(p, lambda h, w: (h // 8, w // 8))
    assert rgb.shape == (48, 64, 3) and full == (48, 64)  # not a JPEG: full size
    with pytest.raises(CodecError):
        codecs.decode_image_at_least(data[:300], lambda h, w: (h // 2, w // 2))


def test_encoders_of_images():
    rgb = np.random.default_rng(0).integers(0, 255, (6, 7, 3), dtype=np.uint8)
    p = codecs.encode_png_rgb(rgb)
    assert p.startswith(codecs.PNG_MAGIC) and (np.asarray(Image.open(io.BytesIO(p))) == rgb).all()
    j = codecs.encode_jpeg(rgb, quality=100)
    assert j[:3] == b"\xff\xd8\xff" and Image.open(io.BytesIO(j)).size == (7, 6)
    assert len(codecs.encode_jpeg(rgb, quality=10)) < len(j)


# ----------------------------------------------------------------------------------------------
# depth as integer units


def test_depth_to_units_and_back():
    d = np.array([[1.2344, 1.2346, 0.0004, 0.0015, 65.535, 65.536, -1.0, np.nan, np.inf, 0.0]], np.float32)
    units = codecs.depth_to_units(d)
    assert units.dtype == np.uint16
    assert units.tolist() == [[1234, 1235, 0, 2, 65535, 0, 0, 0, 0, 0]]  # 0 = invalid or out of 16 bits
    assert codecs.depth_to_units(np.array([[1.0]]), 5000.0).tolist() == [[5000]]
    e = refused(lambda: codecs.depth_to_units(np.ones(3)))
    assert str(e) == "depth must be 2-D [H, W], got shape (3,)"
    for enc, dec in ((codecs.encode_depth_png16, codecs.decode_depth_png16),
                     (codecs.encode_depth_u16zst, codecs.decode_depth_u16zst)):
        back = dec(enc(d))
        assert back.dtype == np.float32
        np.testing.assert_allclose(back[0, [0, 1, 3, 4]], [1.234, 1.235, 0.002, 65.535], rtol=1e-6)
        assert np.isnan(back[0, [2, 5, 6, 7, 8, 9]]).all()
        np.testing.assert_allclose(dec(enc(d, 5000.0), 5000.0)[0, 0], 1.2344, atol=1e-4)


def test_unit_decoding_refusals():
    units = codecs.encode_depth_png16(np.ones((2, 2)))
    e = refused(lambda: codecs.decode_depth_png16(b"not a png"), UnsupportedFormatError)
    assert str(e) == "depth PNG payload does not start with the PNG signature"
    for bad in (0.0, -5.0, float("inf"), float("nan")):
        assert str(refused(lambda: codecs.decode_depth_png16(units, bad))) == f"depth_scale must be a positive " \
                                                                                f"number, got {bad}"
    e = refused(lambda: codecs.decode_depth_png16(units, 1e-300))
    assert (e.code, str(e)) == ("bad_depth", "depth_scale 1e-300 turns the readings into infinite metres: wrong "
                                             "depth_scale?")
    tiny = codecs.decode_depth_png16(units, 1e39)  # beyond float32's range: divided in float64, then narrowed
    assert tiny.dtype == np.float32 and (tiny == np.float32(1000.0 / 1e39)).all()
    e = refused(lambda: codecs.decode_depth_png16(png(Image.new("RGB", (2, 2)))), CodecError)
    assert (e.code, str(e)) == ("bad_depth", "depth PNG must be single-channel 16-bit (or 8-bit), got mode RGB")
    e = refused(lambda: codecs.decode_depth_u16zst(codecs.encode_npy(np.ones((2, 2), np.float32))), CodecError)
    assert (e.code, str(e)) == ("bad_depth", "depth array must be uint8 or uint16 units, got dtype float32")
    e = refused(lambda: codecs.decode_depth_u16zst(codecs.encode_npy(np.ones((2, 2), np.uint32))), CodecError)
    assert str(e) == "depth array must be uint8 or uint16 units, got dtype uint32"
    e = refused(lambda: codecs.decode_depth_u16zst(codecs.encode_depth_u16zst(np.ones((2, 3))), shape=(3, 2)))
    assert e.code == "shape_mismatch"


def test_eight_bit_depth_pngs_are_units_too():
    units = np.array([[0, 7, 255]], np.uint8)
    np.testing.assert_allclose(codecs.decode_depth_png16(png(Image.fromarray(units)), 10.0), [[np.nan, 0.7, 25.5]],
                               rtol=1e-6)


def test_the_png_path_without_imagecodecs_gives_the_same(monkeypatch):
    units = np.array([[0, 1, 1000, 65535]], np.uint16)
    with_ic = codecs.encode_units_png16(units)
    monkeypatch.setattr(codecs, "imagecodecs", None)
    without = codecs.encode_units_png16(units)
    assert without.startswith(codecs.PNG_MAGIC)
    for data in (with_ic, without):
        np.testing.assert_array_equal(codecs.decode_depth_png16(data, 1.0), [[np.nan, 1, 1000, 65535]])
    e = refused(lambda: codecs.encode_units_jxl(units), UnsupportedFormatError)
    assert str(e) == "JPEG XL needs the 'imagecodecs' package (pip install 'silica[codecs]')"


# ----------------------------------------------------------------------------------------------
# JPEG XL


@pytest.mark.parametrize("h,w", [(77, 123), (64, 64), (90, 160), (100, 120), (60, 80), (40, 60), (80, 100),
                                 (30, 60), (1, 1), (600, 5), (9000, 2), (2, 9000), (16, 24)])
def test_jpeg_xl_size_is_read_from_the_header(h, w):
    units = (np.arange(h * w, dtype=np.uint32).reshape(h, w) % 65536).astype(np.uint16)
    data = codecs.encode_units_jxl(units)
    assert codecs._jxl_size(data) == (w, h)
    np.testing.assert_array_equal(codecs.decode_units_jxl(data), units)
    assert str(refused(lambda: codecs.decode_units_jxl(data, max_pixels=h * w - 1), TooLargeError)) == \
        f"JPEG XL is {w}x{h} = {h * w} pixels, above the limit of {h * w - 1}"
    assert codecs.decode_units_jxl(data, max_pixels=h * w).shape == (h, w)


def box(kind: bytes, payload: bytes, *, wide: bool = False) -> bytes:
    if wide:
        return struct.pack(">I", 1) + kind + struct.pack(">Q", 16 + len(payload)) + payload
    return struct.pack(">I", 8 + len(payload)) + kind + payload


def codestream(container: bytes) -> bytes:
    """The bare codestream inside the ISO container imagecodecs writes (its jxlc box)."""
    pos = 0
    while True:
        size, kind = int.from_bytes(container[pos:pos + 4], "big"), container[pos + 4:pos + 8]
        if kind == b"jxlc":
            return container[pos + 8:pos + size]
        pos += size


def test_jpeg_xl_size_from_the_iso_container():
    units = np.arange(35 * 21, dtype=np.uint16).reshape(35, 21)
    written = codecs.encode_units_jxl(units)
    code = codestream(written)
    assert code.startswith(codecs.JXL_MAGICS[0]) and codecs._jxl_size(code) == (21, 35)  # a bare codestream
    sig = codecs.JXL_MAGICS[1]
    ftyp = box(b"ftyp", b"jxl \x00\x00\x00\x00jxl ")
    for data in (written, sig + ftyp + box(b"jxlc", code),
                 sig + ftyp + box(b"jxll", b"\x05") + box(b"jxlc", code, wide=True),
                 sig + ftyp + box(b"jxlp", b"\x00\x00\x00\x00" + code[:40]) + box(b"jxlp", b"\x80\x00\x00\x01" +
                                                                               code[40:])):
        assert codecs._jxl_size(data) == (21, 35)
    e = refused(lambda: codecs._jxl_size(sig + ftyp + struct.pack(">I", 0) + b"free"), CodecError)
    assert str(e) == "the JPEG XL container has no codestream box"
    assert str(refused(lambda: codecs._jxl_size(sig + ftyp), CodecError)) == "the JPEG XL container has no " \
                                                                             "codestream box"
    e = refused(lambda: codecs._jxl_size(sig + box(b"jxlc", b"\x00" * 20)), CodecError)
    assert str(e) == "cannot read the JPEG XL header: no codestream signature"
    assert str(refused(lambda: codecs._jxl_size(b"\xff\x0a\x00"), CodecError)) == \
        "cannot read the JPEG XL header: no codestream signature"


def test_jpeg_xl_depth_and_its_refusals():
    d = np.array([[1.25, 0.0, 2.0]], np.float32)
    data = codecs.encode_depth_jxl(d)
    np.testing.assert_allclose(codecs.decode_depth_jxl(data), [[1.25, np.nan, 2.0]])
    np.testing.assert_allclose(codecs.decode_depth_jxl(codecs.encode_depth_jxl(d, 5000.0), 5000.0)[0, 0], 1.25)
    assert str(refused(lambda: codecs.decode_depth_jxl(data, 0.0))) == "depth_scale must be a positive number, got 0.0"
    e = refused(lambda: codecs.decode_units_jxl(b"\x89PNG not jxl"), UnsupportedFormatError)
    assert str(e) == "JPEG XL payload does not start with a JPEG XL signature"
    rgb = ic.jpegxl_encode(np.zeros((4, 5, 3), np.uint8), lossless=True)
    e = refused(lambda: codecs.decode_units_jxl(rgb), CodecError)
    assert (e.code, str(e)) == ("bad_depth", "a JPEG XL of units must be single-channel integers of at most 16 bits, "
                                             "got 3+0 channels of 8-bit integer samples")  # from libjxl's header
    e = refused(lambda: codecs.decode_units_jxl(data[:-3]), CodecError)
    assert str(e).startswith("cannot decode depth JPEG XL: ")


# ----------------------------------------------------------------------------------------------
# masks and probabilities


def test_masks_as_pngs():
    m = np.array([[True, False, True]])
    data = codecs.encode_mask_png1(m)
    assert Image.open(io.BytesIO(data)).mode == "1"
    np.testing.assert_array_equal(codecs.decode_mask_png(data), m)
    grey = png(Image.fromarray(np.array([[0, 1, 255]], np.uint8)))
    np.testing.assert_array_equal(codecs.decode_mask_png(grey), [[False, True, True]])  # non-zero is glass
    rgb = png(Image.fromarray(np.array([[[0, 0, 0], [0, 9, 0]]], np.uint8)))
    np.testing.assert_array_equal(codecs.decode_mask_png(rgb), [[False, True]])
    assert str(refused(lambda: codecs.encode_mask_png1(np.zeros(3)))) == "mask must be 2-D [H, W], got shape (3,)"
    assert refused(lambda: codecs.decode_mask_png(codecs.encode_jpeg(np.zeros((2, 2, 3)))), UnsupportedFormatError)


def test_probabilities_as_pngs():
    p = np.array([[-0.5, 0.0, 0.5, 1.0, 2.0, np.nan]], np.float32)
    data = codecs.encode_prob_png8(p)
    q = np.asarray(Image.open(io.BytesIO(data)))
    assert q.dtype == np.uint8 and q.tolist() == [[0, 0, 128, 255, 255, 0]]
    np.testing.assert_allclose(codecs.decode_prob_png8(data), q / 255.0)
    assert str(refused(lambda: codecs.encode_prob_png8(np.zeros((1, 2, 3))))) == \
        "probability map must be 2-D [H, W], got shape (1, 2, 3)"
    e = refused(lambda: codecs.decode_prob_png8(png(Image.new("RGB", (2, 2)))), CodecError)
    assert str(e) == "probability PNG must be 8-bit greyscale, got mode RGB"


# ----------------------------------------------------------------------------------------------
# COCO RLE


def test_rle_against_pycocotools():
    from pycocotools import mask as mask_utils

    rng = np.random.default_rng(5)
    for shape in ((7, 9), (1, 1), (3, 40), (0, 4)):
        for m in (rng.random(shape) > 0.5, np.ones(shape, bool), np.zeros(shape, bool)):
            ours = codecs.encode_mask_rle(m)
            assert ours["size"] == list(shape)
            if m.size:
                ref = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
                assert ours["counts"] == ref["counts"].decode("ascii")
                np.testing.assert_array_equal(mask_utils.decode({"size": list(shape), "counts": ours["counts"]}), m)
            np.testing.assert_array_equal(codecs.decode_mask_rle(ours), m)
            listed = codecs.encode_mask_rle(m, compressed=False)
            assert isinstance(listed["counts"], list) and sum(listed["counts"]) == m.size
            np.testing.assert_array_equal(codecs.decode_mask_rle(listed), m)
            np.testing.assert_array_equal(codecs.decode_mask_rle({**ours, "counts": ours["counts"].encode()}), m)
    long_runs = np.zeros((200, 300), bool)
    long_runs[50:, 100:] = True  # runs in the thousands: several 5-bit groups, negative deltas
    assert codecs.encode_mask_rle(long_runs)["counts"] == mask_utils.encode(
        np.asfortranarray(long_runs.astype(np.uint8)))["counts"].decode()
    np.testing.assert_array_equal(codecs.decode_mask_rle(codecs.encode_mask_rle(long_runs)), long_runs)
    assert codecs.encode_mask_rle(np.array([[True, True]]), compressed=False)["counts"] == [0, 2]  # zeros first


def test_rle_refusals():
    assert str(refused(lambda: codecs.encode_mask_rle(np.zeros(4)))) == "mask must be 2-D [H, W], got shape (4,)"
    for bad in ({"counts": "0"}, {"size": [2], "counts": "0"}, {"size": [1, 1]}, "not a mapping"):
        assert str(refused(lambda: codecs.decode_mask_rle(bad), CodecError)) == \
            "RLE must be a mapping with 'size': [h, w] and 'counts'"
    assert str(refused(lambda: codecs.decode_mask_rle({"size": [-1, 2], "counts": []}), CodecError)) == \
        "RLE size must be non-negative"
    assert str(refused(lambda: codecs.decode_mask_rle({"size": [2, 2], "counts": [1, 2]}), CodecError)) == \
        "RLE counts sum to 3, expected 4"
    assert str(refused(lambda: codecs.decode_mask_rle({"size": [1, 2], "counts": [3, -1]}), CodecError)) == \
        "RLE counts sum to 2, expected 2"  # a negative run is refused even when the sum matches
    assert str(refused(lambda: codecs.decode_mask_rle({"size": [1, 2], "counts": "\x7f"}), CodecError)) == \
        "RLE counts string has a character outside pycocotools' alphabet"
    assert str(refused(lambda: codecs.decode_mask_rle({"size": [1, 2], "counts": "/"}), CodecError)) == \
        "RLE counts string has a character outside pycocotools' alphabet"
    assert str(refused(lambda: codecs.decode_mask_rle({"size": [1, 2], "counts": "P"}), CodecError)) == \
        "truncated RLE counts string"  # a continued group with nothing after it


# ----------------------------------------------------------------------------------------------
# .npy


def npy(arr, version=None) -> bytes:
    buf = io.BytesIO()
    if version is None:
        np.save(buf, arr)
    else:
        np.lib.format.write_array(buf, arr, version=version)
    return buf.getvalue()


def test_npy_encoding():
    a = np.arange(6, dtype=">i4").reshape(2, 3)
    raw = codecs.encode_npy(a, compress=False)
    assert raw.startswith(codecs.NPY_MAGIC)
    back = np.load(io.BytesIO(raw))
    assert back.dtype == np.dtype("<i4") and (back == a).all()  # little-endian on the wire
    assert np.load(io.BytesIO(codecs.encode_npy(a, dtype="float16", compress=False))).dtype == np.dtype("<f2")
    z = codecs.encode_npy(a)
    assert z.startswith(codecs.ZSTD_MAGIC) and (codecs.decode_npy(z) == a).all()
    assert (codecs.decode_npy(codecs.encode_npy(a, level=19)) == a).all()
    assert str(refused(lambda: codecs.encode_npy(np.array([{}], dtype=object)))) == "object arrays cannot be encoded"
    f = np.asfortranarray(np.arange(6.0).reshape(2, 3))
    got = codecs.decode_npy(npy(f))
    assert (got == f).all() and got.flags["WRITEABLE"]


def test_npy_refusals():
    good = npy(np.zeros((2, 2), np.float32))
    assert str(refused(lambda: codecs.decode_npy(b"\x93NUMP"), UnsupportedFormatError)) == \
        "payload is not .npy bytes (bad magic)"
    assert str(refused(lambda: codecs.decode_npy(b"PK\x03\x04 a zip"), UnsupportedFormatError)) == \
        "payload is not .npy bytes (bad magic)"
    assert str(refused(lambda: codecs.decode_npy(good[:6] + b"\x03\x00" + good[8:]), CodecError)) == \
        "unsupported .npy format version 3.0"
    v2 = npy(np.ones((2, 2), np.float32), version=(2, 0))
    assert (codecs.decode_npy(v2) == 1).all()
    assert str(refused(lambda: codecs.decode_npy(good[:9]), CodecError)) == "cannot read .npy payload: bad header length"
    long = good[:8] + struct.pack("<H", 0xFFFF) + good[10:]
    assert str(refused(lambda: codecs.decode_npy(v2[:8] + struct.pack("<I", 70000) + v2[12:]), CodecError)) == \
        "cannot read .npy payload: bad header length"
    assert str(refused(lambda: codecs.decode_npy(long), CodecError)) == \
        "cannot read .npy payload: the header is cut short"
    assert str(refused(lambda: codecs.decode_npy(good[:10] + b"{'nonsense'" + good[21:]), CodecError)).startswith(
        "cannot read .npy payload: ")
    e = refused(lambda: codecs.decode_npy(npy(np.array([1, 2], dtype=object))), CodecError)
    assert (e.code, str(e)) == ("pickle_refused", "pickled / object .npy payloads are refused")
    assert str(refused(lambda: codecs.decode_npy(good[:-1]), CodecError)) == (
        "cannot read .npy payload: the header says (2, 2) float32 but the payload is shorter")
    z = codecs.encode_npy(np.zeros((2, 2), np.float32))
    cut = __import__("zstandard").ZstdCompressor().compress(good[:-4])  # inflates to less than it declares
    assert str(refused(lambda: codecs.decode_npy(cut), CodecError)) == (
        "cannot read .npy payload: the header says (2, 2) float32 but the payload is shorter")
    assert str(refused(lambda: codecs.decode_npy(z[:12] + bytes(b ^ 0xFF for b in z[12:])), CodecError)).startswith(
        "cannot decompress zstd payload: ")
    e = refused(lambda: codecs.decode_npy(z, max_bytes=15), TooLargeError)
    assert str(e) == ".npy payload declares (2, 2) float32 = 16 bytes, above the limit of 15"
    assert codecs.decode_npy(z, max_bytes=16).shape == (2, 2)
    seen = []
    codecs.decode_npy(z, check_header=lambda shape, dtype: seen.append((shape, str(dtype))))
    assert seen == [((2, 2), "float32")]


def test_npy_depth():
    d = np.array([[1.5, 0.0, -2.0, np.nan, np.inf]], np.float64)
    out = codecs.decode_depth_npy(codecs.encode_npy(d))
    assert out.dtype == np.float32 and out[0, 0] == 1.5 and np.isnan(out[0, 1:]).all()
    np.testing.assert_array_equal(codecs.decode_depth_npy(codecs.encode_npy(d[..., None]))[0, 0], 1.5)  # [H, W, 1]
    mm = np.array([[1500, 0]], np.uint16)
    np.testing.assert_allclose(codecs.decode_depth_npy(codecs.encode_npy(mm)), [[1.5, np.nan]])  # integers: units
    np.testing.assert_allclose(codecs.decode_depth_npy(codecs.encode_npy(mm), scale=5000.0), [[0.3, np.nan]])
    e = refused(lambda: codecs.decode_depth_npy(codecs.encode_npy(np.array([[5, -1]], np.int16))), CodecError)
    assert (e.code, str(e)) == ("bad_depth", "integer depth has negative values (use 0 for invalid pixels)")
    e = refused(lambda: codecs.decode_depth_npy(codecs.encode_npy(np.ones((2, 2, 2)))), CodecError)
    assert (e.code, str(e)) == ("bad_depth", "depth array must be 2-D [H, W], got shape (2, 2, 2)")
    e = refused(lambda: codecs.decode_depth_npy(codecs.encode_npy(np.array([["a"]]))), CodecError)
    assert str(e) == "depth array must be numeric, got dtype <U1"
    e = refused(lambda: codecs.decode_depth_npy(codecs.encode_npy(np.ones((1, 2), np.complex128))), CodecError)
    assert str(e) == "depth array must be numeric, got dtype complex128"
    e = refused(lambda: codecs.decode_depth_npy(codecs.encode_npy(np.ones((1, 2), np.float64)), shape=(2, 1)))
    assert e.code == "shape_mismatch"
    sizes = []
    codecs.decode_depth_npy(codecs.encode_npy(np.ones((3, 4))), shape=sizes.append)
    assert sizes == [(3, 4)]  # a callable is given the header's (H, W)
    e = refused(lambda: codecs.decode_depth_npy(codecs.encode_npy(np.ones((1, 2), np.float128 if hasattr(
        np, "float128") else np.longdouble)), max_bytes=1 << 20), TooLargeError)
    assert "at most 8 are read" in str(e) or "bytes per pixel" in str(e)


# ----------------------------------------------------------------------------------------------
# edge cases the mutation run found untested (docs/testing.md)


def rounded_8_bit(v, top):
    """The documented rescale of pil_to_rgb_array, written out: v / top * 255, rounded half up, clipped."""
    return np.clip(np.floor(np.asarray(v, np.float64) / top * 255.0 + 0.5), 0, 255).astype(np.uint8)


def test_deep_and_integer_modes_are_rescaled_by_their_range():
    v = np.array([[0, 51529, 65535]], np.uint16)  # 51529: 65535 vs 65536 as the top rounds differently
    for mode, dt in (("I;16", "<u2"), ("I;16B", ">u2"), ("I;16L", "<u2")):
        got = codecs.pil_to_rgb_array(Image.frombytes(mode, (3, 1), v.astype(dt).tobytes()))
        assert got.shape == (1, 3, 3) and got.dtype == np.uint8
        np.testing.assert_array_equal(got, np.repeat(rounded_8_bit(v, 65535.0)[..., None], 3, axis=2))
    small16 = Image.frombytes("I;16", (3, 1), np.array([[0, 100, 200]], "<u2").tobytes())
    np.testing.assert_array_equal(codecs.pil_to_rgb_array(small16)[..., 0], [[0, 0, 1]])  # 16-bit: 65535 is white
    for vals, top in (([[0, 128, 256]], 65535.0), ([[0, 128, 255]], 255.0), ([[-5, 100000, 70000]], 65535.0)):
        got = codecs.pil_to_rgb_array(Image.fromarray(np.array(vals, np.int32)))
        assert got.shape == (1, 3, 3)
        np.testing.assert_array_equal(got[..., 0], rounded_8_bit(vals, top))  # negatives 0, beyond 16 bits 255
    f = Image.fromarray(np.array([[-2.0, 0.0, 2.0]], np.float32))  # min..max when below 0
    got = codecs.pil_to_rgb_array(f)
    assert got.shape == (1, 3, 3)
    np.testing.assert_array_equal(got[..., 0], [[0, 128, 255]])
    thin = codecs.decode_image(png(Image.fromarray(np.array([[9], [7]], np.uint8))))  # one pixel wide
    np.testing.assert_array_equal(thin[..., 0], [[9], [7]])


def test_a_palette_image_with_transparency_converts_without_warnings():
    import warnings

    pal = Image.fromarray(np.array([[0, 1]], np.uint8), "P")
    pal.putpalette([255, 0, 0, 0, 0, 255])
    pal.info["transparency"] = b"\x00\xff"  # per-entry alpha: Pillow warns when this goes straight to RGB
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(codecs.pil_to_rgb_array(pal), [[[255, 0, 0], [0, 0, 255]]])
        d = np.array([[np.nan, np.inf, -np.inf, -1.0, 0.0, 65.536, 1e30, 1.0]])
        assert codecs.depth_to_units(d).tolist() == [[0, 0, 0, 0, 0, 0, 0, 1000]]  # no cast warnings either


def test_reduced_decoding_of_grey_jpegs_and_what_it_refuses():
    grey = (np.arange(240 * 320) % 251).astype(np.uint8).reshape(240, 320)
    buf = io.BytesIO()
    Image.fromarray(grey).save(buf, format="JPEG", quality=95)
    rgb, full = codecs.decode_image_at_least(buf.getvalue(), lambda h, w: (h // 4, w // 4))
    assert rgb.shape == (60, 80, 3) and full == (240, 320)  # greyscale JPEGs are drafted too
    bmp = io.BytesIO()
    Image.new("RGB", (8, 8)).save(bmp, format="BMP")
    e = refused(lambda: codecs.decode_image_at_least(bmp.getvalue(), lambda h, w: (h, w)), UnsupportedFormatError)
    assert str(e) == "bytes are not an image of an accepted format (JPEG, PNG, WEBP)"
    data = jpeg(320, 240)
    e = refused(lambda: codecs.decode_image_at_least(data[: len(data) * 7 // 10], lambda h, w: (h // 2, w // 2)),
                CodecError)
    assert str(e).startswith("cannot decode image: ")


def test_image_encoders_take_any_integer_array():
    rgb = np.random.default_rng(1).integers(0, 255, (4, 5, 3))  # int64
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(codecs.encode_png_rgb(rgb)))), rgb)
    assert codecs.encode_jpeg(rgb) == codecs.encode_jpeg(rgb.astype(np.uint8), quality=90)  # the default quality
    units = np.array([[0, 1, 65535]], np.int64)
    np.testing.assert_array_equal(codecs.decode_depth_png16(codecs.encode_units_png16(units), 1.0), [[np.nan, 1, 65535]])


def test_the_png_path_without_imagecodecs_takes_any_integer_array(monkeypatch):
    monkeypatch.setattr(codecs, "imagecodecs", None)
    units = np.array([[0, 7, 60000]], np.int32)
    np.testing.assert_array_equal(codecs.decode_depth_png16(codecs.encode_units_png16(units), 1.0), [[np.nan, 7, 60000]])
    e = refused(lambda: codecs.decode_units_jxl(codecs.JXL_MAGICS[0] + b"\x00" * 10), UnsupportedFormatError)
    assert str(e) == "JPEG XL needs the 'imagecodecs' package (pip install 'silica[codecs]')"


def test_depth_png_refusals_of_libpng():
    buf = io.BytesIO()
    Image.fromarray(np.array([[0, 5, 9]], np.uint16)).save(buf, format="PNG", transparency=5)
    e = refused(lambda: codecs.decode_depth_png16(buf.getvalue()), CodecError)  # libpng adds the alpha channel
    assert (e.code, str(e)) == ("bad_depth", "depth PNG must be single-channel, got shape (1, 3, 2)")
    p = codecs.encode_units_png16(np.random.default_rng(1).integers(0, 65535, (64, 64)))
    e = refused(lambda: codecs.decode_depth_png16(p[: len(p) // 2]), CodecError)
    assert str(e).startswith("cannot decode depth PNG: ")


def test_the_scale_is_checked_before_the_payload():
    for bad in (0.0, -1.0):
        for call in (lambda: codecs.decode_depth_png16(codecs.PNG_MAGIC + b"junk", bad),
                     lambda: codecs.decode_depth_jxl(codecs.JXL_MAGICS[0] + b"junk", bad)):
            assert str(refused(call)) == f"depth_scale must be a positive number, got {bad}"
    if ic is not None:
        np.testing.assert_allclose(codecs.decode_depth_jxl(codecs.encode_depth_jxl(np.full((1, 2), 4.0), 0.5), 0.5),
                                   [[4.0, 4.0]])  # below 1 unit per metre is a scale too


def test_integer_units_of_every_container():
    z = codecs.encode_depth_u16zst(np.array([[1.5, 0.0]]))
    assert z.startswith(codecs.ZSTD_MAGIC)  # the wire format is compressed
    for bad in (0.0, -2.0, float("inf"), float("nan")):
        assert str(refused(lambda: codecs.decode_depth_u16zst(z, bad))) == f"depth_scale must be a positive number, " \
                                                                            f"got {bad}"
        assert str(refused(lambda: codecs.decode_depth_npy(codecs.encode_npy(np.array([[1]], np.uint16)), scale=bad))) \
            == f"depth_scale must be a positive number, got {bad}"
    column = codecs.decode_depth_u16zst(codecs.encode_npy(np.array([[[1000]], [[0]]], np.uint16)))
    assert column.shape == (2, 1) and column[0, 0] == 1.0 and np.isnan(column[1, 0])  # [H, W, 1] is [H, W]
    assert str(refused(lambda: codecs.decode_depth_u16zst(z, max_bytes=3), TooLargeError)) == \
        ".npy payload declares (1, 2) uint16 = 4 bytes, above the limit of 3"
    assert codecs.decode_depth_u16zst(codecs.encode_npy(np.zeros((0, 3), np.uint16))).shape == (0, 3)
    zeros = codecs.decode_depth_u16zst(codecs.encode_npy(np.zeros((1, 2), np.uint16)), 1e-300)
    assert np.isnan(zeros).all()  # nothing to overflow: all invalid
    fmax = float(np.finfo(np.float32).max)
    edge = codecs.decode_depth_u16zst(codecs.encode_npy(np.array([[65535]], np.uint16)), 65535 / fmax)
    assert np.isfinite(edge).all() and edge[0, 0] == pytest.approx(fmax, rel=1e-6)  # exactly the largest float32
    ints = codecs.decode_depth_npy(codecs.encode_npy(np.array([[0, 1500]], np.int32)))
    assert np.isnan(ints[0, 0]) and ints[0, 1] == 1.5  # signed units with 0 = invalid are fine
    assert codecs.decode_depth_npy(codecs.encode_npy(np.zeros((0, 3), np.int16))).shape == (0, 3)
    sizes = []
    codecs.decode_depth_npy(codecs.encode_npy(np.ones((3, 4, 1))), shape=sizes.append)
    assert sizes == [(3, 4)]  # the callable sees (H, W) of an [H, W, 1] array too


def jxl_header(w: int, h: int, *, div8: bool = False, ratio: int = 0) -> bytes:
    """A bare JPEG XL codestream's signature and SizeHeader (ISO/IEC 18181-1 D.2), packed from bit 0 on."""
    fields = []

    def u32(v):
        sel = next(i for i, n in enumerate((9, 13, 18, 30)) if v - 1 < 1 << n)
        fields.extend([(sel, 2), (v - 1, (9, 13, 18, 30)[sel])])

    fields.append((int(div8), 1))
    fields.append((h // 8 - 1, 5)) if div8 else u32(h)
    fields.append((ratio, 3))
    if not ratio:
        fields.append((w // 8 - 1, 5)) if div8 else u32(w)
    bits, pos = 0, 0
    for v, n in fields:
        bits |= v << pos
        pos += n
    return codecs.JXL_MAGICS[0] + bits.to_bytes(6 if pos <= 48 else 12, "little")


def test_jpeg_xl_size_headers_written_by_hand():
    assert len(jxl_header(5, 3)) == 8 and codecs._jxl_size(jxl_header(5, 3)) == (5, 3)  # the shortest header
    assert codecs._jxl_size(jxl_header(40, 16, div8=True)) == (40, 16)
    assert codecs._jxl_size(jxl_header(0, 16, div8=True, ratio=7)) == (32, 16)  # 2:1
    assert codecs._jxl_size(jxl_header(0, 30, ratio=2)) == (36, 30)  # 12:10
    assert codecs._jxl_size(jxl_header(5, 300_000)) == (5, 300_000)  # a 30-bit height
    assert codecs._jxl_size(jxl_header(300_000, 7)) == (300_000, 7)
    assert codecs._jxl_size(jxl_header(8192, 3)) == (8192, 3) and codecs._jxl_size(jxl_header(8193, 3)) == (8193, 3)


def test_jpeg_xl_container_boxes_by_hand():
    sig, code = codecs.JXL_MAGICS[1], jxl_header(21, 35)
    for data in (sig + box(b"jxlc", code),  # shorter than the 64 bytes read of a codestream
                 sig + box(b"jxlp", b"\x80\x00\x00\x00" + code),
                 sig + box(b"free", b"xyz", wide=True) + box(b"jxlc", code),  # a 64-bit size to skip
                 sig + box(b"free", b"") + box(b"jxlc", code)):  # an empty box to skip
        assert codecs._jxl_size(data) == (21, 35)
    e = refused(lambda: codecs._jxl_size(sig + box(b"jxlc", b"")), CodecError)  # the last box, empty
    assert str(e) == "cannot read the JPEG XL header: no codestream signature"


def test_jpeg_xl_whose_pixels_disagree_with_its_header(monkeypatch):
    data = codecs.encode_units_jxl(np.zeros((3, 5), np.uint16))
    real = ic.jpegxl_decode
    monkeypatch.setattr(codecs, "imagecodecs", type("Fake", (), {"jpegxl_decode": staticmethod(
        lambda d, index=None: real(d, index).T.copy())}))
    e = refused(lambda: codecs.decode_units_jxl(data), CodecError)
    assert str(e) == "the JPEG XL header says 5x3 but 3x5 was decoded"


class Trickle(io.RawIOBase):
    """A stream that returns one byte per read."""

    def __init__(self, data: bytes):
        self.data = data

    def read(self, n=-1):  # noqa: ARG002 - one byte whatever is asked
        out, self.data = self.data[:1], self.data[1:]
        return out


class Dribble(Trickle):
    """A stream that returns at most three bytes per read, never more than asked."""

    def read(self, n=-1):
        out, self.data = self.data[:min(n, 3)], self.data[min(n, 3):]
        return out


def test_short_reads_are_joined():
    assert codecs._read_full(Trickle(b"abcdef"), 4) == b"abcd"
    assert codecs._read_full(Dribble(b"abcdefgh"), 5) == b"abcde"
    assert codecs._read_full(Trickle(b"ab"), 4) == b"ab"
    assert codecs._read_full(io.BytesIO(b"abcdef"), 6) == b"abcdef"


def npy_header(descr: str, shape: tuple) -> bytes:
    """A version 1.0 .npy preamble and header, written out, with no data after it."""
    hdr = f"{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}"
    hdr += " " * (63 - 10 - len(hdr) % 64) + "\n"
    return codecs.NPY_MAGIC + b"\x01\x00" + struct.pack("<H", len(hdr)) + hdr.encode()


def test_npy_header_edges():
    v2 = npy(np.ones((2, 2), np.float32), version=(2, 0))
    assert str(refused(lambda: codecs.decode_npy(v2[:10]), CodecError)) == "cannot read .npy payload: bad header length"
    at_limit = v2[:8] + struct.pack("<I", 1 << 16) + v2[12:]
    assert str(refused(lambda: codecs.decode_npy(at_limit), CodecError)) == \
        "cannot read .npy payload: the header is cut short"  # 64 KiB of header is allowed, this one is short
    void = npy_header("|V0", (2,))
    assert str(refused(lambda: codecs.decode_npy(void), CodecError)) == \
        "cannot read .npy payload: itemsize cannot be zero in type"
    huge = npy_header("<f8", (99999, 99999))  # 80 GB declared, none sent, uncompressed: short, not too large
    assert str(refused(lambda: codecs.decode_npy(huge), CodecError)) == \
        "cannot read .npy payload: the header says (99999, 99999) float64 but the payload is shorter"
    cut = npy(np.zeros((2, 2), np.float32))[:-4]  # 12 of 16 bytes: short is said before too large
    assert str(refused(lambda: codecs.decode_npy(cut, max_bytes=15), CodecError)) == \
        "cannot read .npy payload: the header says (2, 2) float32 but the payload is shorter"


def test_rle_edges():
    assert codecs.encode_mask_rle(np.array([[1, 2, 0]]), compressed=False)["counts"] == [0, 2, 1]  # non-zero is True
    empty = codecs.decode_mask_rle({"size": [4, 0], "counts": [0]})
    assert empty.shape == (4, 0) and empty.dtype == bool
    m = codecs.decode_mask_rle({"size": [1, 3], "counts": [1.0, 2.0]})  # counts as JSON floats
    assert m.dtype == bool and m.tolist() == [[False, True, True]]
    assert codecs.decode_mask_rle(codecs.encode_mask_rle(np.eye(3, dtype=bool))).dtype == bool
    assert str(refused(lambda: codecs.decode_mask_rle({"size": [1, 2], "counts": "p"}), CodecError)) == \
        "RLE counts string has a character outside pycocotools' alphabet"  # 48 + 64: one past the last


def test_mask_and_probability_png_edges():
    pal = Image.fromarray(np.array([[0, 1, 2]], np.uint8), "P")
    pal.putpalette([255, 255, 255, 0, 0, 0, 9, 9, 9])  # index 0 is white, 1 is black
    np.testing.assert_array_equal(codecs.decode_mask_png(png(pal)), [[False, True, True]])  # the index counts
    m = codecs.encode_mask_png1(np.random.default_rng(1).random((64, 64)) > 0.5)
    assert str(refused(lambda: codecs.decode_mask_png(m[: len(m) // 2]), CodecError)).startswith(
        "cannot decode mask PNG: ")
    p = codecs.decode_prob_png8(codecs.encode_prob_png8(np.array([[0.0, 1.0]])))
    assert p.dtype == np.float32 and p.tolist() == [[0.0, 1.0]]
    grey_jpeg = io.BytesIO()
    Image.new("L", (4, 4)).save(grey_jpeg, format="JPEG")
    e = refused(lambda: codecs.decode_prob_png8(grey_jpeg.getvalue()), UnsupportedFormatError)
    assert str(e) == "bytes are not an image of an accepted format (PNG)"


# ----------------------------------------------------------------------------------------------
# what the mutation run (issue 17) showed no test pinned


def zlib_level(png_bytes: bytes) -> int:
    """FLEVEL of a PNG's zlib stream (RFC 1950: 0 = the fastest compressor, 1 = fast, 2 = default, 3 = best),
    read from the first IDAT chunk's header."""
    pos = 8
    while pos < len(png_bytes):
        n, kind = struct.unpack(">I4s", png_bytes[pos:pos + 8])
        if kind == b"IDAT":
            cmf, flg = png_bytes[pos + 8], png_bytes[pos + 9]
            assert cmf & 0x0F == 8 and (cmf * 256 + flg) % 31 == 0  # deflate, a valid header
            return flg >> 6
        pos += 12 + n
    raise AssertionError("no IDAT chunk")


def test_every_png_encoder_uses_the_fastest_zlib_level(monkeypatch):
    """PNGs are written at zlib level 1 (the slowest thing per frame even then: docs/benchmarks.md); a level
    left at its default (6) or raised costs CPU on every frame for a few per cent of size."""
    rng = np.random.default_rng(3)
    units = rng.integers(0, 4000, (40, 50)).astype(np.uint16)
    pngs = {"png16": codecs.encode_units_png16(units), "depth png16": codecs.encode_depth_png16(units / 1000.0),
            "rgb": codecs.encode_png_rgb(rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)),
            "mask": codecs.encode_mask_png1(rng.random((40, 50)) > 0.5),
            "prob": codecs.encode_prob_png8(rng.random((40, 50)))}
    monkeypatch.setattr(codecs, "imagecodecs", None)  # a client install: Pillow writes the 16-bit PNG
    pngs["png16 by Pillow"] = codecs.encode_units_png16(units)
    assert {k: zlib_level(v) for k, v in pngs.items()} == {k: 0 for k in pngs}
    # and the levels read back as written (zlib's own mapping, checked on both encoders)
    buf = io.BytesIO()
    Image.fromarray(units).save(buf, format="PNG", compress_level=6)
    assert zlib_level(buf.getvalue()) == 2


def test_u16_zst_is_zstd_level_1_of_the_units_npy():
    """``u16.zst`` is, byte for byte, zstd at level 1 of the little-endian uint16 ``.npy`` of the rounded
    millimetres (level 1: about 10x faster than PNG; the default level 3 is slower for little size)."""
    import zstandard

    d = np.array([[0.0015, np.nan, 1.2344, -1.0], [65.535, 65.536, 0.0004, 2.0]], np.float32)
    mm = np.array([[2, 0, 1234, 0], [65535, 0, 0, 2000]], "<u2")  # worked out: round(d * 1000), 0 = invalid
    raw = io.BytesIO()
    np.save(raw, mm, allow_pickle=False)
    assert codecs.encode_depth_u16zst(d) == zstandard.ZstdCompressor(level=1).compress(raw.getvalue())
    np.testing.assert_array_equal(codecs.decode_npy(codecs.encode_depth_u16zst(d)), mm)


def test_jxl16_is_lossless_at_effort_1():
    """JPEG XL depth is written losslessly at effort 1 (a few ms; libjxl's default effort 7 takes tens of
    ms per frame): the bytes are libjxl's at those settings, and every unit comes back."""
    rng = np.random.default_rng(4)
    units = rng.integers(0, 65535, (33, 47)).astype(np.uint16)
    assert codecs.encode_units_jxl(units) == ic.jpegxl_encode(units, lossless=True, effort=1)
    assert codecs.encode_units_jxl(units, effort=3) == ic.jpegxl_encode(units, lossless=True, effort=3)
    d = units.astype(np.float64) / 1000.0
    assert codecs.encode_depth_jxl(d) == ic.jpegxl_encode(units, lossless=True, effort=1)
    assert codecs.encode_depth_jxl(d, 500.0) == ic.jpegxl_encode(np.rint(d * 500).astype(np.uint16), lossless=True,
                                                                effort=1)
    np.testing.assert_array_equal(codecs.decode_units_jxl(codecs.encode_depth_jxl(d)), units)


def test_npy_never_pickles_even_inside_a_structured_dtype():
    rec = np.array([(1, "a")], dtype=[("n", "<i4"), ("o", object)])  # kind "V", an object field inside
    with pytest.raises(ValueError, match="allow_pickle=False"):
        codecs.encode_npy(rec)
    with pytest.raises(ValueError, match="allow_pickle=False"):
        codecs.encode_npy(rec, compress=False)


def test_an_rgb_png_is_only_written_from_three_channels():
    """encode_png_rgb writes an RGB PNG or nothing: a grey or RGBA array is refused, not written as an L or
    RGBA PNG that a reader would take for something else."""
    for shape in ((4, 5), (4, 5, 4)):
        with pytest.raises((ValueError, TypeError)):
            codecs.encode_png_rgb(np.zeros(shape, np.uint8))
    assert Image.open(io.BytesIO(codecs.encode_png_rgb(np.zeros((4, 5, 3), np.uint8)))).mode == "RGB"


def test_a_float64_probability_map_encodes_like_its_float32_copy():
    """The maps are float32 (the model's, the SDK's): a float64 map is quantised from its float32 value, so
    both give the same PNG (here 0.8686274010155344 * 255 = 221.4999... in float64, 221.5 in float32)."""
    p = np.array([[0.8686274010155344, 0.7666666612262355, 0.6843137426534533, 0.25]])
    assert codecs.encode_prob_png8(p) == codecs.encode_prob_png8(p.astype(np.float32))
    np.testing.assert_array_equal(codecs.decode_prob_png8(codecs.encode_prob_png8(p)) * 255,
                                  np.rint(p.astype(np.float32) * np.float32(255)))


def test_negative_and_float_pixels_are_scaled_exactly():
    """Mode I below 0 is black and above the 16-bit range white; mode F is scaled from [min(0, lo),
    max(1, hi)] in float64: 2.3823528 of [0, 3] is 202.99999 + 0.5 -> 202 (float32 arithmetic would give 203)."""
    from fractions import Fraction

    i = Image.fromarray(np.array([[-65535, -1000, -1, 70000]], np.int32), "I")
    np.testing.assert_array_equal(codecs.pil_to_rgb_array(i)[..., 0], [[0, 0, 0, 255]])
    v = np.float32(2.382352828979492)
    f = Image.fromarray(np.array([[0.0, 3.0, v]], np.float32), "F")
    want = math.floor(Fraction(float(v)) / 3 * 255 + Fraction(1, 2))
    assert want == 202
    np.testing.assert_array_equal(codecs.pil_to_rgb_array(f)[0, :, 0], [0, 255, want])


@pytest.mark.parametrize("h,w", [(64, 40), (8, 256), (256, 8), (40, 64), (136, 248)])
def test_jpeg_xl_sizes_in_eighths(h, w):
    """Both sides multiples of 8 up to 256 and no standard ratio: the header's short form for both."""
    units = (np.arange(h * w, dtype=np.uint32).reshape(h, w) % 65521).astype(np.uint16)
    data = codecs.encode_units_jxl(units)
    assert codecs._jxl_size(data) == (w, h)
    np.testing.assert_array_equal(codecs.decode_units_jxl(data), units)


def test_jpeg_xl_codestream_boxes_after_a_long_box():
    """A codestream box after other boxes (here 100 bytes of 'free') is read at its own offset, a jxlc's and
    a jxlp's (after its 4-byte index) alike; a 64-bit box size is all 8 bytes of it."""
    sig, code = codecs.JXL_MAGICS[1], jxl_header(21, 35)
    pad = box(b"free", b"\x00" * 100)
    for data in (sig + pad + box(b"jxlc", code), sig + pad + box(b"jxlp", b"\x80\x00\x00\x00" + code),
                 sig + pad + pad + box(b"jxlc", code, wide=True)):
        assert codecs._jxl_size(data) == (21, 35)
    # a 64-bit size whose top byte is set runs past the end: no codestream box, though one follows the
    # box's first 2**56 - 1 bytes' worth of size
    inner = box(b"jxlc", code)
    huge = struct.pack(">I", 1) + b"free" + struct.pack(">Q", (1 << 56) + 16) + inner
    e = refused(lambda: codecs._jxl_size(sig + huge), CodecError)
    assert str(e) == "the JPEG XL container has no codestream box"


def test_a_depth_of_the_wrong_size_is_told_in_two_dimensions():
    data = codecs.encode_npy(np.ones((4, 5, 1), np.float32))
    e = refused(lambda: codecs.decode_depth_npy(data, shape=(5, 4)))
    assert e.code == "shape_mismatch"
    assert str(e) == "depth is 5x4 but the image is 4x5; send depth registered to the image at the same size"


def test_a_broken_png_is_refused_as_not_a_png():
    """Bytes with the PNG signature that Pillow cannot open: the refusal names PNG as the accepted format."""
    broken = codecs.PNG_MAGIC + b"\x00\x00\x00\x0dIHDR" + b"\x00" * 17
    for decode in (codecs.decode_depth_png16, codecs.decode_mask_png, codecs.decode_prob_png8):
        e = refused(lambda: decode(broken), UnsupportedFormatError)  # noqa: B023 - called at once
        assert str(e) == "bytes are not an image of an accepted format (PNG)"


def test_a_short_size_header_ends_where_its_fields_end():
    """The SizeHeader's 5-bit width (both sides in eighths) is followed by other fields: a set bit right
    after it is not part of the width."""
    for w, h in ((40, 16), (8, 256), (256, 64)):
        bits = int.from_bytes(jxl_header(w, h, div8=True)[2:], "little") | 1 << 14  # div8 1 + 5 + ratio 3 + 5
        assert codecs._jxl_size(codecs.JXL_MAGICS[0] + bits.to_bytes(6, "little")) == (w, h)


def test_jxl16_depth_takes_its_effort():
    units = np.random.default_rng(5).integers(1, 9000, (21, 30)).astype(np.uint16)
    assert codecs.encode_depth_jxl(units / 1000.0, effort=3) == ic.jpegxl_encode(units, lossless=True, effort=3)


def test_integer_depth_can_stay_in_its_units():
    """``keep_units``: an 8/16-bit payload comes back as the very units with their scale (the service fuses
    on them); wider or signed integers and floats come back as metres as before."""
    from silica_protocol.maths.units import UnitDepth

    mm = np.array([[0, 1500, 65535]], np.uint16)
    for arr in (mm, mm.astype(np.uint8), mm.reshape(1, 3, 1)):
        got = codecs.decode_depth_npy(codecs.encode_npy(arr), keep_units=True, scale=500.0)
        assert isinstance(got, UnitDepth) and got.scale == 500.0 and got.raw.dtype == np.uint16
        np.testing.assert_array_equal(got.raw, arr.reshape(1, 3))
        np.testing.assert_array_equal(got.metres(), codecs.decode_depth_npy(codecs.encode_npy(arr), scale=500.0))
    for arr in (mm.astype(np.uint32), mm.astype(np.int32), mm / 1000.0):
        got = codecs.decode_depth_npy(codecs.encode_npy(arr), keep_units=True)
        assert isinstance(got, np.ndarray) and got.dtype == np.float32
        np.testing.assert_allclose(got, [[np.nan, 1.5, 65.535]], rtol=1e-7)
    assert isinstance(codecs.decode_depth_npy(codecs.encode_npy(mm)), np.ndarray)  # metres unless asked


def test_16_bit_pngs_as_units():
    units = np.array([[0, 1, 65535], [7, 300, 2]], np.uint16)
    got = codecs.decode_units_png16(codecs.encode_units_png16(units))
    assert got.dtype == np.uint16
    np.testing.assert_array_equal(got, units)
    grey = np.asarray(codecs.decode_units_png16(png(Image.fromarray(units.astype(np.uint8), "L"))))
    assert grey.dtype == np.uint8 and grey.tolist() == units.astype(np.uint8).tolist()
    e = refused(lambda: codecs.decode_units_png16(b"GIF89a"), UnsupportedFormatError)
    assert str(e) == "depth PNG payload does not start with the PNG signature"
    data = codecs.encode_units_png16(units)
    e = refused(lambda: codecs.decode_units_png16(data, max_pixels=5), TooLargeError)
    assert str(e) == "image is 3x2 = 6 pixels, above the limit of 5"
    assert codecs.decode_units_png16(data, max_pixels=6).shape == (2, 3)


@pytest.mark.parametrize("counts", [b"\xff0", "\u00e90", b"\xc3\xa90"])
def test_non_ascii_rle_counts_are_a_codec_error(counts):
    # they once raised UnicodeEncodeError (bytes decoded with errors='replace', then encoded to ASCII strictly)
    e = refused(lambda: codecs.decode_mask_rle({"size": [1, 1], "counts": counts}), CodecError)
    assert str(e) == "RLE counts must be an ASCII string (COCO's compressed counts)"
