"""The bugs a mutation run found the suite blind to (issue 17), each pinned by a test that fails on it:
swapped principal point coordinates, swapped width / height checks, 0 m counted as valid, delta's
strict inequality at exactly 1.25, and the default minimum of background points."""

from __future__ import annotations

import numpy as np
import pytest

from silica_protocol.errors import InputError
from silica_protocol.maths import geometry as g
from silica_protocol.maths import metrics as M


def test_backprojection_uses_cx_for_columns_and_cy_for_rows_on_a_non_square_image():
    h, w = 4, 6
    depth = np.full((h, w), 2.0, np.float32)
    K = g.Intrinsics(fx=100.0, fy=50.0, cx=1.0, cy=3.0)  # asymmetric on purpose: cx != cy, fx != fy
    pts = g.backproject(depth, K)
    assert pts.shape == (h * w, 3)
    v, u = np.mgrid[0:h, 0:w]  # independent pinhole model: x = (u - cx) z / fx, y = (v - cy) z / fy
    np.testing.assert_allclose(pts[:, 0], ((u - 1.0) * 2.0 / 100.0).ravel(), rtol=1e-6)
    np.testing.assert_allclose(pts[:, 1], ((v - 3.0) * 2.0 / 50.0).ravel(), rtol=1e-6)
    np.testing.assert_allclose(pts[:, 2], 2.0)
    # row-major order: the 2nd point is one column to the right of the 1st (x grows), same row (same y)
    assert pts[1, 0] > pts[0, 0] and pts[1, 1] == pts[0, 1]


def test_the_principal_point_check_knows_width_from_height():
    K = g.Intrinsics(500.0, 500.0, cx=600.0, cy=300.0)  # inside 640 wide x 360 high, not 360 x 640
    K.check_image(360, 640)  # height, width
    with pytest.raises(InputError, match="outside the 360x640"):
        K.check_image(640, 360)
    with pytest.raises(InputError):
        g.Intrinsics(500.0, 500.0, cx=300.0, cy=600.0).check_image(360, 640)


def test_zero_and_negative_depth_are_invalid_everywhere():
    d = np.array([[0.0, -1.0, np.nan, np.inf, 1.5]], np.float32)
    np.testing.assert_array_equal(g.valid_depth(d), [[False, False, False, False, True]])
    assert len(g.backproject(d, g.Intrinsics(1, 1, 0, 0))) == 1
    disp = g.depth_to_disparity(d)
    assert np.isnan(disp[0, :4]).all() and disp[0, 4] == pytest.approx(1 / 1.5)


def test_delta_is_strictly_below_the_threshold():
    gt = np.array([1.0, 1.0, 1.0, 1.0])
    pred = np.array([1.25, 0.8, 1.2, 1.0])  # exactly 1.25 both ways: not counted
    valid = np.ones(4, bool)
    assert M.delta_acc(pred, gt, valid) == 0.5
    assert M.delta_acc(pred, gt, valid, 1.25 ** 2) == 1.0


def test_the_default_minimum_of_background_points_is_100():
    assert g.DEFAULT_MIN_POINTS == 100
    rng = np.random.default_rng(0)
    d_hat = rng.uniform(0.1, 0.9, (10, 10)).astype(np.float32)
    sensor = (1.0 / (2.0 * d_hat + 0.5)).astype(np.float32)
    assert g.fit_scale_shift(d_hat, sensor).ok  # exactly 100 points: enough
    sensor[0, 0] = np.nan  # 99: refused by default, with the count in the reason
    al = g.fit_scale_shift(d_hat, sensor)
    assert not al.ok and al.points_used == 99 and "99 < 100" in al.reason
    assert g.fit_scale_shift(d_hat, sensor, min_points=99).ok
