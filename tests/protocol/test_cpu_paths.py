"""The per-frame CPU paths made cheap (issue #13) give what the plain computations give.

Each fast path is checked against a computation written here from its definition (float64 least squares,
the rounding formula, Pillow as an independent PNG reader), on the shared real frames and on edge cases.
"""

from __future__ import annotations

import io
import math

import imagecodecs  # a server dependency: the fast paths are the service's
import numpy as np
import pytest
import torch
from PIL import Image

from silica_protocol import wire
from silica_protocol.errors import CodecError, InputError, TooLargeError, UnsupportedFormatError
from silica_protocol.maths import geometry as g
from silica_protocol.maths.frame import check_sensor_depth
from silica_protocol.maths.units import UnitDepth
from silica_protocol.wire import codecs

pytestmark = pytest.mark.usefixtures("cpu_path")  # each test on the compiled loops and on numpy's


def _tum_depth(data) -> np.ndarray:
    units = np.asarray(Image.open(data / "rgbd" / "tum_depth_x5000.png"), dtype=np.float64)
    d = (units / 5000.0).astype(np.float32)
    d[units == 0] = np.nan
    return d


# ----------------------------------------------------------------------------------------------
# depth as integer units


def _units_reference(d: np.ndarray, scale: float) -> np.ndarray:
    x = np.asarray(d, np.float64)
    u = np.rint(np.where(np.isfinite(x) & (x > 0), x, 0.0) * scale)
    u[(u < 0) | (u > 65535)] = 0
    return u.astype(np.uint16)


def test_depth_to_units_rounds_exactly_like_float64(rng):
    d = rng.uniform(0.0, 70.0, (64, 80)).astype(np.float32)
    d.flat[:6] = [np.nan, np.inf, -1.0, 0.0, 0.0005, 65.5355]
    ties = (np.arange(1, 200, dtype=np.float64) + 0.5) / 1000.0  # x.5 mm: float64 rounding decides
    d.flat[6:6 + ties.size] = ties.astype(np.float32)
    np.testing.assert_array_equal(codecs.depth_to_units(d), _units_reference(d, 1000.0))
    np.testing.assert_array_equal(codecs.depth_to_units(d, 5000.0), _units_reference(d, 5000.0))


@pytest.mark.parametrize("fmt", ["u16.zst", "png16", "jxl16"])
def test_depth_unit_encodings_decode_to_the_same_millimetres(rng, fmt):
    d = rng.uniform(0.3, 8.0, (48, 64)).astype(np.float32)
    d[rng.random(d.shape) < 0.2] = np.nan
    meta, blob = wire.encode_output("fused_depth", d, fmt)
    assert meta["units"] == "mm" and meta["scale"] == 1000 and meta["dtype"] == "uint16"
    back = wire.decode_output("fused_depth", meta, blob)
    mm = _units_reference(d, 1000.0)
    expect = np.where(mm > 0, mm / 1000.0, np.nan).astype(np.float32)
    np.testing.assert_array_equal(back, expect)


def test_png16_from_imagecodecs_is_read_by_pillow_and_the_pillow_path_decodes_the_same(monkeypatch, rng):
    d = rng.uniform(0.3, 8.0, (40, 56)).astype(np.float32)
    d[:3] = np.nan
    blob = codecs.encode_depth_png16(d)
    independent = np.asarray(Image.open(io.BytesIO(blob)))  # Pillow, not libpng through imagecodecs
    np.testing.assert_array_equal(independent, _units_reference(d, 1000.0))
    fast = codecs.decode_depth_png16(blob)
    monkeypatch.setattr(codecs, "imagecodecs", None)  # a client install without imagecodecs
    slow_blob = codecs.encode_depth_png16(d)
    np.testing.assert_array_equal(codecs.decode_depth_png16(blob), fast)
    np.testing.assert_array_equal(codecs.decode_depth_png16(slow_blob), fast)
    with pytest.raises(UnsupportedFormatError, match="imagecodecs"):
        codecs.encode_depth_jxl(d)


def test_an_8_bit_and_a_big_endian_16_bit_png_decode_as_units():
    for arr in (np.array([[0, 200, 255]], np.uint8), np.array([[0, 1500, 65535]], np.uint16)):
        buf = io.BytesIO()
        Image.fromarray(arr).save(buf, format="PNG")
        out = codecs.decode_depth_png16(buf.getvalue())
        assert np.isnan(out[0, 0]) and out[0, 1:].tolist() == pytest.approx((arr[0, 1:] / 1000.0).tolist())


@pytest.mark.parametrize("hw", [(1, 1), (4, 5), (8, 8), (9, 12), (16, 24), (90, 160), (100, 1), (1, 100), (256, 512),
                                (300, 400), (480, 640), (720, 1280), (1000, 2000), (3000, 7)])
def test_the_jxl_size_header_is_read_before_decoding(hw):
    blob = imagecodecs.jpegxl_encode(np.zeros(hw, np.uint16), lossless=True, effort=1)
    assert codecs._jxl_size(blob) == (hw[1], hw[0])
    assert codecs.decode_depth_jxl(blob).shape == hw
    if hw[0] * hw[1] > 4:
        with pytest.raises(TooLargeError):
            codecs.decode_depth_jxl(blob, max_pixels=hw[0] * hw[1] - 1)


def test_broken_jxl_payloads_are_refused_with_codec_errors():
    good = imagecodecs.jpegxl_encode(np.full((20, 30), 1500, np.uint16), lossless=True, effort=1)
    with pytest.raises(UnsupportedFormatError):
        codecs.decode_depth_jxl(b"not a jxl")
    with pytest.raises(CodecError):
        codecs.decode_depth_jxl(good[:40])
    with pytest.raises(CodecError):
        codecs.decode_depth_jxl(codecs.JXL_MAGICS[1] + b"\x00" * 8)  # a container without a codestream
    rgb = imagecodecs.jpegxl_encode(np.zeros((8, 8, 3), np.uint8), lossless=True, effort=1)
    with pytest.raises(CodecError, match="single-channel"):
        codecs.decode_depth_jxl(rgb)


def test_integer_npy_depth_is_units_and_float_npy_is_metres():
    units = np.array([[0, 1500, 65535]], np.uint16)
    out = codecs.decode_depth_npy(codecs.encode_npy(units), scale=1000.0)
    assert np.isnan(out[0, 0]) and out[0, 1:].tolist() == pytest.approx([1.5, 65.535])
    out = codecs.decode_depth_npy(codecs.encode_npy(units), scale=5000.0)
    assert out[0, 1] == pytest.approx(0.3)
    metres = codecs.decode_depth_npy(codecs.encode_npy(np.array([[0.0, 1.5]], np.float32)))
    assert np.isnan(metres[0, 0]) and metres[0, 1] == pytest.approx(1.5)
    with pytest.raises(CodecError, match="negative"):
        codecs.decode_depth_npy(codecs.encode_npy(np.array([[-1, 2]], np.int32)))
    with pytest.raises(CodecError, match="uint8 or uint16"):
        codecs.decode_depth_u16zst(codecs.encode_npy(np.array([[1.0]], np.float32)))


# ----------------------------------------------------------------------------------------------
# the sensor check


def test_check_sensor_depth_works_in_place_only_when_asked():
    d = np.array([[0.0, 1.0, np.nan, 2.0]], np.float32)
    out = check_sensor_depth(d, (1, 4))
    assert out is not d and d[0, 0] == 0.0 and np.isnan(out[0, 0])
    out = check_sensor_depth(d, (1, 4), copy=False)
    assert out is d and np.isnan(d[0, 0]) and d[0, 1] == 1.0


def test_check_sensor_depth_treats_infinities_as_invalid_and_bounds_the_finite_readings():
    out = check_sensor_depth(np.array([[np.inf, 1.0, -np.inf, 0.0]], np.float32), (1, 4))
    assert np.isnan(out[0, [0, 2, 3]]).all() and out[0, 1] == 1.0
    with pytest.raises(InputError, match="negative"):
        check_sensor_depth(np.array([[np.inf, -0.5]], np.float32), (1, 2))
    with pytest.raises(InputError, match="above"):
        check_sensor_depth(np.array([[np.inf, 150.0]], np.float32), (1, 2))
    with pytest.raises(InputError, match="closer than"):
        check_sensor_depth(np.array([[np.inf, 0.005, 0.0]], np.float32), (1, 3))
    assert np.isnan(check_sensor_depth(np.full((2, 2), np.nan, np.float32), (2, 2))).all()


# ----------------------------------------------------------------------------------------------
# alignment and fusion


def _lstsq(x, target) -> tuple[float, float, float]:
    A = np.stack([x, np.ones_like(x)], 1).astype(np.float64)
    (s, t), *_ = np.linalg.lstsq(A, target.astype(np.float64), rcond=None)
    return float(s), float(t), float(np.sqrt(np.mean((A @ [s, t] - target) ** 2)))


def _check_against_lstsq(pred, sensor, exclude, space, rel=1e-7):
    al = g.fit_scale_shift(pred, sensor, exclude, space=space)
    use = np.isfinite(sensor) & (sensor > 0) & ~exclude
    target = (1.0 / sensor[use].astype(np.float32)) if space == "disparity" else sensor[use]
    s, t, r = _lstsq(pred[use], target)
    assert al.ok and al.points_used == int(use.sum())
    # float32 arrays, float64 sums: within `rel` of the target's own magnitude (far below a millimetre)
    assert al.scale == pytest.approx(s, rel=rel)
    assert al.shift == pytest.approx(t, abs=rel * float(np.mean(np.abs(target))))
    assert al.residual_rms == pytest.approx(r, rel=1e-5)


@pytest.mark.parametrize("space", ["disparity", "depth"])
def test_the_fit_on_a_real_frame_is_float64_least_squares(rng, space, shared_data):
    sensor = _tum_depth(shared_data)
    H, W = sensor.shape
    base = 1.0 / np.where(np.isnan(sensor), 2.0, sensor) if space == "disparity" else np.nan_to_num(sensor, nan=2.0)
    pred = np.clip(base / base.max() + rng.normal(0, 0.02, (H, W)), 0, 1).astype(np.float32)
    exclude = np.zeros((H, W), bool)
    exclude[100:300, 200:420] = True
    _check_against_lstsq(pred, sensor, exclude, space)


def test_the_fit_stays_exact_when_the_prediction_barely_varies(rng):
    # an ill-conditioned fit: the prediction spans 1e-3 around 0.7 (centring on float32 means must hold)
    n = (300, 400)
    pred = (0.7 + 1e-3 * rng.random(n)).astype(np.float32)
    sensor = (1.0 / (3.0 * pred + 0.05 + rng.normal(0, 1e-4, n))).astype(np.float32)
    _check_against_lstsq(pred, sensor, np.zeros(n, bool), "disparity", rel=1e-6)


@pytest.mark.parametrize("mode", ["replace", "fill"])
def test_fusion_counts_from_the_fusion_equal_counting_the_result_afterwards(rng, mode):
    for _ in range(20):
        sensor = rng.uniform(0.3, 5.0, (30, 40)).astype(np.float32)
        sensor[rng.random(sensor.shape) < 0.3] = np.nan
        aligned = rng.uniform(0.3, 5.0, (30, 40)).astype(np.float32)
        aligned[rng.random(aligned.shape) < 0.2] = np.nan
        aligned[:2] = sensor[:2]  # some written pixels equal the reading: kept, not replaced
        mask = rng.random(sensor.shape) < 0.4
        lazy, counts = g._fuse(sensor, lambda idx: aligned.reshape(-1)[idx], mask, mode)
        fused = lazy.metres()
        np.testing.assert_array_equal(fused, g.fuse_depth(sensor, aligned, mask, mode=mode))
        assert counts == g.fusion_counts(sensor, fused)
        expect = np.where(mask if mode == "replace" else mask & np.isnan(sensor), aligned, sensor)
        np.testing.assert_array_equal(fused, expect)


def test_aligned_depth_in_both_spaces():
    pred = np.array([[0.0, 0.2, 1.0, np.nan]], np.float32)
    disp = g.aligned_depth(pred, g.Alignment(2.0, -0.5, 10, 0.0, True))
    np.testing.assert_allclose(disp[0, 2], 1 / 1.5, rtol=1e-6)
    assert np.isnan(disp[0, [0, 1, 3]]).all()  # -0.5 and -0.1: not positive; NaN prediction
    depth = g.aligned_depth(pred, g.Alignment(2.0, -0.5, 10, 0.0, True, space="depth"))
    assert depth[0, 2] == pytest.approx(1.5) and np.isnan(depth[0, [0, 1, 3]]).all()


# ----------------------------------------------------------------------------------------------
# decoding a JPEG no larger than the model needs


def _jpeg(h: int, w: int, **kw) -> bytes:
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([xx * 255 // w, yy * 255 // h, (xx + yy) % 256], -1).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=90, **kw)
    return buf.getvalue()


def test_a_jpeg_decodes_at_a_reduced_scale_no_smaller_than_asked():
    rgb, full = codecs.decode_image_at_least(_jpeg(720, 1280), lambda *_: (288, 512))
    assert full == (720, 1280) and rgb.shape == (360, 640, 3)
    rgb, full = codecs.decode_image_at_least(_jpeg(720, 1280), lambda H, W: (H, W))
    assert full == (720, 1280) and rgb.shape == (720, 1280, 3)
    png = io.BytesIO()
    Image.new("RGB", (128, 96)).save(png, format="PNG")
    rgb, full = codecs.decode_image_at_least(png.getvalue(), lambda *_: (1, 1))
    assert full == (96, 128) and rgb.shape == (96, 128, 3)


def test_a_jpeg_with_an_exif_rotation_is_decoded_in_full_and_rotated():
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise to display
    rgb, full = codecs.decode_image_at_least(_jpeg(720, 1280, exif=exif), lambda *_: (64, 64))
    assert full == (1280, 720) and rgb.shape == (1280, 720, 3)


def test_prepare_from_a_smaller_decode_gives_maps_at_the_full_size(small_pipeline):
    small = np.zeros((60, 80, 3), np.uint8)
    prepared = small_pipeline.prepare(small, original_size=(240, 320))
    assert prepared.original_size == (240, 320)
    assert prepared.processed_size == small_pipeline.processed_size(240, 320)
    assert prepared.batch_key == small_pipeline.prepare(np.zeros((240, 320, 3), np.uint8)).batch_key
    pred = small_pipeline.finish(prepared, small_pipeline.forward([prepared])[0])
    assert pred.depth_map.shape == (240, 320)
    ph, pw = small_pipeline.processed_size(720, 1280)
    assert small_pipeline.draft_size(720, 1280, 2.0) == (min(720, 2 * ph), min(1280, 2 * pw))
    assert small_pipeline.draft_size(720, 1280) == (math.ceil(1.25 * ph), math.ceil(1.25 * pw))  # the default margin
    assert small_pipeline.draft_size(40, 50, 2.0) == (40, 50)  # never more than the image


def test_a_decoded_rgb_picture_can_stay_a_pil_image_and_prepares_to_the_same_tensor(small_pipeline):
    data = _jpeg(240, 320)
    img, full = codecs.decode_image_at_least(data, lambda H, W: (H, W), keep_pil=True)
    assert isinstance(img, Image.Image) and img.mode == "RGB" and full == (240, 320)
    arr = codecs.decode_image(data)
    np.testing.assert_array_equal(np.asarray(img), arr)
    for size in (None, (480, 640)):
        kw = {} if size is None else {"original_size": size}
        a, b = small_pipeline.prepare(img, **kw), small_pipeline.prepare(arr, **kw)
        assert torch.equal(a.tensor, b.tensor) and a.original_size == b.original_size
    same = small_pipeline.processed_size(240, 320)  # already the model's size: no resize, the same pixels
    img2, _ = codecs.decode_image_at_least(_jpeg(*same), lambda H, W: (H, W), keep_pil=True)
    assert torch.equal(small_pipeline.prepare(img2).tensor, small_pipeline.prepare(np.asarray(img2)).tensor)
    grey = io.BytesIO()
    Image.new("L", (32, 24), 7).save(grey, format="PNG")
    arr, _ = codecs.decode_image_at_least(grey.getvalue(), lambda H, W: (H, W), keep_pil=True)
    assert isinstance(arr, np.ndarray) and arr.shape == (24, 32, 3)  # other modes: the RGB array


def test_a_pil_image_with_an_exif_rotation_is_prepared_upright(small_pipeline):
    exif = Image.Exif()
    exif[0x0112] = 6
    data = _jpeg(240, 320, exif=exif)
    upright = small_pipeline.prepare(codecs.decode_image(data)).tensor
    a = small_pipeline.prepare(Image.open(io.BytesIO(data)))  # as a user hands it over: rotated in prepare
    assert a.original_size == (320, 240) and torch.equal(a.tensor, upright)
    # as the service decodes it: rotated in the decoder, and not a second time in prepare
    img, full = codecs.decode_image_at_least(data, lambda H, W: (H, W), keep_pil=True)
    b = small_pipeline.prepare(img, original_size=full)
    assert full == (320, 240) and torch.equal(b.tensor, upright)


@pytest.mark.parametrize("cpu_path", ["compiled"], indirect=True)  # (it switches the paths itself)
@pytest.mark.parametrize("space", ["disparity", "depth"])
def test_the_compiled_fit_is_numpys_to_the_rounding_of_its_sums(rng, space, shared_data, monkeypatch):
    metres = _tum_depth(shared_data)
    units = UnitDepth(codecs.decode_units_png16((shared_data / "rgbd" / "tum_depth_x5000.png").read_bytes()), 5000.0)
    base = 1.0 / np.where(np.isnan(metres), 2.0, metres) if space == "disparity" else np.nan_to_num(metres, nan=2.0)
    pred = np.clip(base / base.max() + rng.normal(0, 0.02, metres.shape), 0, 1).astype(np.float32)
    pred[::7, ::5] = np.nan  # no prediction there
    exclude = np.zeros(metres.shape, bool)
    exclude[100:300, 200:420] = True
    for sensor in (units, metres, metres.astype(np.float64)):
        fits = {}
        for compiled in (True, False):
            monkeypatch.setattr(g.jit, "AVAILABLE", compiled)
            fits[compiled] = g.fit_scale_shift(pred, sensor, exclude, space=space)
        a, b = fits[True], fits[False]
        assert (a.ok, a.points_used, a.space) == (b.ok, b.points_used, b.space) and a.ok
        assert a.scale == pytest.approx(b.scale, rel=1e-10) and a.shift == pytest.approx(b.shift, rel=1e-10)
        assert a.residual_rms == pytest.approx(b.residual_rms, rel=1e-9)


@pytest.mark.parametrize("cpu_path", ["compiled"], indirect=True)
def test_the_compiled_fusion_never_writes_past_its_outputs():
    """The pass writes one pixel per slot its caller counted; given fewer slots it stops writing there and
    still reports every pixel, which the caller then refuses as its own bug."""
    d, raw, mask = np.ones(6, np.float32), np.zeros(6, np.uint16), np.ones(6, bool)
    metres = np.zeros(65536, np.float32)
    idx, values = np.full(5, -1, np.int64), np.full(5, -2.0, np.float32)
    out = g._fuse_kernel(d, raw, mask, False, True, np.float32(1), np.float32(0), True, metres, idx[:3], values[:3])
    assert out[0] == 6 and idx.tolist() == [0, 1, 2, -1, -1] and values.tolist() == [1, 1, 1, -2, -2]
