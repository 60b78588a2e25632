"""Depth kept as integer units (protocol/silica_protocol/maths/units.py): every conversion it skips gives what the float
path gives, bit for bit, and every check it makes refuses what the float path refuses."""

from __future__ import annotations

import numpy as np
import pytest

from silica_protocol.errors import InputError
from silica_protocol.maths import geometry as g
from silica_protocol.maths.frame import check_sensor_depth, process_frame
from silica_protocol.maths.units import FusedDepth, UnitDepth, depth_to_units, unit_metres, units_to_metres
from silica_protocol.wire import codecs, decode_output, encode_output

pytestmark = pytest.mark.usefixtures("cpu_path")  # each test on the compiled loops and on numpy's

ALL_UNITS = np.arange(65536, dtype=np.uint16).reshape(256, 256)


@pytest.mark.parametrize("scale", [1000.0, 5000.0, 4000.0, 1000.1, 1.0, 256.0, 65535.0])
def test_every_16_bit_reading_comes_back_from_its_float32_metres(scale):
    # the kept pixels of a fused frame are written back as the sensor's own units: that is only right if
    # rounding the float32 metres gives the units back, for every value and every scale
    metres = units_to_metres(ALL_UNITS, scale)
    np.testing.assert_array_equal(depth_to_units(metres, scale), ALL_UNITS)
    # and the tables the fit and fusion look units up in hold exactly those metres and their float32 1 / D
    d = UnitDepth(ALL_UNITS, scale)
    np.testing.assert_array_equal(unit_metres(ALL_UNITS, scale), metres)
    every = np.ones(ALL_UNITS.shape, bool)
    for space, want in (("disparity", np.float32(1.0) / metres[every]), ("depth", metres[every])):
        got = d.target_at(every, space)
        assert got.dtype == np.float64
        np.testing.assert_array_equal(got, want.astype(np.float64))


def test_unit_depth_metres_and_validity_are_the_float_paths():
    d = UnitDepth(ALL_UNITS, 5000.0)
    m = d.metres()
    assert m.dtype == np.float32 and np.isnan(m[0, 0]) and not np.isnan(m.reshape(-1)[1:]).any()
    np.testing.assert_array_equal(m, codecs.decode_depth_png16(codecs.encode_units_png16(ALL_UNITS), 5000.0))
    np.testing.assert_array_equal(d.valid(), g.valid_depth(m))
    np.testing.assert_array_equal(g.valid_depth(d), g.valid_depth(m))
    idx = np.array([0, 1, 7, 65535])
    np.testing.assert_array_equal(d.metres_at(idx), m.reshape(-1)[idx])  # before and after metres() exist
    sel = ALL_UNITS % 3 == 0
    np.testing.assert_array_equal(UnitDepth(ALL_UNITS, 5000.0).metres_at(sel), m[sel])
    np.testing.assert_array_equal(d.metres_at(sel), m[sel])
    np.testing.assert_array_equal(np.asarray(d), m)
    assert d.to_units(5000.0) is d.raw and d.shape == (256, 256)
    np.testing.assert_array_equal(d.to_units(1000.0), depth_to_units(m, 1000.0))


def test_unit_depth_takes_8_and_16_bit_frames_only_and_a_usable_scale():
    assert UnitDepth(np.array([[0, 200]], np.uint8), 100.0).raw.dtype == np.uint16
    for bad in (np.zeros((2, 2), np.int32), np.zeros((2, 2), np.float32), np.zeros(4, np.uint16),
                np.zeros((2, 2), np.uint32)):
        with pytest.raises(InputError, match="uint8 or uint16"):
            UnitDepth(bad, 1000.0)
    for scale in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(InputError, match="positive"):
            UnitDepth(ALL_UNITS, scale)
    with pytest.raises(InputError, match="infinite metres") as e:
        UnitDepth(ALL_UNITS, 1e-300)
    assert e.value.code == "bad_depth"


@pytest.mark.parametrize("top, scale", [(65535, 1000.0), (60000, 5000.0), (5, 1000.0), (20000, 100.0),
                                        (65535, 1e300), (0, 1000.0), (10000, 100.0), (10001, 100.0)])
def test_checking_a_unit_frame_refuses_what_checking_its_metres_refuses(top, scale):
    raw = np.zeros((4, 5), np.uint16)
    raw[1, 2], raw[3, 4] = top, max(top // 2, 0)

    def outcome(depth):
        try:
            out = check_sensor_depth(depth, (4, 5))
        except InputError as exc:
            return exc.code, str(exc)
        return "ok", None if isinstance(out, UnitDepth) else out.shape

    float_path = outcome(units_to_metres(raw, scale)) if scale < 1e300 else ("bad_depth", None)
    unit_path = outcome(UnitDepth(raw, scale))
    assert unit_path[0] == float_path[0]
    if float_path[1] is not None and float_path[0] != "ok":
        assert unit_path[1] == float_path[1]
    with pytest.raises(InputError) as e:
        check_sensor_depth(UnitDepth(raw, 1000.0), (5, 4))
    assert e.value.code == "shape_mismatch"


def _scene(rng, h=48, w=64):
    truth = rng.uniform(0.5, 4.0, (h, w)).astype(np.float32)
    units = depth_to_units(truth)
    units[rng.random((h, w)) < 0.2] = 0  # holes
    pred = np.clip(1.0 / truth / 2.2 + rng.normal(0, 0.01, (h, w)), 0, 1).astype(np.float32)
    mask = np.zeros((h, w), bool)
    mask[10:30, 20:50] = True
    return units, pred, mask


@pytest.mark.parametrize("fusion", ["replace", "fill"])
@pytest.mark.parametrize("with_mask", [True, False])
def test_a_unit_frame_fuses_to_what_its_float_metres_fuse_to(rng, fusion, with_mask):
    for _ in range(10):
        units, pred, mask = _scene(rng)
        mask = mask if with_mask else None
        metres = units_to_metres(units, 1000.0)
        a = process_frame(pred, mask, UnitDepth(units, 1000.0), fusion=fusion, want_points=False)
        b = process_frame(pred, mask, metres, fusion=fusion, want_points=False)
        assert a.alignment == b.alignment and a.fusion == b.fusion
        np.testing.assert_array_equal(a.fused_depth, b.fused_depth)
        np.testing.assert_array_equal(a.aligned_depth, b.aligned_depth)
        # the millimetres from the kept units are those of the whole float frame
        np.testing.assert_array_equal(a.fused.to_units(1000.0), depth_to_units(b.fused_depth, 1000.0))
        np.testing.assert_array_equal(b.fused.to_units(1000.0), depth_to_units(b.fused_depth, 1000.0))
        # and what fusion wrote is the aligned depth there, the rest the sensor's
        if mask is None:  # a depth-only model: the holes only, whatever was asked
            written = units == 0
        else:
            written = mask if fusion == "replace" else mask & (units == 0)
        np.testing.assert_array_equal(b.fused_depth[written], b.aligned_depth[written])
        keep = ~written & (units != 0)
        np.testing.assert_array_equal(b.fused_depth[keep], metres[keep])


def test_the_kept_units_are_used_only_at_their_own_scale(rng):
    units, pred, mask = _scene(rng)
    for scale in (5000.0, 1000.0):
        res = process_frame(pred, mask, UnitDepth(units, scale), want_points=False)
        np.testing.assert_array_equal(res.fused.to_units(1000.0), depth_to_units(res.fused_depth, 1000.0))
        np.testing.assert_array_equal(res.fused.to_units(scale), depth_to_units(res.fused_depth, scale))


def test_the_aligned_map_is_made_only_when_asked_and_equals_aligning_the_whole_map(rng):
    units, pred, mask = _scene(rng)
    gd = g.recover_glass_depth(pred, mask, UnitDepth(units, 1000.0))
    assert "aligned_depth" not in gd.__dict__  # not made by fusion
    np.testing.assert_array_equal(gd.aligned_depth, g.aligned_depth(pred, gd.alignment))
    assert gd.aligned_depth is gd.aligned_depth  # made once


@pytest.mark.parametrize("fmt", ["u16.zst", "png16", "jxl16"])
def test_a_fused_frame_encodes_to_the_millimetres_of_its_metres(rng, fmt):
    units, pred, mask = _scene(rng)
    res = process_frame(pred, mask, UnitDepth(units, 1000.0), want_points=False)
    lazy_meta, lazy_blob = encode_output("fused_depth", res.fused, fmt)
    meta, blob = encode_output("fused_depth", res.fused_depth.copy(), fmt)
    assert lazy_meta == meta
    np.testing.assert_array_equal(decode_output("fused_depth", lazy_meta, lazy_blob),
                                  decode_output("fused_depth", meta, blob))
    f32_meta, f32_blob = encode_output("fused_depth", res.fused, "f32.zst")  # a float encoding: the metres
    np.testing.assert_array_equal(decode_output("fused_depth", f32_meta, f32_blob), res.fused_depth)


def test_a_fused_frame_over_float_metres_makes_nan_where_the_sensor_is_invalid():
    sensor = np.array([[0.0, -1.0, np.inf, 2.0]], np.float32)
    fused = FusedDepth(sensor, g.valid_depth(sensor), np.array([3]), np.array([1.5], np.float32))
    np.testing.assert_array_equal(fused.metres(), [[np.nan, np.nan, np.nan, 1.5]])
    assert fused.metres() is fused.metres() and fused.shape == (1, 4)
    np.testing.assert_array_equal(fused.to_units(1000.0), [[0, 0, 0, 1500]])
    np.testing.assert_array_equal(np.asarray(fused, dtype=np.float64), fused.metres().astype(np.float64))


@pytest.mark.parametrize("top, scale", [(65531, 655.31), (65522, 655.22)])
def test_the_range_of_a_unit_frame_is_judged_on_its_float32_metres(top, scale):
    # at the 100 m bound float32 and float64 disagree: 65531 / 655.31 is 100.0 in float32 but above it in
    # float64, 65522 / 655.22 the other way round; the unit frame decides as its metres would
    raw = np.array([[0, top]], np.uint16)
    metres = units_to_metres(raw, scale)

    def refused(depth):
        try:
            check_sensor_depth(depth, (1, 2))
        except InputError:
            return True
        return False

    assert refused(UnitDepth(raw, scale)) == refused(metres) == (float(metres[0, 1]) > 100.0)


def test_a_scale_that_makes_the_readings_vanish_is_refused_as_too_close_without_a_warning():
    import warnings

    raw = np.array([[0, 65535]], np.uint16)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the float32 overflow of such a scale is expected, not a warning
        with pytest.raises(InputError, match="closer than 1 cm") as e:
            check_sensor_depth(UnitDepth(raw, 1e300), (1, 2))
    assert e.value.code == "bad_depth"


@pytest.mark.parametrize("output, fmt, value", [("mask", "png1", True), ("mask", "rle", True),
                                               ("fused_depth", "u16.zst", 1.5), ("fused_depth", "png16", 1.5),
                                               ("aligned_depth", "f32.zst", 1.5), ("glass_prob", "u16.zst", 1.0)])
def test_outputs_may_be_any_array_like(output, fmt, value):
    nested = [[value, value], [value, value]]
    meta, blob = encode_output(output, nested, fmt)
    assert meta["shape"] == [2, 2]
    np.testing.assert_array_equal(decode_output(output, meta, blob), np.full((2, 2), value))


# edge cases the mutation run of units.py found untested (docs/testing.md)


def test_the_depth_frames_are_arrays_to_numpy_without_copies_unless_asked():
    units = np.array([[0, 1500], [2000, 0]], np.uint16)
    for d in (UnitDepth(units, 1000.0), g._fuse(UnitDepth(units, 1000.0), lambda idx: np.full(idx.size, 3.0, np.float32),
                                                 np.array([[False, True], [False, False]]), "replace")[0]):
        m = d.metres()
        assert np.asarray(d) is m and np.asarray(d, dtype=np.float32) is m  # the kept metres themselves
        wider = np.asarray(d, dtype=np.float64)
        assert wider.dtype == np.float64 and np.array_equal(wider, m, equal_nan=True)
        copied = np.array(d)  # numpy asks for a copy
        assert copied is not m and copied.dtype == np.float32 and np.array_equal(copied, m, equal_nan=True)


def test_units_to_metres_at_the_edges_of_float32():
    top = float(np.finfo(np.float32).max)
    # a scale that puts the largest reading exactly at float32's maximum is finite, so it is taken
    assert units_to_metres(np.array([0, 1], np.uint16), 1 / top).tolist()[1] == top
    # a scale beyond float32's range (divided in float64) and one below it (only an empty frame passes)
    far = units_to_metres(np.array([0, 5000], np.uint16), 1e39)
    assert far.dtype == np.float32 and np.isnan(far[0]) and far[1] == np.float32(5e-36)
    near = units_to_metres(np.zeros(3, np.uint16), 1e-300)
    assert near.dtype == np.float32 and np.isnan(near).all()
    empty = units_to_metres(np.zeros((0, 4), np.uint16), 1000.0)
    assert empty.shape == (0, 4) and empty.dtype == np.float32
    assert UnitDepth(np.zeros((0, 4), np.uint16), 1000.0).top == 0


def test_depth_to_units_refuses_what_does_not_fit_without_a_warning():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a cast of NaN or of 65536 to uint16 warns (and is undefined)
        got = depth_to_units(np.array([np.nan, np.inf, -1.0, 0.0, 65.535, 65.5357, 65.536, 70.0], np.float32))
    assert got.tolist() == [0, 0, 0, 0, 65535, 0, 0, 0]


def test_units_at_other_scales_and_the_default_scale():
    units = np.array([[0, 1500], [2001, 7]], np.uint16)
    d = UnitDepth(units, 5000.0)
    np.testing.assert_array_equal(d.to_units(), d.to_units(1000.0))
    np.testing.assert_array_equal(d.to_units(2000.0), depth_to_units(d.metres(), 2000.0))
    fused = g._fuse(d, lambda idx: np.full(idx.size, 1.25, np.float32), units == 7, "replace")[0]
    np.testing.assert_array_equal(fused.to_units(), fused.to_units(1000.0))
    np.testing.assert_array_equal(fused.to_units(2000.0), depth_to_units(fused.metres(), 2000.0))
    # a fused frame over float64 metres is float32 metres too
    over_floats = g._fuse(units_to_metres(units, 1000.0).astype(np.float64), lambda idx: np.ones(idx.size, np.float32),
                          units == 7, "replace")[0]
    assert over_floats.metres().dtype == np.float32


@pytest.mark.parametrize("raw", [np.zeros((2, 2, 2), np.uint16), np.zeros((2, 2), np.int16),
                                 np.zeros((2, 2), np.uint32), np.zeros((2, 2), np.float32)])
def test_unit_depth_refuses_other_frames_as_bad_depth(raw):
    with pytest.raises(InputError) as e:
        UnitDepth(raw, 1000.0)
    assert e.value.code == "bad_depth" and "2-D uint8 or uint16" in str(e.value)
