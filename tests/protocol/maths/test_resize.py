"""silica_protocol.maths.resize against torch's own ``F.interpolate``, on the compiled path and numpy's.

The pipeline's ``finish`` enlarges the model's maps with :func:`enlarge` when numba is installed, and a robot
does it at the edge (``resolution=model``) without torch: both must give torch's maps.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from silica_protocol import jit
from silica_protocol.errors import InputError
from silica_protocol.maths.resize import enlarge

#: (model size, image size) pairs the service meets: the shipped model's 256 long edge and larger checkpoints'
#: 768 for 4:3, 16:9 and portrait cameras, a size that is not a multiple of anything, and one equal edge
SERVICE_SHAPES = [((192, 256), (480, 640)), ((144, 256), (360, 640)), ((144, 256), (720, 1280)),
                  ((256, 192), (640, 480)), ((576, 768), (1080, 1440)), ((100, 77), (333, 501)),
                  ((192, 256), (481, 643)), ((192, 256), (192, 300)), ((190, 250), (200, 260))]
#: outputs of a few thousand pixels, where torch's kernel rounds otherwise (2 float32 ulps at most)
SMALL_SHAPES = [((7, 5), (64, 33)), ((5, 7), (33, 64)), ((20, 30), (64, 64)), ((2, 2), (3, 3)), ((1, 1), (4, 9))]


def _torch(maps: np.ndarray, size, mode: str) -> np.ndarray:
    return F.interpolate(torch.from_numpy(maps)[None], size=size, mode=mode,
                         **({"align_corners": False} if mode == "bilinear" else {}))[0].numpy()


def _maps(rng, h, w, channels=2) -> np.ndarray:
    return (rng.random((channels, h, w), dtype=np.float32) * 3 - 1).astype(np.float32)  # past [0, 1] on purpose


def _fma_of(a, b, c):  # a kernel of one fused multiply-add
    return jit.fma(a, b, c)


def test_the_compiled_fma_rounds_once():
    a = np.float32(1 + 2.0 ** -12)
    c = -np.float32(1 + 2.0 ** -11)
    assert a * a + c == 0.0  # the product rounded to float32 first: its last 2^-24 is lost
    assert jit.compiled(_fma_of)(a, a, c) == np.float32(2.0 ** -24)  # one rounding keeps it
    assert jit.fma(a, a, c) == np.float32(2.0 ** -24)  # and so does the plain-Python stand-in (float64 product)
    assert isinstance(jit.fma(a, a, c), np.float32)


@pytest.mark.parametrize("small, size", SERVICE_SHAPES)
def test_bilinear_enlargement_is_torchs(rng, cpu_path, small, size):
    maps = _maps(rng, *small)
    ref, got = _torch(maps, size, "bilinear"), enlarge(maps, size)
    assert got.shape == ref.shape and got.dtype == np.float32 and got.flags.c_contiguous
    if cpu_path == "compiled":  # torch's order of operations, fused multiply-adds included: bitwise
        np.testing.assert_array_equal(got, ref)
    else:
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5)


@pytest.mark.parametrize("small, size", SMALL_SHAPES)
@pytest.mark.usefixtures("cpu_path")
def test_small_outputs_are_torchs_within_two_ulps(rng, small, size):
    maps = _maps(rng, *small)
    ref, got = _torch(maps, size, "bilinear"), enlarge(maps, size)
    ulp = np.spacing(np.abs(maps).max())  # of the largest value mixed (differences of near values cancel)
    assert np.abs(got - ref).max() <= 2 * ulp


@pytest.mark.usefixtures("cpu_path")
def test_one_map_and_nearest_exact(rng):
    one = _maps(rng, 48, 64, channels=1)
    np.testing.assert_array_equal(enlarge(one[0], (120, 160)), enlarge(one, (120, 160))[0])  # [h, w] in, [H, W] out
    for small, size in SERVICE_SHAPES[:4] + SMALL_SHAPES:
        maps = _maps(rng, *small)
        np.testing.assert_array_equal(enlarge(maps, size, "nearest-exact"), _torch(maps, size, "nearest-exact"))


@pytest.mark.usefixtures("cpu_path")
def test_the_edges_and_a_constant_map_stay_exact(rng):
    const = np.full((1, 30, 40), 0.37, np.float32)
    np.testing.assert_array_equal(enlarge(const, (75, 100)), np.full((1, 75, 100), 0.37, np.float32))
    maps = _maps(rng, 30, 40)
    out = enlarge(maps, (75, 100))
    # torch's rule: the first output pixel's source coordinate is clamped to 0, so it is the corner itself
    np.testing.assert_array_equal(out[:, 0, 0], maps[:, 0, 0])
    np.testing.assert_array_equal(out[:, -1, -1], maps[:, -1, -1])  # and the last one the opposite corner


@pytest.mark.usefixtures("cpu_path")
def test_a_view_of_a_padded_map_enlarges_as_its_copy(rng):
    padded = _maps(rng, 200, 264)
    view = padded[:, :192, :256]  # what finish hands over after unpadding
    np.testing.assert_array_equal(enlarge(view, (480, 640)), enlarge(np.ascontiguousarray(view), (480, 640)))


@pytest.mark.parametrize("maps, size, message", [
    (np.zeros((2, 8, 8), np.float32), (4, 16), "only enlarges"),
    (np.zeros((2, 8, 8), np.float32), (16, 4), "only enlarges"),
    (np.zeros((1, 2, 8, 8), np.float32), (16, 16), "must be"),
    (np.zeros(8, np.float32), (16, 16), "must be"),
    (np.zeros((2, 0, 8), np.float32), (16, 16), "nothing to enlarge"),
    (np.zeros((0, 8), np.float32), (16, 16), "nothing to enlarge"),
])
@pytest.mark.usefixtures("cpu_path")
def test_what_it_refuses(maps, size, message):
    with pytest.raises(InputError, match=message):
        enlarge(maps, size)
    with pytest.raises(InputError, match="resize mode"):
        enlarge(np.zeros((8, 8), np.float32), (16, 16), "bicubic")


def test_finish_on_the_compiled_path_gives_torchs_maps(small_pipeline, shared_data, monkeypatch):
    """The pipeline's ``finish`` on every shared RGB frame: the compiled enlargement and torch's give the same
    maps and mask, bitwise (and an image smaller than the model's input is shrunk by torch on both paths)."""
    frames = [shared_data / "rgbd" / "tum_color.png", shared_data / "wild" / "depthanything_demo10_indoor_glass.jpg",
              shared_data / "nyu" / "nyu_bookstore_160x120_rgb.jpg", *sorted((shared_data / "glass_gt").glob("*_rgb.jpg")),
              *sorted((shared_data / "glass_wild").glob("translab_demo_?.png"))]
    for path in frames:
        prepared = small_pipeline.prepare(Image.open(path).convert("RGB"))
        raw = small_pipeline.forward([prepared])[0]
        ours = small_pipeline.finish(prepared, raw)
        monkeypatch.setattr(jit, "AVAILABLE", False)
        theirs = small_pipeline.finish(prepared, raw)
        monkeypatch.setattr(jit, "AVAILABLE", True)
        np.testing.assert_array_equal(ours.depth_map, theirs.depth_map)
        np.testing.assert_array_equal(ours.glass_prob, theirs.glass_prob)
        np.testing.assert_array_equal(ours.mask, theirs.mask)
        assert ours.depth_map.min() >= 0.0 and ours.depth_map.max() <= 1.0  # the clamp, on both paths


def test_finish_with_nearest_exact_gives_torchs_maps(small_pipeline, shared_data, monkeypatch):
    """A layout whose maps are resized back with ``nearest-exact`` (Lotus's) is enlarged by numpy's indexing
    in ``finish``, with or without numba: torch's ``F.interpolate`` gives the same maps, bitwise."""
    import dataclasses

    import torch

    monkeypatch.setattr(small_pipeline, "profile", dataclasses.replace(small_pipeline.profile,
                                                                         resize_output="nearest-exact"))
    assert small_pipeline.map_resize == "nearest-exact"
    for path in (shared_data / "rgbd" / "tum_color.png", shared_data / "wild" / "depthanything_demo10_indoor_glass.jpg"):
        prepared = small_pipeline.prepare(Image.open(path).convert("RGB"))
        raw = small_pipeline.forward([prepared])[0]
        maps = torch.from_numpy(np.stack([raw.glass, raw.depth]))[None]
        ref = small_pipeline._resize_back(small_pipeline._unpad(maps, prepared), prepared)[0].clamp(0.0, 1.0).numpy()
        for compiled in (True, False) if jit.AVAILABLE else (False,):
            monkeypatch.setattr(jit, "AVAILABLE", compiled)
            got = small_pipeline.finish(prepared, raw)
            np.testing.assert_array_equal(got.glass_prob, ref[0], err_msg=str(path))
            np.testing.assert_array_equal(got.depth_map, ref[1], err_msg=str(path))


#: what torch may do on a service thread: make views and wrap numpy's arrays, no kernel that computes
VIEWS_ONLY = {"aten::alias", "aten::as_strided", "aten::detach", "detach", "aten::lift_fresh", "aten::resolve_conj",
              "aten::resolve_neg", "aten::select", "aten::slice", "aten::to", "aten::unsqueeze", "aten::view"}


def test_prepare_and_finish_run_no_torch_kernel_on_the_service_threads(small_pipeline):
    """A torch kernel on a frame this size starts an OpenMP region, whose idle worker then spins for
    milliseconds on a core the model needs (8 ms of process CPU for a 1.2 ms prepare, measured): the service's
    per-frame preparation and finishing stay in numpy, Pillow and the compiled loops."""
    image = Image.new("RGB", (320, 240), (90, 140, 200))  # a half-scale JPEG draft of a 640x480 frame
    prepared = small_pipeline.prepare(image, original_size=(480, 640))
    raw = small_pipeline.forward([prepared])[0]
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        again = small_pipeline.prepare(image, original_size=(480, 640))
        small_pipeline.finish(again, raw)
        small_pipeline.finish(again, raw, at="model")
    assert {e.name for e in prof.events()} <= VIEWS_ONLY
    expected = torch.from_numpy(np.asarray(image.resize(prepared.processed_size[::-1], Image.BILINEAR,
                                                        reducing_gap=None)).copy()).permute(2, 0, 1).float()
    h, w = prepared.processed_size
    assert torch.equal(again.tensor[:, :h, :w], expected.div_(127.5).sub_(1.0))  # torch's own formula, bitwise
    assert again.tensor.is_contiguous() and again.tensor.dtype == torch.float32
