import io
import time

import numpy as np
import pytest
import torch
from PIL import Image

from silica_core.model.pipeline import SilicaPipeline, resolve_source
from silica_protocol.errors import InputError, ModelLoadError


def _check_prediction(out, i, h, w):
    assert out.glass_prob[i].shape == (h, w) and out.glass_prob[i].dtype == np.float32
    assert out.mask[i].shape == (h, w) and out.mask[i].dtype == bool
    assert out.disparity[i].shape == (h, w) and out.disparity[i].dtype == np.float32
    for a in (out.glass_prob[i], out.disparity[i]):
        assert np.isfinite(a).all() and a.min() >= 0.0 and a.max() <= 1.0
        assert a.std() > 0  # a map, not a constant (a dropped or zeroed output would be)
    np.testing.assert_array_equal(out.mask[i], out.glass_prob[i] > 0.5)


def test_outputs_at_input_resolution_for_mixed_sizes(pipeline, rng):
    sizes = [(48, 64), (100, 37), (48, 64), (257, 129)]
    images = [rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for h, w in sizes]
    out = pipeline(images)
    assert len(out) == 4
    for i, (h, w) in enumerate(sizes):
        _check_prediction(out, i, h, w)
    assert set(out.timings) == {"prepare_s", "forward_s", "finish_s"}
    assert np.abs(out.disparity[0] - out.disparity[2]).max() > 1e-3  # two images of one size, two answers


def test_same_input_same_output_and_batching_invariance(small_pipeline, rng):
    a = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
    b = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
    one = small_pipeline([a])
    again = small_pipeline([a])
    both = small_pipeline([b, a], batch_size=2)
    np.testing.assert_allclose(one.disparity[0], again.disparity[0], atol=1e-6)
    np.testing.assert_allclose(one.disparity[0], both.disparity[1], atol=1e-4)
    np.testing.assert_allclose(one.glass_prob[0], both.glass_prob[1], atol=1e-4)
    # mixed sizes are grouped into batches by size and answered in input order: each gets its own answer
    c = rng.integers(0, 255, (37, 50, 3), dtype=np.uint8)
    mixed = small_pipeline([a, c, b], batch_size=4)
    for i, img in enumerate((a, c, b)):
        alone = small_pipeline([img])
        np.testing.assert_allclose(mixed.disparity[i], alone.disparity[0], atol=1e-4, err_msg=str(i))
        np.testing.assert_allclose(mixed.glass_prob[i], alone.glass_prob[0], atol=1e-4, err_msg=str(i))
    assert np.abs(mixed.disparity[0] - mixed.disparity[2]).max() > 1e-3


def test_image_kinds_are_handled(small_pipeline):
    rgb = np.zeros((40, 30, 3), np.uint8)
    rgb[:, :15] = 200
    grey = Image.fromarray(rgb[..., 0], mode="L")
    rgba = Image.fromarray(np.dstack([rgb, np.full((40, 30), 255, np.uint8)]), mode="RGBA")
    exif = Image.Exif()
    exif[0x0112] = 6
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", exif=exif)
    rotated = Image.open(io.BytesIO(buf.getvalue()))
    out = small_pipeline([grey, rgba, rotated, rgb.astype(np.float32) / 255.0, rgb[..., 0]])
    for i in (0, 1, 3, 4):
        _check_prediction(out, i, 40, 30)
    _check_prediction(out, 2, 30, 40)  # EXIF orientation applied: portrait -> landscape
    np.testing.assert_allclose(out.disparity[0], out.disparity[1], atol=1e-5)


def test_bad_inputs_are_input_errors(small_pipeline):
    for bad in (np.zeros((4, 4, 2), np.uint8), np.zeros((0, 4, 3), np.uint8), np.full((4, 4, 3), np.nan)):
        with pytest.raises(InputError):
            small_pipeline([bad])
    with pytest.raises(InputError):
        small_pipeline([])


def test_prepare_records_what_finish_needs(pipeline):
    p = pipeline.prepare(np.zeros((480, 640, 3), np.uint8))
    res = pipeline.config.processing_resolution
    assert p.original_size == (480, 640)
    assert p.processed_size == (round(480 * res / 640), res)
    assert all(s % 64 == 0 for s in p.padded_size) and p.tensor.dtype == torch.float32
    assert -1.0 <= float(p.tensor.min()) and float(p.tensor.max()) <= 1.0
    with pytest.raises(InputError):
        pipeline.forward([p, pipeline.prepare(np.zeros((64, 64, 3), np.uint8))])


def test_oom_splits_the_batch_and_results_are_unchanged(small_pipeline, monkeypatch, rng):
    ims = [small_pipeline.prepare(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)) for _ in range(4)]
    reference = small_pipeline.forward(ims)
    real = small_pipeline._forward_tensor
    calls = []

    def flaky(x):
        calls.append(x.shape[0])
        if x.shape[0] > 1:
            raise torch.cuda.OutOfMemoryError("CUDA out of memory (simulated)")
        return real(x)

    monkeypatch.setattr(small_pipeline, "_forward_tensor", flaky)
    split = small_pipeline.forward(ims)
    assert calls[0] == 4 and calls.count(1) == 4
    for r, s in zip(reference, split):
        np.testing.assert_allclose(r.disparity, s.disparity, atol=1e-4)
    from silica_core.model.pipeline import ResourceExhaustedError

    monkeypatch.setattr(small_pipeline, "_forward_tensor", lambda _x: (_ for _ in ()).throw(RuntimeError("CUDA out of memory")))
    with pytest.raises(ResourceExhaustedError):
        small_pipeline.forward(ims[:1])


def test_forward_calls_unet_once_with_both_tasks(small_pipeline, monkeypatch):
    seen = []
    orig = small_pipeline.unet.forward

    def spy(sample, timestep, encoder_hidden_states=None, **kw):
        seen.append((tuple(sample.shape), timestep.tolist(), encoder_hidden_states))
        return orig(sample, timestep, encoder_hidden_states=encoder_hidden_states, **kw)

    monkeypatch.setattr(small_pipeline.unet, "forward", spy)
    small_pipeline([np.zeros((64, 64, 3), np.uint8)] * 3, batch_size=3)
    assert len(seen) == 1
    shape, t, cond = seen[0]
    assert shape[0] == 6 and t == [999] * 6
    torch.testing.assert_close(cond[:3], small_pipeline.seg_embedding.expand(3, -1, -1))
    torch.testing.assert_close(cond[3:], small_pipeline.depth_embedding.expand(3, -1, -1))
    assert not torch.allclose(small_pipeline.seg_embedding, small_pipeline.depth_embedding)


def test_text_encoder_is_not_kept(pipeline):
    assert not hasattr(pipeline, "text_encoder")
    assert pipeline.seg_embedding.shape[0] == 1 and pipeline.seg_embedding.shape == pipeline.depth_embedding.shape


def test_positional_switcher_checkpoint(tmp_path):
    from silica_core.model.factory import build_checkpoint

    build_checkpoint(tmp_path / "pos", positional_switcher=True, seed=3)
    pipe = SilicaPipeline.from_pretrained(tmp_path / "pos", device="cpu")
    assert pipe.uses_class_labels and pipe.config.task_switcher == "positional"
    torch.testing.assert_close(pipe.seg_embedding, pipe.depth_embedding)  # empty prompts: only the switcher differs
    seen = []
    orig = pipe.unet.forward
    pipe.unet.forward = lambda *a, **kw: (seen.append(kw.get("class_labels")), orig(*a, **kw))[1]
    out = pipe([np.zeros((64, 64, 3), np.uint8)])
    _check_prediction(out, 0, 64, 64)
    labels = seen[0]
    assert labels.shape == (2, 4) and not torch.allclose(labels[0], labels[1])


def test_model_sources_fail_fast_with_guidance(tmp_path):
    with pytest.raises(ModelLoadError, match="does not exist"):
        resolve_source(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ModelLoadError, match="missing unet"):
        resolve_source(tmp_path / "empty")
    t0 = time.monotonic()
    with pytest.raises(ModelLoadError, match="local directory"):
        resolve_source("nobody-here/silica-not-on-this-machine")
    assert time.monotonic() - t0 < 30
    assert resolve_source(None).name == "default"


def test_default_checkpoint_size_budget():
    from silica_core.model.pipeline import DEFAULT_MODEL_DIR

    total = sum(p.stat().st_size for p in DEFAULT_MODEL_DIR.rglob("*") if p.is_file())
    assert total <= 20 * 1024 * 1024


def test_check_load_args_fails_fast_before_loading(tmp_path):
    from silica_core.model.pipeline import check_load_args

    check_load_args(None, "cpu", "fp32")
    with pytest.raises(ModelLoadError, match="does not exist"):
        check_load_args(tmp_path / "nope")
    with pytest.raises(ModelLoadError, match="unknown device"):
        check_load_args(None, "tpu")
    with pytest.raises(ModelLoadError, match="dtype"):
        check_load_args(None, "cpu", "int8")
    if not torch.cuda.is_available():
        with pytest.raises(ModelLoadError, match="CUDA is not available"):
            check_load_args(None, "cuda")


def test_finish_takes_a_per_call_mask_threshold(small_pipeline, rng):
    img = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
    prepared = small_pipeline.prepare(img)
    raw = small_pipeline.forward([prepared])[0]
    default = small_pipeline.finish(prepared, raw)
    np.testing.assert_array_equal(default.mask, default.glass_prob > small_pipeline.profile.mask_threshold)
    t = float(np.quantile(default.glass_prob, 0.3))  # a cut that surely changes the mask
    low = small_pipeline.finish(prepared, raw, mask_threshold=t)
    np.testing.assert_array_equal(low.glass_prob, default.glass_prob)
    np.testing.assert_array_equal(low.mask, default.glass_prob > t)
    assert low.mask.sum() != default.mask.sum()
    for bad in (0.0, 1.0, -0.1, float("nan")):
        with pytest.raises(InputError, match="mask_threshold") as err:
            small_pipeline.finish(prepared, raw, mask_threshold=bad)
        assert err.value.code == "bad_parameter"
