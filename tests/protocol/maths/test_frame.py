"""Per-frame post-processing (protocol/silica_protocol/maths/frame.py): which sensor depths are refused and why, what is
made invalid, and what ``process_frame`` hands back for each combination of inputs. Expectations are
computed here from the inputs (numpy least squares, the pinhole model), not with the module's helpers."""

from __future__ import annotations

import numpy as np
import pytest

from silica_protocol.errors import InputError
from silica_protocol.maths.frame import MAX_SENSOR_DEPTH_M, MIN_SENSOR_DEPTH_M, check_sensor_depth, process_frame
from silica_protocol.maths.geometry import Intrinsics

H, W = 12, 16


def refused(depth, hw=(H, W)) -> InputError:
    with pytest.raises(InputError) as ei:
        check_sensor_depth(np.asarray(depth), hw)
    return ei.value


def test_the_limits():
    assert (MAX_SENSOR_DEPTH_M, MIN_SENSOR_DEPTH_M) == (100.0, 0.01)


def test_wrong_shapes_are_refused():
    e = refused(np.ones((2, 3, 4)))
    assert (e.code, str(e)) == ("bad_depth", "depth must be 2-D [H, W], got shape (2, 3, 4)")
    e = refused(np.ones((H, W + 1)))
    assert (e.code, str(e)) == ("shape_mismatch", "depth is 17x12 but the image is 16x12; send depth registered to "
                                                  "the image at the same size")


def test_absurd_depths_are_refused_with_the_reason():
    d = np.full((H, W), 2.0, np.float32)
    d[0, 0] = -0.5
    assert (refused(d).code, str(refused(d))) == ("bad_depth",
                                                  "depth has negative values (use 0 or NaN for invalid pixels)")
    d[0, 0] = 100.5
    assert (refused(d).code, str(refused(d))) == ("bad_depth", "depth has values above 100.0 m: wrong depth_scale?")
    near = np.full((H, W), 0.005, np.float32)
    near[1, 1] = 0.0  # no reading
    e = refused(near)
    assert (e.code, str(e)) == ("bad_depth", "every depth reading is closer than 1 cm (the farthest is 0.005 m): "
                                             "wrong depth_scale?")


def test_the_limits_themselves_are_accepted():
    d = np.full((H, W), 2.0, np.float32)
    d[0, 0], d[0, 1] = 100.0, 0.0
    out = check_sensor_depth(d, (H, W))
    assert out[0, 0] == 100.0 and np.isnan(out[0, 1])
    edge = np.full((H, W), 0.0101, np.float32)
    assert (check_sensor_depth(edge, (H, W)) == np.float32(0.0101)).all()  # just over 1 cm: readings
    assert np.isnan(check_sensor_depth(np.zeros((H, W)), (H, W))).all()  # no readings at all: nothing to refuse


def test_invalid_readings_become_nan_and_the_rest_is_kept():
    d = np.full((H, W), 1.5, np.float64)
    d[0, :4] = [0.0, np.nan, np.inf, -np.inf]
    d[1, 0] = -0.0
    out = check_sensor_depth(d, (H, W))
    assert out.dtype == np.float32 and out.shape == (H, W)
    assert np.isnan(out[0, :4]).all() and np.isnan(out[1, 0])  # 0, NaN, +-inf: no reading
    assert (out[2:] == 1.5).all() and out[0, 4] == 1.5
    only_inf = np.full((H, W), 3.0, np.float32)
    only_inf[0, 0] = np.inf  # the readings are finite but for one infinity: the others are judged alone
    out = check_sensor_depth(only_inf, (H, W))
    assert np.isnan(out[0, 0]) and (out[1:] == 3.0).all()
    assert np.isnan(check_sensor_depth(np.full((H, W), np.inf), (H, W))).all()  # no finite reading at all
    close = np.full((H, W), np.inf, np.float32)
    close[0, 0] = 0.005  # the one finite reading is too close: judged without the infinities
    assert str(refused(close)).startswith("every depth reading is closer than 1 cm (the farthest is 0.005 m)")
    mm = (np.arange(H * W).reshape(H, W) % 50 + 20).astype(np.uint16)  # integers are converted
    assert check_sensor_depth(mm, (H, W)).dtype == np.float32
    assert np.isnan(check_sensor_depth(np.full((H, W), np.nan), (H, W))).all()
    empty = check_sensor_depth(np.zeros((0, 0), np.float32), (0, 0))
    assert empty.shape == (0, 0) and empty.dtype == np.float32


def test_copy_or_in_place():
    d = np.full((H, W), 2.0, np.float32)
    d[0, 0] = 0.0
    out = check_sensor_depth(d, (H, W))
    assert out is not d and d[0, 0] == 0.0 and np.isnan(out[0, 0])  # the caller's array is untouched
    same = check_sensor_depth(d, (H, W), copy=False)
    assert same is d and np.isnan(d[0, 0])  # made NaN in place


# ----------------------------------------------------------------------------------------------
# process_frame


def scene(rng):
    """A disparity map, a glass mask (columns 6:10) and a sensor that reads about 1 / (0.5 d + 0.2), with holes."""
    disp = rng.uniform(0.1, 0.9, (H, W)).astype(np.float32)
    mask = np.zeros((H, W), bool)
    mask[:, 6:10] = True
    sensor = (1.0 / (0.5 * disp.astype(np.float64) + 0.2) * rng.uniform(0.97, 1.03, (H, W))).astype(np.float32)
    sensor[0, :3] = np.nan  # holes outside glass
    sensor[5, 7] = np.nan  # and one inside
    sensor[:, 8] = 9.0  # the sensor sees through glass: wrong readings there
    return disp, mask, sensor


def test_no_sensor_depth_no_metric_outputs(rng):
    disp, mask, _ = scene(rng)
    r = process_frame(disp, mask, None, Intrinsics(10, 10, 8, 6))
    assert (r.alignment, r.aligned_depth, r.fused_depth, r.points, r.fusion) == (None, None, None, None, None)


def test_the_frame_through_fit_fusion_and_points(rng):
    disp, mask, sensor = scene(rng)
    k = Intrinsics(20.0, 22.0, 7.5, 5.25)
    r = process_frame(disp, mask, sensor, k)
    has = np.isfinite(sensor)
    use = has & ~mask
    a = np.stack([disp[use].astype(np.float64), np.ones(use.sum())], 1)
    (s, t), *_ = np.linalg.lstsq(a, 1.0 / sensor[use].astype(np.float64), rcond=None)
    assert r.alignment.ok and r.alignment.points_used == use.sum()
    assert (r.alignment.scale, r.alignment.shift) == (pytest.approx(s, rel=1e-6), pytest.approx(t, rel=1e-6))
    aligned = 1.0 / (s * disp.astype(np.float64) + t)
    np.testing.assert_allclose(r.aligned_depth, aligned, rtol=1e-5)
    fused = np.where(mask, aligned, np.where(has, sensor, np.nan))
    np.testing.assert_allclose(r.fused_depth, fused, rtol=1e-5)
    assert r.fusion == {"mode": "replace", "kept": int(use.sum()), "replaced": int((has & mask).sum()),
                        "filled": int((~has & mask).sum()), "invalidated": 0}
    v, u = np.nonzero(np.isfinite(fused))
    z = fused[v, u]
    np.testing.assert_allclose(r.points, np.stack([(u - 7.5) * z / 20.0, (v - 5.25) * z / 22.0, z], 1), rtol=1e-5,
                               atol=1e-6)
    # every other row and column
    r2 = process_frame(disp, mask, sensor, k, point_stride=2)
    sub = np.isfinite(fused[::2, ::2])
    assert len(r2.points) == sub.sum()
    # no points without intrinsics, or when not wanted
    assert process_frame(disp, mask, sensor).points is None
    assert process_frame(disp, mask, sensor, k, want_points=False).points is None


def test_fill_keeps_every_reading_and_no_mask_means_fill(rng):
    disp, mask, sensor = scene(rng)
    r = process_frame(disp, mask, sensor, fusion="fill")
    has = np.isfinite(sensor)
    assert r.fusion["mode"] == "fill" and r.fusion["replaced"] == 0 and r.fusion["filled"] == int((~has & mask).sum())
    np.testing.assert_array_equal(r.fused_depth[has], sensor[has])
    nomask = process_frame(disp, None, sensor, fusion="replace")  # a depth-only model: only holes are filled
    assert nomask.fusion["mode"] == "fill" and nomask.fusion["replaced"] == 0
    assert nomask.alignment.points_used == has.sum()  # the fit uses every reading, glass included
    np.testing.assert_array_equal(nomask.fused_depth[has], sensor[has])
    assert np.isfinite(nomask.fused_depth).all()


def test_options_reach_the_fit(rng):
    disp, mask, sensor = scene(rng)
    unfiltered = process_frame(disp, mask, sensor, use_mask_filter=False)
    assert unfiltered.alignment.points_used == int(np.isfinite(sensor).sum())  # glass included in the fit
    few = np.full((H, W), np.nan, np.float32)
    few[0, :10] = sensor[0, 3:13]
    assert not process_frame(disp, None, few).alignment.ok  # 10 readings: fewer than the default 100
    assert process_frame(disp, None, few, min_points=5).alignment.ok
    depth_space = process_frame(1.0 - disp, mask, sensor, space="depth")
    assert depth_space.alignment.space == "depth"


def test_a_principal_point_outside_the_image_is_refused_before_anything(rng):
    disp, mask, sensor = scene(rng)
    with pytest.raises(InputError) as ei:
        process_frame(disp, mask, sensor, Intrinsics(10, 10, W + 1, 3))  # cx beyond the 16 columns
    assert ei.value.code == "bad_intrinsics"
    process_frame(disp, mask, sensor, Intrinsics(10, 10, W, H))  # the far corner itself is inside
    with pytest.raises(InputError):
        process_frame(disp, mask, sensor, Intrinsics(10, 10, 3, H + 1))
