import numpy as np
import pytest

from silica_protocol.errors import InputError
from silica_protocol.maths import geometry as g


def test_fit_matches_numpy_lstsq(rng):
    for _ in range(5):
        d_hat = rng.random((40, 50)).astype(np.float32)
        s, t = rng.uniform(0.2, 3.0), rng.uniform(0.05, 0.5)
        disp = s * d_hat + t + rng.normal(0, 0.01, d_hat.shape)
        depth = (1.0 / disp).astype(np.float32)
        depth[rng.random(depth.shape) < 0.2] = np.nan
        exclude = rng.random(depth.shape) < 0.1
        al = g.fit_scale_shift(d_hat, depth, exclude)
        use = np.isfinite(depth) & ~exclude
        A = np.stack([d_hat[use], np.ones(use.sum())], 1).astype(np.float64)
        (s_ref, t_ref), *_ = np.linalg.lstsq(A, 1.0 / depth[use].astype(np.float64), rcond=None)
        assert al.ok and al.points_used == int(use.sum())
        assert al.scale == pytest.approx(s_ref, rel=1e-6)
        assert al.shift == pytest.approx(t_ref, rel=1e-6, abs=1e-9)
        resid = np.sqrt(np.mean((A @ [s_ref, t_ref] - 1.0 / depth[use]) ** 2))
        assert al.residual_rms == pytest.approx(resid, rel=1e-5)


def test_mask_excludes_wrong_glass_readings():
    d_hat = np.tile(np.linspace(0.1, 1.0, 64, dtype=np.float32), (32, 1))
    depth = 1.0 / (2.0 * d_hat + 0.25)
    glass = np.zeros_like(depth, bool)
    glass[:, 20:40] = True
    wrong = depth.copy()
    wrong[glass] = 8.0  # the sensor sees through the glass to a far wall
    al = g.fit_scale_shift(d_hat, wrong, glass)
    assert al.scale == pytest.approx(2.0, rel=1e-5) and al.shift == pytest.approx(0.25, rel=1e-5)
    unfiltered = g.fit_scale_shift(d_hat, wrong, None)
    assert abs(unfiltered.shift - 0.25) > 0.1 and unfiltered.residual_rms > 100 * al.residual_rms
    res = g.recover_glass_depth(d_hat, glass, wrong)
    np.testing.assert_allclose(res.fused_depth[glass], depth[glass], rtol=1e-4)
    np.testing.assert_allclose(res.fused_depth[~glass], wrong[~glass])


def test_refusals_say_why():
    d_hat = np.random.default_rng(0).random((20, 20)).astype(np.float32)
    empty = np.full((20, 20), np.nan, np.float32)
    al = g.fit_scale_shift(d_hat, empty)
    assert not al.ok and "too few" in al.reason and al.points_used == 0
    assert np.isnan(g.aligned_depth(d_hat, al)).all()
    const = g.fit_scale_shift(np.full((20, 20), 0.5, np.float32), np.ones((20, 20), np.float32))
    assert not const.ok and "constant" in const.reason
    neg = g.fit_scale_shift(d_hat, (1.0 / (2.0 - d_hat)).astype(np.float32))  # disparity falls as d_hat rises
    assert not neg.ok and "non-positive scale" in neg.reason
    assert neg.to_dict()["ok"] is False
    assert g.fit_scale_shift(d_hat, np.ones((20, 20), np.float32), min_points=1000).reason.startswith("too few")


def test_refused_fit_leaves_glass_invalid_not_garbage():
    d_hat = np.full((10, 10), 0.5, np.float32)
    sensor = np.full((10, 10), 2.0, np.float32)
    mask = np.zeros((10, 10), bool)
    mask[:5] = True
    res = g.recover_glass_depth(d_hat, mask, sensor)
    assert not res.alignment.ok
    assert np.isnan(res.fused_depth[mask]).all() and (res.fused_depth[~mask] == 2.0).all()


def test_aligned_depth_nan_where_nonpositive():
    al = g.Alignment(1.0, -0.5, 10, 0.0, True)
    out = g.aligned_depth(np.array([[0.25, 1.0]], np.float32), al)
    assert np.isnan(out[0, 0]) and out[0, 1] == pytest.approx(2.0)


def test_shape_mismatch_is_an_input_error():
    with pytest.raises(InputError) as e:
        g.fit_scale_shift(np.zeros((4, 4)), np.zeros((4, 5)))
    assert e.value.code == "shape_mismatch"


def test_backproject_known_points():
    depth = np.array([[1.0, 2.0], [np.nan, 4.0]], np.float32)
    k = g.Intrinsics(fx=2.0, fy=4.0, cx=0.5, cy=0.5)
    pts = g.backproject(depth, k)
    expected = np.array([[(0 - 0.5) * 1 / 2, (0 - 0.5) * 1 / 4, 1.0],
                         [(1 - 0.5) * 2 / 2, (0 - 0.5) * 2 / 4, 2.0],
                         [(1 - 0.5) * 4 / 2, (1 - 0.5) * 4 / 4, 4.0]], np.float32)
    np.testing.assert_allclose(pts, expected)
    assert g.backproject(depth, k, stride=2).shape == (1, 3)


def test_ply_bytes_layout():
    pts = np.array([[0, 1, 2], [3, 4, 5]], np.float32)
    data = g.ply_bytes(pts, np.array([[255, 0, 0], [0, 255, 0]], np.uint8))
    head, body = data.split(b"end_header\n")
    assert b"element vertex 2" in head and b"property uchar red" in head
    rec = np.frombuffer(body, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    assert rec["z"].tolist() == [2.0, 5.0] and rec["r"].tolist() == [255, 0]


def test_intrinsics_parse_and_checks():
    k = g.Intrinsics.parse("921, 921, 642, 359")
    assert k == g.Intrinsics(921, 921, 642, 359)
    k.check_image(720, 1280)
    for bad in ("1,2,3", "a,b,c,d", "0,1,2,3", "1,-1,2,3", "nan,1,1,1"):
        with pytest.raises(InputError) as e:
            g.Intrinsics.parse(bad)
        assert e.value.code == "bad_intrinsics"
    with pytest.raises(InputError):
        k.check_image(100, 100)


def test_cleargrasp_fusion_beats_raw_sensor_inside_glass(shared_data, manifest):
    """With the GT mask as glass mask and GT disparity as prediction, the fused depth is closer to
    the ground truth inside the mask than the raw sensor is (the failure the project fixes)."""
    from silica_protocol.wire.io import read_depth, read_mask

    for fid, f in manifest["glass_gt"]["frames"].items():
        gt = read_depth(shared_data / f["depth_gt"])
        sensor = read_depth(shared_data / f["depth_sensor"])
        mask = read_mask(shared_data / f["mask"])
        gt_disp = g.depth_to_disparity(gt)
        pred = gt_disp / np.nanmax(gt_disp)  # affine-invariant, in [0, 1]; NaN where GT is missing (not fitted)
        res = g.recover_glass_depth(pred, mask, sensor)
        assert res.alignment.ok, res.alignment
        region = mask & np.isfinite(gt)
        fused_err = np.nanmean(np.abs(res.fused_depth[region] - gt[region]))
        # the raw sensor is missing on much of the glass: count missing readings as wrong by the GT depth
        raw = np.where(np.isfinite(sensor), sensor, 0.0)
        raw_err = np.mean(np.abs(raw[region] - gt[region]))
        assert np.isfinite(res.fused_depth[region]).mean() > 0.99
        assert fused_err < raw_err, (fid, fused_err, raw_err)
        valid_raw = region & np.isfinite(sensor)
        assert np.mean(np.abs(res.fused_depth[valid_raw] - gt[valid_raw])) < np.mean(np.abs(sensor[valid_raw] - gt[valid_raw]))


def test_depth_space_fit_targets_metres_and_inverts_nothing():
    """A depth model (Marigold, Lotus-D v1): fit s * d + t = D, aligned depth = s * d + t."""
    from silica_protocol.maths.geometry import aligned_depth, fit_scale_shift

    rng = np.random.default_rng(3)
    d_hat = rng.uniform(0.1, 0.9, (40, 50)).astype(np.float32)
    sensor = (2.5 * d_hat + 0.4).astype(np.float32)
    sensor[:3] = np.nan
    sensor[3, :7] = 0.0
    al = fit_scale_shift(d_hat, sensor, space="depth")
    assert al.ok and al.space == "depth" and al.points_used == 40 * 50 - 3 * 50 - 7
    assert al.scale == pytest.approx(2.5, rel=1e-6) and al.shift == pytest.approx(0.4, abs=1e-6)
    np.testing.assert_allclose(aligned_depth(d_hat, al), 2.5 * d_hat + 0.4, rtol=1e-6)
    # the same maps read as disparity give a different (worse) fit: the space matters
    assert fit_scale_shift(d_hat, sensor).residual_rms > 10 * al.residual_rms
    with pytest.raises(Exception, match="space"):
        fit_scale_shift(d_hat, sensor, space="log")


def test_fusion_without_a_mask_keeps_every_reading_and_fills_holes():
    from silica_protocol.maths.geometry import fuse_depth, recover_glass_depth

    sensor = np.full((20, 20), 2.0, np.float32)
    sensor[5:8, 5:8] = np.nan
    aligned = np.full((20, 20), 3.0, np.float32)
    fused = fuse_depth(sensor, aligned, None)
    assert (fused[5:8, 5:8] == 3.0).all() and (fused[np.isfinite(sensor)] == 2.0).all()
    d_hat = np.linspace(0.1, 0.9, 400, dtype=np.float32).reshape(20, 20)
    sensor2 = (1.0 + d_hat).astype(np.float32)
    sensor2[:2] = np.nan
    gd = recover_glass_depth(d_hat, None, sensor2, space="depth")
    assert gd.alignment.ok and gd.alignment.points_used == 360
    np.testing.assert_allclose(gd.fused_depth[:2], 1.0 + d_hat[:2], rtol=1e-5)  # holes filled with the model
    np.testing.assert_array_equal(gd.fused_depth[2:], sensor2[2:])  # readings kept as they are


def test_alignment_round_trips_through_its_document():
    from silica_protocol.maths.geometry import Alignment

    for al in (Alignment(2.0, 0.5, 123, 0.01, True, None, "depth"),
               Alignment(float("nan"), float("nan"), 3, float("nan"), False, "too few", "disparity")):
        back = Alignment.from_dict(al.to_dict())
        assert back.to_dict() == al.to_dict() and back.space == al.space
    assert Alignment.from_dict(None) is None


def test_fusion_modes_replace_and_fill_and_their_counts():
    """replace (the paper's): inside glass the model's depth replaces the sensor; fill: readings inside
    the glass are kept and only the sensor's holes there are filled. The counts add up to the image."""
    from silica_protocol.maths.geometry import fuse_depth, fusion_counts

    sensor = np.full((10, 10), 2.0, np.float32)
    sensor[0, :] = np.nan  # a blind row
    mask = np.zeros((10, 10), bool)
    mask[:5, :5] = True  # glass: 5 holes (row 0) and 20 readings inside it
    aligned = np.full((10, 10), 3.0, np.float32)
    aligned[4, :5] = np.nan  # the model has no depth for 5 glass pixels that the sensor reads

    rep = fuse_depth(sensor, aligned, mask, mode="replace")
    assert (rep[1:4, :5] == 3.0).all() and np.isnan(rep[4, :5]).all() and (rep[0, :5] == 3.0).all()
    assert fusion_counts(sensor, rep) == {"kept": 100 - 10 - 20, "replaced": 15, "filled": 5, "invalidated": 5}
    fill = fuse_depth(sensor, aligned, mask, mode="fill")
    assert (fill[1:5, :5] == 2.0).all() and (fill[0, :5] == 3.0).all() and np.isnan(fill[0, 5:]).all()
    assert fusion_counts(sensor, fill) == {"kept": 90, "replaced": 0, "filled": 5, "invalidated": 0}
    c = fusion_counts(sensor, rep)
    assert sum(c.values()) + int((~np.isfinite(sensor) & ~np.isfinite(rep)).sum()) == sensor.size
    with pytest.raises(InputError, match="fusion"):
        fuse_depth(sensor, aligned, mask, mode="average")


def test_a_refused_fit_with_fill_keeps_every_reading_inside_the_mask():
    from silica_protocol.maths.geometry import recover_glass_depth

    sensor = np.full((20, 20), 2.0, np.float32)
    mask = np.ones((20, 20), bool)  # all glass: no background to fit on -> refused
    d = np.linspace(0.1, 0.9, 400, dtype=np.float32).reshape(20, 20)
    gd = recover_glass_depth(d, mask, sensor, fusion="fill")
    assert not gd.alignment.ok and (gd.fused_depth == 2.0).all()
    assert gd.counts == {"kept": 400, "replaced": 0, "filled": 0, "invalidated": 0}
    gd = recover_glass_depth(d, mask, sensor)  # replace: the paper's rule drops them, and says so
    assert np.isnan(gd.fused_depth).all() and gd.counts["invalidated"] == 400
