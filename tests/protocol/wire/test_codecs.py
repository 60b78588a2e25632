import io

import numpy as np
import pytest
from PIL import Image

from silica_protocol.errors import CodecError, InputError, TooLargeError, UnsupportedFormatError
from silica_protocol.wire import codecs


def _png(img: Image.Image, **kw) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG", **kw)
    return buf.getvalue()


def test_depth_png16_roundtrip_quantises_to_mm_and_keeps_invalid(rng):
    d = rng.uniform(0.3, 8.0, (37, 53)).astype(np.float32)
    d[0, 0] = np.nan
    d[1, 1] = 0.0
    d[2, 2] = -1.0
    d[3, 3] = 70.0  # 70000 mm does not fit 16 bits -> invalid, not wrapped
    out = codecs.decode_depth_png16(codecs.encode_depth_png16(d))
    assert out.dtype == np.float32 and out.shape == d.shape
    invalid = np.zeros(d.shape, bool)
    invalid[[0, 1, 2, 3], [0, 1, 2, 3]] = True
    assert np.isnan(out[invalid]).all()
    assert np.isfinite(out[~invalid]).all()
    assert np.abs(out[~invalid] - d[~invalid]).max() <= 0.0005 + 1e-6


def test_depth_png16_other_scale(rng):
    d = rng.uniform(0.5, 5.0, (8, 9)).astype(np.float32)
    out = codecs.decode_depth_png16(codecs.encode_depth_png16(d, 5000.0), 5000.0)
    assert np.abs(out - d).max() <= 0.5 / 5000 + 1e-6


def test_depth_png_rejects_rgb_and_garbage():
    rgb = _png(Image.new("RGB", (4, 4)))
    with pytest.raises(CodecError) as e:
        codecs.decode_depth_png16(rgb)
    assert e.value.code == "bad_depth"
    with pytest.raises(UnsupportedFormatError):
        codecs.decode_depth_png16(b"not a png at all")
    with pytest.raises(InputError):
        codecs.decode_depth_png16(_png(Image.new("I;16", (4, 4))), 0.0)


def test_mask_png1_roundtrip(rng):
    m = rng.random((31, 17)) > 0.5
    data = codecs.encode_mask_png1(m)
    assert Image.open(io.BytesIO(data)).mode == "1"
    np.testing.assert_array_equal(codecs.decode_mask_png(data), m)


@pytest.mark.parametrize("shape", [(1, 1), (1, 8), (2, 9), (7, 15), (16, 16), (3, 17), (480, 640), (5, 1001)])
def test_the_mask_png_is_read_back_by_pillow_and_by_libpng(rng, shape):
    """The 1-bit PNG is written by hand: two readers nobody here wrote must see the very mask, at every width
    (the last byte of a row padded), for full, empty and random masks, and check its CRCs and adler32."""
    import imagecodecs

    for m in (rng.random(shape) > 0.5, np.ones(shape, bool), np.zeros(shape, bool)):
        data = codecs.encode_mask_png1(m)
        img = Image.open(io.BytesIO(data))
        img.load()
        assert img.mode == "1" and img.size == (shape[1], shape[0])
        np.testing.assert_array_equal(np.asarray(img), m)
        np.testing.assert_array_equal(imagecodecs.png_decode(data).astype(bool), m)
        # and it is a whole PNG: the readers stop after the pixels, the format ends with an empty IEND chunk
        assert data.startswith(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR")
        assert data.endswith(b"\x00\x00\x00\x00IEND\xaeB`\x82")
    with pytest.raises(InputError, match="empty"):
        codecs.encode_mask_png1(np.zeros((0, 4), bool))


def test_prob_png8_roundtrip(rng):
    p = rng.random((12, 13)).astype(np.float32)
    out = codecs.decode_prob_png8(codecs.encode_prob_png8(p))
    assert np.abs(out - p).max() <= 0.5 / 255 + 1e-6


@pytest.mark.parametrize("shape", [(1, 1), (5, 7), (64, 48), (3, 200)])
def test_rle_matches_pycocotools(rng, shape):
    from pycocotools import mask as cocomask

    m = rng.random(shape) > 0.6
    ours = codecs.encode_mask_rle(m)
    theirs = cocomask.encode(np.asfortranarray(m.astype(np.uint8)))
    assert ours["size"] == list(theirs["size"])
    assert ours["counts"] == theirs["counts"].decode("ascii")
    np.testing.assert_array_equal(codecs.decode_mask_rle(ours), m)
    # and pycocotools decodes what we wrote
    back = cocomask.decode({"size": ours["size"], "counts": ours["counts"].encode("ascii")})
    np.testing.assert_array_equal(back.astype(bool), m)


def test_rle_all_true_all_false_and_list_counts():
    for m in (np.ones((4, 6), bool), np.zeros((4, 6), bool)):
        np.testing.assert_array_equal(codecs.decode_mask_rle(codecs.encode_mask_rle(m)), m)
        np.testing.assert_array_equal(codecs.decode_mask_rle(codecs.encode_mask_rle(m, compressed=False)), m)


def test_rle_rejects_bad_counts():
    with pytest.raises(CodecError):
        codecs.decode_mask_rle({"size": [2, 2], "counts": [1, 1]})
    with pytest.raises(CodecError):
        codecs.decode_mask_rle({"counts": "abc"})
    with pytest.raises(CodecError):
        codecs.decode_mask_rle({"size": [2, 2], "counts": "\x7f\x7f"})


@pytest.mark.parametrize("dtype", ["float16", "float32", "uint8"])
@pytest.mark.parametrize("compress", [True, False])
def test_npy_roundtrip(rng, dtype, compress):
    a = rng.random((9, 11)).astype(dtype)
    data = codecs.encode_npy(a, compress=compress)
    assert data.startswith(codecs.ZSTD_MAGIC if compress else codecs.NPY_MAGIC)
    b = codecs.decode_npy(data)
    assert b.dtype == np.dtype(dtype)
    np.testing.assert_array_equal(a, b)


def test_npy_big_endian_is_written_little_endian():
    a = np.arange(6, dtype=">f4").reshape(2, 3)
    b = codecs.decode_npy(codecs.encode_npy(a))
    assert b.dtype.byteorder in ("<", "=")
    np.testing.assert_array_equal(a.astype("<f4"), b)


def test_npy_refuses_pickles_and_garbage():
    from silica_harness.corpus import pickled_npy

    payload = pickled_npy(np.array([{"a": 1}], dtype=object))
    assert b"'descr': '|O'" in payload[:128]  # an object-array header followed by a pickle
    with pytest.raises(CodecError) as e:
        codecs.decode_npy(payload)
    assert e.value.code == "pickle_refused"
    with pytest.raises(UnsupportedFormatError):
        codecs.decode_npy(b"\x00" * 64)
    with pytest.raises(CodecError):
        codecs.decode_npy(codecs.ZSTD_MAGIC + b"garbage")
    with pytest.raises(CodecError):
        codecs.decode_npy(codecs.NPY_MAGIC + b"\x01\x00\x10\x00{'descr': '<f4'")


def test_depth_npy_marks_invalid_and_checks_shape():
    a = np.array([[1.0, 0.0], [np.inf, -2.0]], np.float32)
    d = codecs.decode_depth_npy(codecs.encode_npy(a))
    assert d[0, 0] == 1.0 and np.isnan(d[0, 1]) and np.isnan(d[1, 0]) and np.isnan(d[1, 1])
    with pytest.raises(CodecError):
        codecs.decode_depth_npy(codecs.encode_npy(np.zeros((2, 2, 2), np.float32)))


def _npy_header(shape, descr="<f4", version=(1, 0)) -> bytes:
    buf = io.BytesIO()
    write = np.lib.format.write_array_header_1_0 if version == (1, 0) else np.lib.format.write_array_header_2_0
    write(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def _zstd_bomb(shape=(4096, 4096)) -> bytes:
    """A few KB of zstd that really inflate to a 64 MB float32 .npy."""
    import zstandard

    out = io.BytesIO()
    with zstandard.ZstdCompressor(level=3).stream_writer(out, closefd=False) as w:
        w.write(_npy_header(shape))
        chunk = bytes(1 << 20)
        for _ in range(int(np.prod(shape)) * 4 // len(chunk)):
            w.write(chunk)
    return out.getvalue()


def test_npy_bomb_is_refused_from_its_header_before_anything_is_inflated():
    import tracemalloc

    bomb = _zstd_bomb()
    assert len(bomb) < 20_000
    tracemalloc.start()
    try:
        with pytest.raises(TooLargeError):
            codecs.decode_npy(bomb, max_bytes=1 << 20)
        with pytest.raises(TooLargeError):
            codecs.decode_depth_npy(bomb, max_bytes=1 << 20)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 4 << 20, f"refusing a 64 MB bomb allocated {peak / 2**20:.1f} MB"
    # under a limit it fits, the same payload decodes to what it declares
    assert codecs.decode_npy(bomb, max_bytes=1 << 27).shape == (4096, 4096)


def test_npy_header_that_promises_more_than_it_carries_is_a_decode_error():
    with pytest.raises(CodecError) as e:
        codecs.decode_npy(_npy_header((1_000_000, 1_000_000)) + bytes(16))
    assert e.value.code == "decode_error"
    import zstandard

    short = zstandard.ZstdCompressor().compress(_npy_header((100, 100)) + bytes(64))
    with pytest.raises(CodecError) as e:
        codecs.decode_npy(short)
    assert e.value.code == "decode_error"


def test_npy_layouts_numpy_writes_all_decode():
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    for arr in (a, np.asfortranarray(a), a.astype(">f4"), np.zeros((0, 4), np.float32)):
        buf = io.BytesIO()
        np.save(buf, arr)
        for data in (buf.getvalue(), codecs.encode_npy(arr)):
            b = codecs.decode_npy(data)
            np.testing.assert_array_equal(b, arr)
            b[...] = 0  # decoded arrays are the caller's to modify
    v2 = _npy_header((2, 3), version=(2, 0)) + a[:2, :3].tobytes()
    np.testing.assert_array_equal(codecs.decode_npy(v2), a[:2, :3])


def test_depth_npy_shape_and_dtype_are_checked_from_the_header():
    data = codecs.encode_npy(np.ones((6, 5), np.float32))
    assert codecs.decode_depth_npy(data, shape=(6, 5)).shape == (6, 5)
    with pytest.raises(InputError) as e:
        codecs.decode_depth_npy(data, shape=(4, 5))
    assert e.value.code == "shape_mismatch"
    with pytest.raises(CodecError) as e:
        codecs.decode_depth_npy(_npy_header((6, 5), descr="<c8") + bytes(240))
    assert e.value.code == "bad_depth"
    assert codecs.decode_depth_npy(codecs.encode_npy(np.ones((6, 5, 1), np.float32)), shape=(6, 5)).shape == (6, 5)


class TestDecodeImage:
    def test_modes_become_rgb_uint8(self):
        for mode in ("L", "RGBA", "CMYK", "P", "I;16", "LA", "1"):
            img = Image.new(mode, (6, 4))
            fmt = "JPEG" if mode == "CMYK" else "PNG"
            buf = io.BytesIO()
            img.save(buf, format=fmt)
            out = codecs.decode_image(buf.getvalue())
            assert out.shape == (4, 6, 3) and out.dtype == np.uint8, mode

    def test_16bit_grey_is_rescaled(self):
        img = Image.fromarray(np.full((3, 3), 65535, np.uint16))
        out = codecs.decode_image(_png(img))
        assert out.max() == 255

    def test_exif_rotation_applied(self):
        arr = np.zeros((4, 8, 3), np.uint8)
        img = Image.fromarray(arr)
        exif = Image.Exif()
        exif[0x0112] = 6  # rotate 90 CW on display
        buf = io.BytesIO()
        img.save(buf, format="JPEG", exif=exif)
        assert codecs.decode_image(buf.getvalue()).shape == (8, 4, 3)

    def test_rejections(self):
        with pytest.raises(CodecError) as e:
            codecs.decode_image(b"")
        assert e.value.code == "empty_payload"
        with pytest.raises(UnsupportedFormatError):
            codecs.decode_image(b"GIF89a" + b"\x00" * 50)
        good = codecs.encode_jpeg(np.zeros((64, 64, 3), np.uint8))
        with pytest.raises(CodecError):
            codecs.decode_image(good[: len(good) // 2])
        with pytest.raises(TooLargeError):
            codecs.decode_image(good, max_pixels=64 * 64 - 1)
        gif = io.BytesIO()
        Image.new("RGB", (2, 2)).save(gif, format="GIF")
        with pytest.raises(UnsupportedFormatError):
            codecs.decode_image(gif.getvalue())

    def test_bomb_header_rejected_before_decoding(self):
        # a PNG whose header claims 30000 x 30000 pixels but holds almost no data
        img = Image.new("1", (30000, 30000))
        data = _png(img)
        assert len(data) < 1_000_000
        with pytest.raises(TooLargeError):
            codecs.decode_image(data, max_pixels=20_000_000)


def test_npy_header_whose_element_count_overflows_int64_is_refused():
    import zstandard

    huge = _npy_header((1 << 40, 1 << 40, 1 << 40))  # 2^120 elements: wraps to 0 in int64
    for data in (huge + bytes(64), zstandard.ZstdCompressor().compress(huge + bytes(64))):
        with pytest.raises((CodecError, TooLargeError)):
            codecs.decode_npy(data)
