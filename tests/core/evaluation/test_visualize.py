"""The pictures say what their captions say: near is warm (red), far is cool (blue), invalid is black."""

import numpy as np

from silica_core.evaluation.visualize import colorize_depth, colorize_disparity, grid, overlay_mask


def _warm(px) -> bool:
    r, _, b = (int(v) for v in px)
    return r > b + 60


def _cool(px) -> bool:
    r, _, b = (int(v) for v in px)
    return b > r + 60


def test_disparity_near_is_warm_far_is_cool():
    disp = np.array([[1.0, 0.0]], np.float32)  # larger disparity = nearer
    rgb = colorize_disparity(disp)
    assert rgb.shape == (1, 2, 3) and rgb.dtype == np.uint8
    assert _warm(rgb[0, 0]) and _cool(rgb[0, 1])


def test_depth_near_is_warm_far_is_cool_and_invalid_is_black():
    depth = np.array([[0.5] * 5 + [8.0] * 5 + [np.nan]], np.float32)
    rgb = colorize_depth(depth)
    assert _warm(rgb[0, 0]) and _cool(rgb[0, 9])
    assert rgb[0, 10].tolist() == [0, 0, 0]


def test_overlay_tints_only_the_mask_and_outlines_it():
    img = np.full((8, 8, 3), 100, np.uint8)
    m = np.zeros((8, 8), bool)
    m[2:6, 2:6] = True
    out = overlay_mask(img, m, color=(0, 200, 255))
    assert (out[~m] == 100).all()
    assert out[2, 2].tolist() == [0, 200, 255]  # outline
    assert out[3, 3].tolist() == [50, 150, 178]  # interior: 50 % blend


def test_grid_tiles_rows_at_one_height():
    a = np.zeros((20, 40, 3), np.uint8)
    b = np.ones((10, 10), bool)
    c = np.linspace(0, 1, 100, dtype=np.float32).reshape(10, 10)
    g = grid([[a, b], [c]], pad=2, height=10)
    assert g.shape == (2 * (10 + 2) + 2, 2 + 20 + 2 + 10 + 2, 3)
    assert (g[2:12, 24:34] == 255).all()  # the bool mask renders white
