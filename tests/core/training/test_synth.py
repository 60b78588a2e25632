"""The procedural glass-scene generator: determinism, label consistency, sensor model, folder format."""

import numpy as np
import pytest

from silica_core.datasets import folder_records, load_item
from silica_core.training.synth import render, split_seed, write_split
from silica_protocol.errors import InputError

H, W = 48, 64


def test_same_seed_same_sample_and_different_seeds_differ():
    a, b, c = render(11, height=H, width=W), render(11, height=H, width=W), render(12, height=H, width=W)
    for k in ("rgb", "mask", "depth", "background_depth"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    np.testing.assert_array_equal(np.nan_to_num(a.sensor_depth), np.nan_to_num(b.sensor_depth))
    assert not np.array_equal(a.rgb, c.rgb)


def test_shapes_dtypes_and_intrinsics():
    s = render(3, height=H, width=W)
    assert s.rgb.shape == (H, W, 3) and s.rgb.dtype == np.uint8
    assert s.mask.shape == (H, W) and s.mask.dtype == bool
    for d in (s.depth, s.background_depth, s.sensor_depth):
        assert d.shape == (H, W) and d.dtype == np.float32
    k = s.intrinsics
    assert 0 < k.cx < W and 0 < k.cy < H and k.fx > 0


@pytest.mark.parametrize("seed", range(6))
def test_glass_depth_is_the_first_surface_and_background_lies_behind(seed):
    s = render(seed, height=H, width=W, glass=True)
    assert s.has_glass and s.mask.any()
    assert np.all(np.isfinite(s.depth)) and np.all(s.depth > 0)
    # the first surface is never behind the first opaque surface; on glass it is strictly in front
    assert np.all(s.depth <= s.background_depth + 1e-5)
    assert np.all(s.depth[s.mask] < s.background_depth[s.mask])
    np.testing.assert_allclose(s.depth[~s.mask], s.background_depth[~s.mask], rtol=1e-6)


def test_negative_scenes_have_no_glass():
    for seed in range(5):
        s = render(seed, height=H, width=W, glass=False)
        assert not s.mask.any() and not s.has_glass
        np.testing.assert_array_equal(s.depth, s.background_depth)


def test_sensor_sees_through_glass_is_noisy_quantised_and_has_holes():
    s = render(5, height=96, width=128, glass=True)
    sd = s.sensor_depth
    ok = np.isfinite(sd)
    assert 0.0 < (~ok).mean() < 0.9  # holes, but mostly valid
    np.testing.assert_allclose(sd[ok] * 1000.0, np.round(sd[ok] * 1000.0), atol=1e-3)  # millimetres
    # where the sensor reads something on clear glass, it is (close to) what lies behind it
    on = s.mask & ok
    if on.any():
        rel_bg = np.abs(sd[on] - s.background_depth[on]) / s.background_depth[on]
        rel_glass = np.abs(sd[on] - s.depth[on]) / s.depth[on]
        assert np.median(rel_bg) < np.median(rel_glass) or s.meta["frosted"]
    # noise: not identical to the background depth
    assert np.abs(sd[ok & ~s.mask] - s.background_depth[ok & ~s.mask]).max() > 0


def test_several_kinds_of_scene_occur():
    samples = [render(i, height=32, width=48) for i in range(30)]
    with_glass = [s for s in samples if s.has_glass]
    assert 10 < len(with_glass) < 30  # mixed by default
    assert any(s.meta["n_panes"] >= 2 for s in with_glass)
    fractions = [s.mask.mean() for s in with_glass]
    assert min(fractions) < 0.2 and max(fractions) > 0.2


def test_write_split_is_the_folder_format(tmp_path):
    root = write_split(tmp_path / "ds", "test", 3, height=H, width=W)
    recs = folder_records(root)
    assert [r.name for r in recs] == ["test_000000", "test_000001", "test_000002"]
    it = load_item(recs[1])
    s = render(split_seed("test", 1), height=H, width=W)
    np.testing.assert_array_equal(it.rgb, s.rgb)
    np.testing.assert_array_equal(it.mask, s.mask)
    np.testing.assert_allclose(it.depth, s.depth, atol=5e-4)  # mm PNG
    assert it.intrinsics is not None and abs(it.intrinsics.fx - s.intrinsics.fx) < 1e-9
    assert recs[0].sensor_depth is not None


def test_bad_arguments():
    with pytest.raises(InputError):
        render(0, height=8, width=8)
    with pytest.raises(InputError):
        split_seed("nope", 0)
