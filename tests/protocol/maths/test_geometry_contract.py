"""Metric depth for glass (protocol/silica_protocol/maths/geometry.py) through its public functions, on small cases
whose answers are worked out here (numpy least squares, the pinhole model written out): every refusal and
its message, the boundaries (the minimum number of points, positive scale, the principal point on the
image's edge, max_depth), the alignment document both ways, fusion and its counts, and the PLY bytes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from silica_protocol.errors import InputError
from silica_protocol.maths.geometry import (
    DEFAULT_MIN_POINTS,
    FUSION_MODES,
    Alignment,
    Intrinsics,
    aligned_depth,
    backproject,
    depth_to_disparity,
    disparity_to_depth,
    fit_scale_shift,
    fuse_depth,
    fusion_counts,
    ply_bytes,
    points_colors,
    recover_glass_depth,
    valid_depth,
    write_ply,
)

pytestmark = pytest.mark.usefixtures("cpu_path")  # each test on the compiled loops and on numpy's


def refused(call) -> InputError:
    with pytest.raises(InputError) as ei:
        call()
    return ei.value


# ----------------------------------------------------------------------------------------------
# intrinsics


@pytest.mark.parametrize("vals,message", [
    ((float("nan"), 1, 1, 1), "intrinsics must be finite numbers"),
    ((1, 1, float("inf"), 1), "intrinsics must be finite numbers"),
    ((0, 1, 1, 1), "intrinsics fx and fy must be positive"),
    ((1, -1, 1, 1), "intrinsics fx and fy must be positive"),
])
def test_bad_intrinsics(vals, message):
    e = refused(lambda: Intrinsics(*vals))
    assert (e.code, str(e)) == ("bad_intrinsics", message)


def test_intrinsics_text():
    assert Intrinsics.parse(" 921 , 922.5,642,359 ") == Intrinsics(921.0, 922.5, 642.0, 359.0)
    for bad in ("1,2,3", "1,2,3,4,5", "1_0,2,3,4"):
        e = refused(lambda: Intrinsics.parse(bad))
        assert (e.code, str(e)) == ("bad_intrinsics", "intrinsics must be four numbers 'fx,fy,cx,cy'")
    e = refused(lambda: Intrinsics.parse("a,2,3,4"))
    assert (e.code, str(e)) == ("bad_intrinsics", "intrinsics are not numbers: 'a,2,3,4'")


def test_the_principal_point_may_lie_anywhere_on_the_image_including_its_edges():
    k = Intrinsics(100, 100, 160, 90)
    k.check_image(90, 160)  # on the far corner
    Intrinsics(100, 100, 0, 0).check_image(90, 160)  # on the near one
    e = refused(lambda: Intrinsics(100, 100, 160, 90).check_image(160, 90))  # height and width swapped
    assert (e.code, str(e)) == ("bad_intrinsics", "principal point (160, 90) lies outside the 90x160 image")
    for k in (Intrinsics(1, 1, -0.5, 10), Intrinsics(1, 1, 10, -0.5), Intrinsics(1, 1, 160.5, 10),
              Intrinsics(1, 1, 10, 90.5)):
        with pytest.raises(InputError):
            k.check_image(90, 160)


def test_scaled_intrinsics():
    assert Intrinsics(100, 200, 50, 40).scaled(0.5, 0.25) == Intrinsics(50, 50, 25, 10)


# ----------------------------------------------------------------------------------------------
# alignment document


def test_alignment_document_both_ways():
    ok = Alignment(0.5, 0.25, 1200, 0.01, True, None, "depth")
    assert ok.to_dict() == {"scale": 0.5, "shift": 0.25, "points_used": 1200, "residual_rms": 0.01, "ok": True,
                            "reason": None, "space": "depth"}
    assert Alignment.from_dict(ok.to_dict()) == ok
    no = Alignment(float("nan"), float("nan"), 3, float("inf"), False, "too few")
    d = no.to_dict()
    assert (d["scale"], d["shift"], d["residual_rms"], d["space"]) == (None, None, None, "disparity")
    back = Alignment.from_dict(d)
    assert math.isnan(back.scale) and math.isnan(back.shift) and math.isnan(back.residual_rms)
    assert (back.points_used, back.ok, back.reason, back.space) == (3, False, "too few", "disparity")
    assert Alignment.from_dict(None) is None and Alignment.from_dict({}) is None
    sparse = Alignment.from_dict({"scale": "2", "ok": 1})  # an older server's fields only
    assert (sparse.scale, sparse.points_used, sparse.ok, sparse.space) == (2.0, 0, True, "disparity")
    assert math.isnan(sparse.shift)


# ----------------------------------------------------------------------------------------------
# depth and disparity


def test_valid_depth_and_its_inverses():
    d = np.array([[2.0, 0.0, -1.0, np.nan, np.inf, 0.5]], np.float32)
    assert valid_depth(d).tolist() == [[True, False, False, False, False, True]]
    disp = depth_to_disparity(d)
    assert disp.dtype == np.float32 and disp[0, 0] == 0.5 and disp[0, 5] == 2.0 and np.isnan(disp[0, 1:5]).all()
    back = disparity_to_depth(np.array([[0.5, 0.0, -2.0, np.nan, np.inf, 4.0]]))
    assert back.dtype == np.float32 and back[0, 0] == 2.0 and back[0, 5] == 0.25 and np.isnan(back[0, 1:5]).all()


# ----------------------------------------------------------------------------------------------
# the fit


def plane(n_rows: int = 12, n_cols: int = 16, seed: int = 3):
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.1, 0.9, (n_rows, n_cols)).astype(np.float32)
    sensor = (1.0 / (0.6 * d.astype(np.float64) + 0.3) * rng.uniform(0.98, 1.02, d.shape)).astype(np.float32)
    return d, sensor


def numpy_fit(x, y):
    a = np.stack([np.asarray(x, np.float64), np.ones(np.size(x))], 1)
    (s, t), *_ = np.linalg.lstsq(a, np.asarray(y, np.float64), rcond=None)
    return s, t, float(np.sqrt(np.mean((a @ [s, t] - y) ** 2)))


def test_the_fit_is_least_squares_on_the_pixels_it_may_use():
    d, sensor = plane()
    sensor[0, :4] = [0.0, np.nan, -1.0, np.inf]  # no readings
    d[1, 0] = np.nan  # no prediction
    exclude = np.zeros(d.shape, bool)
    exclude[:, 10:] = True
    al = fit_scale_shift(d, sensor, exclude)
    use = np.isfinite(sensor) & (sensor > 0) & np.isfinite(d) & ~exclude
    s, t, r = numpy_fit(d[use], 1.0 / sensor[use].astype(np.float64))
    assert al.ok and al.reason is None and al.space == "disparity" and al.points_used == use.sum()
    assert (al.scale, al.shift, al.residual_rms) == (pytest.approx(s, rel=1e-5), pytest.approx(t, rel=1e-5),
                                                     pytest.approx(r, rel=1e-3))
    dep = fit_scale_shift(1.0 - d, sensor, exclude, space="depth")  # the fit targets the depth itself
    s, t, r = numpy_fit(1.0 - d[use], sensor[use])
    assert dep.space == "depth" and (dep.scale, dep.shift) == (pytest.approx(s, rel=1e-5), pytest.approx(t, rel=1e-5))
    given = fit_scale_shift(d, sensor, exclude, valid=valid_depth(sensor) & (np.arange(16) < 5))  # a caller's mask
    assert given.points_used == (use & (np.arange(16) < 5)).sum()


def test_the_minimum_number_of_points():
    assert DEFAULT_MIN_POINTS == 100
    d, sensor = plane(10, 10)
    assert fit_scale_shift(d, sensor).ok  # exactly 100: enough
    sensor[0, 0] = np.nan
    al = fit_scale_shift(d, sensor)
    assert (al.ok, al.points_used, al.reason) == (False, 99, "too few valid background points (99 < 100)")
    assert math.isnan(al.scale) and math.isnan(al.shift) and math.isnan(al.residual_rms)
    two = np.full((1, 5), np.nan, np.float32)
    two[0, :2] = [2.0, 1.0]
    assert fit_scale_shift(np.array([[0.2, 0.4, 0.5, 0.6, 0.7]]), two, min_points=2).ok
    one = fit_scale_shift(np.array([[0.2, 0.4, 0.5, 0.6, 0.7]]), np.where(np.arange(5) == 0, 1.0, np.nan)[None],
                          min_points=1)
    assert not one.ok and one.reason == "too few valid background points (1 < 1)"  # never fewer than two


def test_degenerate_fits_are_refused_with_the_reason():
    d, sensor = plane()
    flat = fit_scale_shift(np.full(d.shape, 0.5, np.float32), sensor)
    assert (flat.ok, flat.reason) == (False, "degenerate fit: prediction is constant over the valid points")
    assert math.isnan(flat.scale) and flat.points_used == d.size
    backwards = fit_scale_shift(1.0 - d, sensor)  # nearer where the sensor says farther: a negative scale
    assert not backwards.ok and backwards.scale < 0 and np.isfinite(backwards.shift)
    assert backwards.reason == f"degenerate fit: non-positive scale ({backwards.scale:.4g})"
    assert backwards.residual_rms > 0


def test_shape_and_space_are_checked():
    d, sensor = plane()
    e = refused(lambda: fit_scale_shift(d, sensor[:, :5]))
    assert (e.code, str(e)) == ("shape_mismatch", "arrays must share one 2-D shape [H, W]: pred_disparity=(12, 16), "
                                                  "sensor_depth=(12, 5)")
    e = refused(lambda: fit_scale_shift(d[None], sensor[None]))
    assert e.code == "shape_mismatch"
    e = refused(lambda: fit_scale_shift(d, sensor, space="metres"))
    assert str(e) == "space must be 'disparity' or 'depth', got 'metres'"


# ----------------------------------------------------------------------------------------------
# aligned depth and fusion


def test_aligned_depth():
    d = np.array([[0.2, 0.5, -1.0, np.nan]], np.float32)
    al = Alignment(2.0, 0.1, 100, 0.0, True)
    out = aligned_depth(d, al)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out[0, :2], [1 / 0.5, 1 / 1.1], rtol=1e-6)
    assert np.isnan(out[0, 2:]).all()  # 1 / (-1.9) and NaN: no depth
    dep = aligned_depth(d, Alignment(2.0, 0.1, 100, 0.0, True, space="depth"))
    np.testing.assert_allclose(dep[0, :2], [0.5, 1.1], rtol=1e-6)
    assert np.isnan(dep[0, 2:]).all()
    assert np.isnan(aligned_depth(d, Alignment(2.0, 0.1, 100, 0.0, False))).all()  # refused: nothing
    assert np.isnan(aligned_depth(np.array([[np.inf]]), Alignment(1.0, 0.5, 9, 0.0, True, space="depth"))).all()


def scene():
    sensor = np.array([[1.0, 2.0, np.nan, 4.0, 0.0, 3.0]], np.float32)
    aligned = np.array([[1.5, 2.0, 2.5, np.nan, 5.0, 6.0]], np.float32)
    mask = np.array([[False, True, True, True, True, False]])
    return sensor, aligned, mask


def test_fusion_replace_fill_and_without_a_mask():
    sensor, aligned, mask = scene()
    r = fuse_depth(sensor, aligned, mask)
    np.testing.assert_array_equal(r, [[1.0, 2.0, 2.5, np.nan, 5.0, 3.0]])  # the mask takes the model's depth
    f = fuse_depth(sensor, aligned, mask, mode="fill")
    np.testing.assert_array_equal(f, [[1.0, 2.0, 2.5, 4.0, 5.0, 3.0]])  # readings kept, holes filled
    n = fuse_depth(sensor, aligned, None)
    np.testing.assert_array_equal(n, [[1.0, 2.0, 2.5, 4.0, 5.0, 3.0]])  # no mask: only the holes
    assert r.dtype == f.dtype == n.dtype == np.float32
    assert FUSION_MODES == ("replace", "fill")
    e = refused(lambda: fuse_depth(sensor, aligned, mask, mode="blend"))
    assert (e.code, str(e)) == ("bad_parameter", "fusion must be one of replace, fill, got 'blend'")
    assert refused(lambda: fuse_depth(sensor, aligned[:, :3], mask)).code == "shape_mismatch"


def test_recover_counts_every_pixel():
    d = np.linspace(0.1, 0.9, 12 * 16, dtype=np.float32).reshape(12, 16)
    sensor = (1.0 / (0.5 * d + 0.2)).astype(np.float32)
    sensor[:, 3] *= 1.01  # not exactly what the fit gives: replaced readings differ from the fused ones
    mask = np.zeros(d.shape, bool)
    mask[:, :4] = True
    sensor[0, 0] = np.nan  # a hole inside the glass
    g = recover_glass_depth(d, mask, sensor)
    has = np.isfinite(sensor)
    same = int((has & mask & (g.fused_depth == sensor)).sum())  # a model depth equal to the reading it replaced
    assert g.fusion == "replace" and g.alignment.ok and g.alignment.points_used == (has & ~mask).sum()
    assert g.counts == {"kept": int((has & ~mask).sum()) + same, "replaced": int((has & mask).sum()) - same,
                        "filled": 1, "invalidated": 0}
    assert sum(g.counts.values()) == d.size
    unfiltered = recover_glass_depth(d, mask, sensor, use_mask_filter=False)
    assert unfiltered.alignment.points_used == has.sum()
    nomask = recover_glass_depth(d, None, sensor, fusion="fill")
    assert nomask.fusion == "fill" and nomask.counts == {"kept": int(has.sum()), "replaced": 0, "filled": 1,
                                                          "invalidated": 0}
    refusal = recover_glass_depth(d, mask, sensor, min_points=10 ** 6)  # a refused fit invalidates glass readings
    assert not refusal.alignment.ok and refusal.counts["invalidated"] == int((has & mask).sum())
    assert np.isnan(refusal.fused_depth[mask]).all()
    depth_space = recover_glass_depth(1.0 - d, mask, sensor, space="depth")
    assert depth_space.alignment.space == "depth"


def test_fusion_counts_of_any_two_maps():
    sensor, aligned, mask = scene()
    fused = fuse_depth(sensor, aligned, mask)
    assert fusion_counts(sensor, fused) == {"kept": 3, "replaced": 0, "filled": 2, "invalidated": 1}
    assert fusion_counts(sensor, np.array([[1.0, 2.5, np.nan, 4.0, np.nan, np.nan]])) == {
        "kept": 2, "replaced": 1, "filled": 0, "invalidated": 1}


# ----------------------------------------------------------------------------------------------
# points


def test_backproject_through_asymmetric_intrinsics():
    depth = np.full((3, 4), np.nan, np.float32)
    depth[0, 1], depth[2, 3], depth[1, 0], depth[2, 0] = 2.0, 4.0, 1.0, 9.0
    k = Intrinsics(10.0, 20.0, 1.5, 0.5)
    pts = backproject(depth, k)
    want = [[(1 - 1.5) * 2 / 10, (0 - 0.5) * 2 / 20, 2], [(0 - 1.5) * 1 / 10, (1 - 0.5) * 1 / 20, 1],
            [(0 - 1.5) * 9 / 10, (2 - 0.5) * 9 / 20, 9], [(3 - 1.5) * 4 / 10, (2 - 0.5) * 4 / 20, 4]]
    np.testing.assert_allclose(pts, want, rtol=1e-6)  # row-major order
    assert pts.dtype == np.float32
    np.testing.assert_allclose(backproject(depth, k, max_depth=4.0)[:, 2], [2, 1, 4])  # 4 m itself is kept
    strided = backproject(depth, k, stride=2)  # rows 0, 2 and columns 0, 2: only (2, 0)
    np.testing.assert_allclose(strided, [[(0 - 1.5) * 9 / 10, (2 - 0.5) * 9 / 20, 9]], rtol=1e-6)
    e = refused(lambda: backproject(depth[None], k))
    assert str(e) == "depth must be 2-D [H, W], got shape (1, 3, 4)"
    assert str(refused(lambda: backproject(depth, k, stride=0))) == "stride must be >= 1"


def test_point_colours_follow_the_points():
    depth = np.array([[1.0, np.nan, 2.0], [0.0, 3.0, 4.0]], np.float32)
    image = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    np.testing.assert_array_equal(points_colors(image, depth), image[[0, 0, 1, 1], [0, 2, 1, 2]])
    np.testing.assert_array_equal(points_colors(image, depth, stride=2), image[[0, 0], [0, 2]])


def test_ply_bytes(tmp_path):
    pts = np.array([[1.0, 2.0, 3.0], [-1.0, 0.5, 2.0]], np.float32)
    cols = np.array([[255, 0, 10], [1, 2, 3]], np.uint8)
    data = ply_bytes(pts, cols)
    header = (b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
              b"property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    assert data.startswith(header) and len(data) == len(header) + 2 * 15
    rec = np.frombuffer(data[len(header):], dtype=[("p", "<f4", 3), ("c", "u1", 3)])
    np.testing.assert_array_equal(rec["p"], pts)
    np.testing.assert_array_equal(rec["c"], cols)
    plain = ply_bytes(pts)
    assert plain.endswith(pts.astype("<f4").tobytes()) and b"red" not in plain and b"element vertex 2\n" in plain
    write_ply(tmp_path / "p.ply", pts, cols)
    assert (tmp_path / "p.ply").read_bytes() == data
    assert str(refused(lambda: ply_bytes(pts[:, :2]))) == "points must be [N, 3], got (2, 2)"
    assert str(refused(lambda: ply_bytes(pts[0]))) == "points must be [N, 3], got (3,)"
    assert str(refused(lambda: ply_bytes(pts, cols[:1]))) == "colors must be [N, 3] like points, got (1, 3)"


# ----------------------------------------------------------------------------------------------
# edge cases the mutation run found untested (docs/testing.md)


def test_intrinsics_fy_zero_is_refused():
    e = refused(lambda: Intrinsics(1, 0, 1, 1))
    assert str(e) == "intrinsics fx and fy must be positive"


def test_the_fit_on_a_large_offset_with_a_small_spread():
    """Centring must be exact where the values sit far from 0 with a spread of a few ulps' hundreds: the
    normal equations on uncentred or wrongly centred values lose the scale there."""
    k = np.arange(1000)
    x = (1000.0 + 1e-3 * ((k * 7919) % 1000) / 1000.0 * 40).astype(np.float32).reshape(25, 40)
    depth = (100.0 + 0.5 * (x.astype(np.float64) - 1000.0) + 1e-5 * np.sin(k).reshape(25, 40)).astype(np.float32)
    al = fit_scale_shift(x, depth, space="depth")
    s, t, r = numpy_fit(x.ravel(), depth.ravel().astype(np.float64))
    assert al.ok and al.scale == pytest.approx(s, rel=1e-6) and al.shift == pytest.approx(t, rel=1e-7)
    assert al.residual_rms == pytest.approx(r, rel=1e-3)  # about 1e-5 m: a remainder of the mean would show


def test_a_prediction_that_varies_by_a_few_ulps_is_constant():
    x = np.full((10, 10), 0.5, np.float32)
    x[:, ::2] = np.nextafter(np.float32(0.5), np.float32(1.0), dtype=np.float32)  # 1 ulp, on half the points
    x[:, ::4] += np.float32(2 * 5.96e-8)
    d, sensor = plane(10, 10)
    al = fit_scale_shift(x, sensor)
    assert (al.ok, al.reason) == (False, "degenerate fit: prediction is constant over the valid points")


def test_every_refusal_keeps_the_space_and_the_count():
    d, sensor = plane()
    flat = fit_scale_shift(np.full(d.shape, 0.5, np.float32), sensor, space="depth")
    assert (flat.space, flat.points_used) == ("depth", d.size)
    assert math.isnan(flat.scale) and math.isnan(flat.shift) and math.isnan(flat.residual_rms)
    few = fit_scale_shift(d, sensor, space="depth", min_points=d.size + 1)
    assert (few.ok, few.space, few.points_used) == (False, "depth", d.size)
    back = fit_scale_shift(d, sensor, space="depth")  # depth rises as disparity falls: a negative scale in depth
    assert (back.ok, back.space, back.points_used) == (False, "depth", d.size) and back.scale < 0
    level = fit_scale_shift(d, np.full(d.shape, 2.0, np.float32))  # a flat wall: scale exactly 0
    assert (level.ok, level.scale, level.reason) == (False, 0.0, "degenerate fit: non-positive scale (0)")


def test_masks_and_exclusions_may_be_integers_and_must_fit():
    d, sensor = plane()
    ex = np.zeros(d.shape, np.uint8)
    ex[:, 10:] = 1
    assert fit_scale_shift(d, sensor, ex) == fit_scale_shift(d, sensor, ex.astype(bool))
    e = refused(lambda: fit_scale_shift(d, sensor, ex[:, :5]))
    assert str(e) == "arrays must share one 2-D shape [H, W]: pred_disparity=(12, 16), sensor_depth=(12, 16), " \
                     "exclude=(12, 5)"
    s, a, m = scene()
    np.testing.assert_array_equal(fuse_depth(s, a, m.astype(np.uint8)), fuse_depth(s, a, m))
    np.testing.assert_array_equal(fuse_depth(s, a, m.astype(np.uint8), mode="fill"), fuse_depth(s, a, m, mode="fill"))
    for bad in (dict(sensor_depth=s[:, :3]), dict(mask=m[:, :3])):
        args = {"sensor_depth": s, "aligned": a, "mask": m, **bad}
        e = refused(lambda: fuse_depth(args["sensor_depth"], a, args["mask"]))
        assert str(e) == "arrays must share one 2-D shape [H, W]: " + ", ".join(
            f"{k}={np.shape(v)}" for k, v in args.items())


def test_outputs_are_float32_whatever_comes_in():
    s, a, m = scene()
    assert fuse_depth(s.astype(np.float64), a, m).dtype == np.float32
    assert fuse_depth(s.astype(np.float64), a.astype(np.float64), None, mode="fill").dtype == np.float32
    refused_fit = Alignment(float("nan"), float("nan"), 0, float("nan"), False)
    assert aligned_depth(np.zeros((2, 2)), refused_fit).dtype == np.float32
    assert aligned_depth(np.zeros((2, 2)), Alignment(1.0, 1.0, 9, 0.0, True)).dtype == np.float32


def test_a_fit_that_reaches_zero_gives_no_depth_and_no_warnings():
    import warnings

    d = np.array([[0.5, 1.0]], np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = aligned_depth(d, Alignment(1.0, -0.5, 9, 0.0, True))  # s * d + t = 0 at the first pixel
        dep = aligned_depth(d, Alignment(1.0, -0.5, 9, 0.0, True, space="depth"))
    assert np.isnan(out[0, 0]) and out[0, 1] == 2.0
    assert np.isnan(dep[0, 0]) and dep[0, 1] == 0.5


def test_max_depth_keeps_dropping_invalid_pixels():
    depth = np.array([[0.0, -1.0, np.nan, 1.0, 5.0]], np.float32)
    pts = backproject(depth, Intrinsics(1, 1, 0, 0), max_depth=2.0)
    np.testing.assert_array_equal(pts, [[3.0, 0.0, 1.0]])


def test_recover_returns_the_aligned_map_it_fused():
    d, sensor = plane()
    mask = np.zeros(d.shape, bool)
    mask[3:6, 4:9] = True
    g = recover_glass_depth(d, mask, sensor)
    np.testing.assert_array_equal(g.aligned_depth, aligned_depth(d, g.alignment))
    np.testing.assert_array_equal(g.fused_depth, fuse_depth(sensor, g.aligned_depth, mask))


# ----------------------------------------------------------------------------------------------
# what the mutation run (issue 17) showed no test pinned


def test_float64_maps_are_taken_as_float32():
    """Maps are float32: a float64 value that float32 cannot hold is what float32 makes of it (1e-50 is 0:
    invalid, never an infinite disparity; 1e39 is inf: invalid)."""
    d = np.array([[1e-50, 2.0, 1e39, 4.0]])
    with np.errstate(over="ignore"):
        np.testing.assert_array_equal(depth_to_disparity(d), [[np.nan, 0.5, np.nan, 0.25]])
        np.testing.assert_array_equal(disparity_to_depth(d), [[np.nan, 0.5, np.nan, 0.25]])
        np.testing.assert_array_equal(backproject(d, Intrinsics(1, 1, 0, 0)), [[1 * 2.0, 0, 2.0], [3 * 4.0, 0, 4.0]])


def test_float64_inputs_give_what_their_float32_copies_give():
    """The alignment and the point cloud of float64 arrays are those of their float32 copies, to the bit
    (the service's maps are float32; a caller's float64 arrays must not fit or project differently)."""
    rng = np.random.default_rng(11)
    pred = rng.random((30, 40))
    sensor = 1.0 / (0.7 * pred + 0.2 + rng.normal(0, 0.01, pred.shape))
    mask = np.zeros(pred.shape, bool)
    mask[5:15, 10:30] = True
    for space in ("disparity", "depth"):
        for exclude in (None, mask):
            a = fit_scale_shift(pred, sensor, exclude, space=space)
            b = fit_scale_shift(pred.astype(np.float32), sensor.astype(np.float32), exclude, space=space)
            assert a == b and np.isfinite(a.scale) and a.residual_rms > 0  # (in depth space: a negative scale)
    k = Intrinsics(51.3, 47.9, 19.7, 14.2)
    np.testing.assert_array_equal(backproject(sensor, k), backproject(sensor.astype(np.float32), k))
    np.testing.assert_array_equal(depth_to_disparity(sensor), depth_to_disparity(sensor.astype(np.float32)))
    np.testing.assert_array_equal(disparity_to_depth(pred), disparity_to_depth(pred.astype(np.float32)))


def test_a_prediction_whose_spread_is_exactly_at_the_degenerate_bound_is_refused():
    """``sum((x - mean)^2) <= 1e-12 * n`` is degenerate, the bound included: 817 values (408 opposite pairs
    and a zero) whose squares sum, exactly, to the float64 ``1e-12 * 817``."""
    from fractions import Fraction

    n = 817
    bound = 1e-12 * n
    m, e = math.frexp(bound)
    mant, exp = int(m * 2**53), e - 53  # bound = mant * 2**exp exactly
    while mant % 2 == 0:
        mant, exp = mant // 2, exp + 1
    if (exp - 1) % 2:  # bound = 2 * h**2 * s with h a power of two and s an integer
        mant, exp = mant * 2, exp - 1
    h, s = 2.0 ** ((exp - 1) // 2), mant
    terms = []
    while s:  # s as a sum of squares (each < 2**24: the values are exact in float32)
        a = math.isqrt(s)
        terms.append(a)
        s -= a * a
    assert len(terms) <= 408 and max(terms) < 2**24
    vals = [a * h for a in terms] + [-a * h for a in terms]
    x = np.zeros(n, np.float32)
    x[:len(vals)] = vals
    assert sum(Fraction(float(v)) ** 2 for v in x) == Fraction(bound) and sum(map(Fraction, map(float, x))) == 0
    al = fit_scale_shift(x.reshape(1, n), np.ones((1, n), np.float32))
    assert not al.ok and al.reason == "degenerate fit: prediction is constant over the valid points"
    wider = x.copy()
    wider[len(vals)] = np.float32(h)  # a little more spread (and a mean off zero): fitted
    assert fit_scale_shift(wider.reshape(1, n), 1.0 / (2.0 * wider.reshape(1, n) + 1.0)).ok


def _exact_scene(sensor_mm: np.ndarray):
    """A prediction that is exactly the sensor's float32 disparity on the background, so the fit is exactly
    s = 1, t = 0; inside the glass mask (the right half) the prediction is the disparity of twice the
    reading except on the top row, where it is the reading's own (those pixels come out as the sensor had
    them: kept, not replaced)."""
    metres = np.divide(sensor_mm, 1000.0, dtype=np.float32)
    metres[sensor_mm == 0] = np.nan
    pred = np.float32(1.0) / metres
    mask = np.zeros(sensor_mm.shape, bool)
    mask[:, sensor_mm.shape[1] // 2:] = True
    pred[1:][mask[1:]] = np.float32(1.0) / (2 * metres[1:][mask[1:]])
    return metres, np.nan_to_num(pred, nan=0.25), mask


def test_a_sensor_frame_in_units_fits_fuses_and_counts_like_its_metres():
    from silica_protocol.maths.units import UnitDepth

    rng = np.random.default_rng(12)
    h, w = 16, 24
    mm = rng.choice(np.array([500, 1000, 2000, 4000, 1250, 3000], np.uint16), (h, w))
    mm[0, w // 2:] = np.resize([1000, 2000, 4000, 500], w // 2)  # glass whose disparity round-trips exactly
    mm[5, 2], mm[7, w - 2] = 0, 0  # no reading: one on the background, one behind glass
    metres, pred, mask = _exact_scene(mm)
    for fusion in FUSION_MODES:
        by_units = recover_glass_depth(pred, mask, UnitDepth(mm, 1000.0), fusion=fusion)
        by_metres = recover_glass_depth(pred, mask, metres, fusion=fusion)
        assert by_units.alignment == by_metres.alignment
        assert (by_metres.alignment.scale, by_metres.alignment.shift) == (1.0, 0.0)
        assert fit_scale_shift(pred, UnitDepth(mm, 1000.0), mask) == by_metres.alignment
        np.testing.assert_array_equal(by_units.fused_depth, by_metres.fused_depth)
        # the counts are those of the arrays, recounted by fusion_counts
        assert by_units.counts == by_metres.counts == fusion_counts(metres, by_metres.fused_depth)
        if fusion == "replace":
            assert by_metres.counts == {"kept": h * w // 2 - 1 + w // 2, "replaced": (h - 1) * w // 2 - 1,
                                        "filled": 1, "invalidated": 0}
        # integer units: the frame's own where it was kept, round(metres * 1000) where written, 0 invalid
        fused = by_metres.fused_depth
        want = np.where(np.isfinite(fused), np.rint(np.nan_to_num(fused) * 1000.0), 0).astype(np.uint16)
        np.testing.assert_array_equal(by_units.fused.to_units(1000.0), want)
        np.testing.assert_array_equal(by_metres.fused.to_units(1000.0), want)
    refused_fit = recover_glass_depth(pred, mask, UnitDepth(mm, 1000.0), min_points=10**6)
    assert not refused_fit.alignment.ok
    units = refused_fit.fused.to_units(1000.0)
    assert (units[mask] == 0).all() and (units[~mask] == mm[~mask]).all()


def test_a_float64_sensor_frame_counts_like_its_float32_copy():
    """Readings that float32 rounds (1.3 m is not a float32): the fusion compares the model's float32 depth
    with the reading as float32, so a pixel that comes out as its float32 reading is kept."""
    values = [v for v in (1.3, 0.7, 2.2, 1.1, 0.3, 2.9, 1.7, 0.9) if np.float32(1) / (np.float32(1) / np.float32(v))
              == np.float32(v) and float(np.float32(v)) != v]
    assert len(values) >= 3
    mm = np.resize(np.array([round(v * 1000) for v in values], np.uint16), (16, 24))
    metres, pred, mask = _exact_scene(mm)
    m64 = mm / 1000.0  # float64 readings, not float32-exact
    assert (m64.astype(np.float32) == metres).all() and (m64 != metres).any()
    for fusion in FUSION_MODES:
        a = recover_glass_depth(pred, mask, m64, fusion=fusion)
        b = recover_glass_depth(pred, mask, metres, fusion=fusion)
        assert a.alignment == b.alignment and a.counts == b.counts
        np.testing.assert_array_equal(a.fused_depth, b.fused_depth)
        if fusion == "replace":  # the background and the top row of the glass (its readings, exactly)
            assert b.counts == {"kept": 16 * 12 + 12, "replaced": 15 * 12, "filled": 0, "invalidated": 0}


def test_numeric_masks_mean_non_zero():
    """A mask or an exclusion given as numbers means 'non-zero': 2 and 0.5 are glass like True."""
    d, sensor = plane()
    sensor = sensor.copy()
    sensor[0, :4] = np.nan
    glass = np.zeros(d.shape, bool)
    glass[:4, :6] = True
    for weight in (2, 0.5):
        numeric = glass * weight
        assert fit_scale_shift(d, sensor, numeric) == fit_scale_shift(d, sensor, glass)
        aligned = np.full(d.shape, 7.0, np.float32)
        for mode in FUSION_MODES:
            np.testing.assert_array_equal(fuse_depth(sensor, aligned, numeric, mode=mode),
                                          fuse_depth(sensor, aligned, glass, mode=mode))
        g, h = recover_glass_depth(d, numeric, sensor, fusion="fill"), recover_glass_depth(d, glass, sensor,
                                                                                           fusion="fill")
        assert g.counts == h.counts and g.alignment == h.alignment


def test_a_mask_of_another_size_is_refused_even_when_not_used_for_the_fit():
    d, sensor = plane()
    e = refused(lambda: recover_glass_depth(d, np.zeros((3, 3), bool), sensor, use_mask_filter=False))
    assert e.code == "shape_mismatch" and "mask=(3, 3)" in str(e)


def test_a_tiny_positive_fit_warns_of_nothing():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = aligned_depth(np.array([[1e-40, 0.5]], np.float32), Alignment(1.0, 0.0, 9, 0.0, True))
    assert out[0, 1] == 2.0
