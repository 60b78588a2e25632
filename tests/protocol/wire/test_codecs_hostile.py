"""Decoding inputs that pass the size checks but cost more than their bytes say, or whose data is cut short
(issue 26): what is refused before the work, and that the strict JPEG decoder gives Pillow's pixels."""

from __future__ import annotations

import io
import struct
import time

import imagecodecs
import numpy as np
import pytest
from PIL import Image, ImageOps

from silica_harness import bombs
from silica_protocol import wire
from silica_protocol.errors import CodecError, TooLargeError
from silica_protocol.wire import codecs, jxl_header


def _jpeg(arr, **kw) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, "JPEG", **kw)
    return buf.getvalue()


def _photo(h, w, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    return np.clip(np.stack([xx % 256, yy % 256, (xx * yy) % 256], -1) + rng.integers(0, 30, (h, w, 3)), 0,
                   255).astype(np.uint8)


# --- JPEG: scans counted from the markers, corrupt data refused


def test_scans_are_counted_from_the_markers_not_inside_metadata():
    photo = _photo(64, 80)
    assert codecs.jpeg_scans(_jpeg(photo)) == 1
    assert codecs.jpeg_scans(_jpeg(photo, progressive=True)) == 10
    assert codecs.jpeg_scans(_jpeg(photo[..., 0], progressive=True)) == 6
    # an EXIF block holding a whole progressive JPEG (a thumbnail): its scans are not the image's
    thumb = _jpeg(photo[:16, :16], progressive=True)
    app1 = b"\xff\xe1" + struct.pack(">H", len(thumb) + 8) + b"Exif\x00\x00" + thumb
    plain = _jpeg(photo)
    assert codecs.jpeg_scans(plain[:2] + app1 + plain[2:]) == 1
    assert codecs.jpeg_scans(bombs.progressive_scan_bomb(256, 500), stop_after=10_000) == 500
    assert codecs.jpeg_scans(bombs.progressive_scan_bomb(256, 500)) == codecs.MAX_JPEG_SCANS + 1  # stops counting


def test_a_scan_bomb_is_refused_before_it_is_decoded():
    bomb = bombs.progressive_scan_bomb(4000, 600)  # Pillow took about 7 s on it here, simplejpeg as long
    for decode in (lambda: codecs.decode_image(bomb),
                   lambda: codecs.decode_image_at_least(bomb, lambda h, w: (h // 8, w // 8))):
        t0 = time.perf_counter()
        with pytest.raises(TooLargeError, match=f"more than {codecs.MAX_JPEG_SCANS} scans"):
            decode()
        assert time.perf_counter() - t0 < 0.5
    at_limit = bombs.progressive_scan_bomb(64, codecs.MAX_JPEG_SCANS)  # counted in, then decoded: its repeated
    with pytest.raises(CodecError, match="Inconsistent progression") as e:  # scan is a corrupt progression
        codecs.decode_image(at_limit)
    assert type(e.value) is CodecError and e.value.code == "decode_error"


@pytest.mark.parametrize("data", [bombs.jpeg_cut_with_eoi(), bombs.jpeg_header_lies(),
                                  bombs.jpeg_cut_with_eoi(48, 64, keep=0.5)],
                         ids=["cut_at_5_percent", "header_says_3000x3000", "cut_at_half"])
def test_jpeg_data_that_ends_early_is_a_decode_error_not_grey(data):
    Image.open(io.BytesIO(data)).load()  # (Pillow reads it without a word)
    for decode in (lambda: codecs.decode_image(data), lambda: codecs.decode_image_at_least(data, lambda h, w: (h, w)),
                   lambda: codecs.decode_image_at_least(data, lambda h, w: (h // 4, w // 4))):
        with pytest.raises(CodecError, match="corrupt or truncated JPEG data") as e:
            decode()
        assert e.value.code == "decode_error"


def test_harmless_jpeg_warnings_still_decode():
    good = _jpeg(_photo(32, 48))
    eoi = good.rindex(b"\xff\xd9")
    extra = good[:eoi] + b"\x00\x00\x00" + good[eoi:]  # "extraneous bytes before marker 0xd9": nothing lost
    assert np.array_equal(codecs.decode_image(extra), codecs.decode_image(good))


@pytest.mark.parametrize("mode", ["RGB", "L"])
@pytest.mark.parametrize("subsampling", [0, 1, 2])
def test_the_strict_decoder_gives_pillows_pixels_at_every_scale(mode, subsampling):
    photo = _photo(121, 203)
    data = _jpeg(photo if mode == "RGB" else photo[..., 1], quality=88, subsampling=subsampling)
    assert np.array_equal(codecs.decode_image(data), np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
    for s in (2, 4, 8):
        pil = Image.open(io.BytesIO(data))
        pil.draft(pil.mode, (pil.width // s, pil.height // s))
        rgb, full = codecs.decode_image_at_least(data, lambda h, w, s=s: (h // s, w // s))
        assert full == (121, 203) and np.array_equal(rgb, np.asarray(pil.convert("RGB"))), s


@pytest.mark.parametrize("orientation", range(1, 9))
def test_exif_orientations_are_applied_as_pillow_does(orientation):
    img = Image.fromarray(_photo(30, 50))
    exif = Image.Exif()
    exif[0x0112] = orientation
    buf = io.BytesIO()
    img.save(buf, "JPEG", exif=exif.tobytes(), quality=95)
    want = np.asarray(ImageOps.exif_transpose(Image.open(io.BytesIO(buf.getvalue()))).convert("RGB"))
    assert np.array_equal(codecs.decode_image(buf.getvalue()), want)
    if orientation != 1:  # oriented JPEGs decode in full
        rgb, full = codecs.decode_image_at_least(buf.getvalue(), lambda h, w: (h // 2, w // 2))
        assert np.array_equal(np.asarray(rgb), want) and full == want.shape[:2]


def test_cmyk_jpegs_are_still_decoded_by_pillow():
    data = _jpeg(_photo(20, 30))
    cmyk = io.BytesIO()
    Image.open(io.BytesIO(data)).convert("CMYK").save(cmyk, "JPEG")
    assert codecs.decode_image(cmyk.getvalue()).shape == (20, 30, 3)


# --- JPEG XL: libjxl reads the headers before anything is decoded


def test_libjxl_reads_the_size_of_every_layout():
    assert jxl_header.available()
    units = np.arange(35 * 21, dtype=np.uint16).reshape(21, 35)
    bare = imagecodecs.jpegxl_encode(units, lossless=True, effort=1)
    boxed = imagecodecs.jpegxl_encode(units, lossless=True, effort=1, usecontainer=True)
    for data in (bare, boxed):
        head = jxl_header.read(data)
        assert (head.width, head.height, head.frames, head.bits, head.colour_channels) == (35, 21, 1, 16, 1)
        assert np.array_equal(codecs.decode_units_jxl(data), units)


@pytest.mark.parametrize("first_part", [0, 2, 5, 40])
def test_a_codestream_split_into_jxlp_parts_anywhere_keeps_its_size(first_part):
    split = bombs.jxl_split_container(300, first_part)
    assert (jxl_header.read(split).width, codecs._jxl_size(split)) == (300, (300, 300))  # libjxl, and the fallback
    assert codecs.decode_units_jxl(split).shape == (300, 300)
    t0 = time.perf_counter()
    with pytest.raises(TooLargeError, match="7000x7000"):
        codecs.decode_units_jxl(bombs.jxl_split_container(7000, first_part), max_pixels=40_000_000)
    assert time.perf_counter() - t0 < 0.5  # refused from the header (decoding it took 0.6 s and 98 MB)


def test_a_jpeg_xl_of_many_frames_is_refused_before_decoding():
    data = bombs.jxl_frames(16, 2000)
    head = jxl_header.read(data, max_frames=100)
    assert (head.frames, head.width, head.animated) == (16, 2000, True)
    t0 = time.perf_counter()
    with pytest.raises(CodecError, match="holds one frame") as e:
        codecs.decode_units_jxl(data)
    assert e.value.code == "bad_depth" and time.perf_counter() - t0 < 0.2


def test_without_libjxl_the_own_size_reading_and_a_one_frame_decode_remain(monkeypatch):
    monkeypatch.setattr(jxl_header, "read", lambda *_, **__: None)
    with pytest.raises(TooLargeError):
        codecs.decode_units_jxl(bombs.jxl_split_container(7000, 2))
    one = codecs.decode_units_jxl(bombs.jxl_frames(3, 40))
    assert one.shape == (40, 40)  # the first frame only


@pytest.mark.parametrize("bad", [b"\xff\x0a\x00\x00\x00", b"\xff\x0a" + b"\xff" * 12])
def test_headers_libjxl_refuses_are_codec_errors(bad):
    with pytest.raises(CodecError):
        codecs.decode_units_jxl(bad)


# --- the stream's container, .npy headers, zstd cut short


def test_blob_ranges_may_not_overlap():
    png = codecs.encode_png_rgb(np.zeros((4, 4, 3), np.uint8))
    frame = bombs.overlapping_blob_frame(png, copies=3, blob_bytes=1000)
    with pytest.raises(CodecError, match="overlap") as e:
        wire.unpack(frame, magic=wire.FRAME_MAGIC)
    assert e.value.code == "bad_frame"

    def framed(table, body=b"x" * 20):
        head = b'{"blobs": ' + table + b"}"
        return b"SLF1" + struct.pack("<I", len(head)) + head + body

    with pytest.raises(CodecError, match="overlap"):
        wire.unpack(framed(b'{"a": {"offset": 0, "length": 10}, "b": {"offset": 9, "length": 5}}'))
    with pytest.raises(CodecError, match="overlap"):  # inside another, listed first
        wire.unpack(framed(b'{"b": {"offset": 2, "length": 3}, "a": {"offset": 0, "length": 10}}'))
    for table in (b'{"a": {"offset": true, "length": 1}}', b'{"a": {"offset": 0, "length": 1.5}}',
                  b'{"a": {"offset": "0", "length": 1}}', b'{"a": [0, 1]}'):
        with pytest.raises(CodecError, match="integer offset and length"):
            wire.unpack(framed(table))
    head, blobs = wire.unpack(framed(b'{"a": {"offset": 0, "length": 10}, "e": {"offset": 10, "length": 0}, '
                                     b'"b": {"offset": 10, "length": 10}}'))
    assert blobs == {"a": b"x" * 10, "e": b"", "b": b"x" * 10}
    blobs = {"image": b"abc", "depth": b"", "x": b"defg"}
    assert wire.unpack(wire.pack({"seq": 1}, blobs))[1] == blobs


def test_npy_header_errors_echo_no_parser_objects():
    with pytest.raises(CodecError) as e:
        codecs.decode_npy(bombs.npy_header_with_call())
    assert "object at 0x" not in str(e.value) and "ast." not in str(e.value)
    assert str(e.value) == "cannot read .npy payload: the header dictionary holds something other than literals"


def test_a_zstd_npy_cut_short_is_corrupt_data_not_another_format():
    with pytest.raises(CodecError) as e:
        codecs.decode_depth_u16zst(bombs.u16zst_truncated())
    assert (e.value.code, type(e.value)) == ("decode_error", CodecError)
