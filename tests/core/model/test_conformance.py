"""Real checkpoint layouts compute what their reference pipelines compute.

Marigold: against diffusers' own ``MarigoldDepthPipeline`` (one step, ensemble of one, zero latents,
``match_input_resolution=True``) on checkpoints diffusers itself saved.

Lotus-D: against Lotus' published pipeline (``pipeline.py`` ``LotusDPipeline.__call__`` and
``infer.py``), restated step by step in :func:`lotus_d_reference` from these facts:

1. ``rgb = uint8 / 127.5 - 1`` as ``[1, 3, H, W]`` float32;
2. ``resize_max_res``: ``f = min(res / W, res / H)``, size ``(int(H * f), int(W * f))``, torchvision
   ``resize(BILINEAR, antialias=True)`` on the float tensor (= ``F.interpolate(bilinear, antialias=True)``);
   default ``res`` 768 (``LotusDPipeline.default_processing_resolution``); no padding;
3. the prompt ``""`` tokenised with ``padding="do_not_pad"`` (2 tokens), CLIP text encoder output ``[0]``;
4. ``vae.encode(rgb).latent_dist.sample() * scaling_factor``; **the one allowed difference:** this
   project takes ``mode()`` (deterministic; the sample's noise is ``std * randn``);
5. ``task_emb = cat(sin([1, 0]), cos([1, 0]))`` (the depth switch), U-Net at ``t = 999`` with
   ``class_labels=task_emb``; the output is the clean latent (x0), whatever ``scheduler/`` says;
6. ``vae.decode(pred / scaling_factor)``, then ``VaeImageProcessor.postprocess``: ``(x / 2 + 0.5).clamp(0, 1)``
   per channel;
7. ``resize_back`` with ``nearest`` = torchvision ``NEAREST_EXACT`` to the input ``(H, W)``;
8. ``infer.py``: ``pred.mean(axis=-1)``.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from release_reference import release_fusion, release_reference

from silica_core.model.factory import build_lotus_d_checkpoint, build_marigold_checkpoint
from silica_core.model.pipeline import SilicaPipeline
from silica_protocol.errors import ModelLoadError

SIZES = [(131, 200), (97, 64), (48, 80), (61, 61)]
TOL = 1e-4
#: worst error per case, written to $SILICA_CONFORMANCE_OUT when set (``python bench/conformance.py``)
MEASURED: dict[str, dict] = {}


@pytest.fixture(scope="module", autouse=True)
def _record():
    yield
    out = os.environ.get("SILICA_CONFORMANCE_OUT")
    if out and MEASURED:
        Path(out).write_text(json.dumps(MEASURED, indent=2, sort_keys=True) + "\n")


def _measure(case: str, err: float, n: int = 1, tolerance: float = TOL) -> None:
    m = MEASURED.setdefault(case, {"max_abs": 0.0, "maps": 0, "tolerance": tolerance})
    m["max_abs"], m["maps"] = max(m["max_abs"], err), m["maps"] + n


def _images(seed: int = 5):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in SIZES]


def marigold_reference(path, image: np.ndarray, resolution: int) -> np.ndarray:
    from diffusers import MarigoldDepthPipeline

    pipe = MarigoldDepthPipeline.from_pretrained(path)
    pipe.set_progress_bar_config(disable=True)
    h, w = image.shape[:2]
    if resolution:
        ph, pw = h * resolution // max(h, w), w * resolution // max(h, w)
    else:
        ph, pw = h, w
    latents = torch.zeros(1, 4, -(-ph // 8), -(-pw // 8))
    from PIL import Image

    out = pipe(Image.fromarray(image), num_inference_steps=1, ensemble_size=1, processing_resolution=resolution,
               match_input_resolution=True, latents=latents, output_type="np")
    return out.prediction[0, :, :, 0]


@pytest.mark.parametrize("prediction_type,scheduler_prediction,spacing", [
    ("depth", "v_prediction", "trailing"),
    ("disparity", "sample", "trailing"),
    ("depth", "epsilon", "trailing"),
    ("depth", "v_prediction", "leading"),
])
def test_marigold_matches_diffusers(tmp_path, prediction_type, scheduler_prediction, spacing):
    path = build_marigold_checkpoint(tmp_path / "m", prediction_type=prediction_type, scheduler_prediction=scheduler_prediction,
                          spacing=spacing)
    ours = SilicaPipeline.from_pretrained(path, device="cpu")
    p = ours.profile
    assert (p.family, p.tasks, p.depth_output, p.prediction_type) == ("marigold", ("depth",), prediction_type,
                                                                     scheduler_prediction)
    assert p.timestep == (999 if spacing == "trailing" else 1)
    for res in (64, 96, 0):
        out = ours(_images(), processing_resolution=res)
        assert out.depth_kind == prediction_type
        assert out.mask == [None] * len(SIZES)
        for img, got in zip(_images(), out.depth_map):
            ref = marigold_reference(path, img, res)
            assert got.shape == img.shape[:2] == ref.shape
            err = float(np.abs(got - ref).max())
            _measure(f"marigold {prediction_type}, {scheduler_prediction}, {spacing}", err)
            assert err <= TOL, (res, img.shape, err)
        if prediction_type == "disparity":
            assert all(np.array_equal(a, b) for a, b in zip(out.disparity, out.depth_map))
        else:
            assert out.disparity == [None] * len(SIZES)


def test_marigold_default_resolution_comes_from_model_index(tmp_path):
    path = build_marigold_checkpoint(tmp_path / "m", processing_resolution=96)
    pipe = SilicaPipeline.from_pretrained(path, device="cpu")
    assert pipe.profile.processing_resolution == 96
    assert pipe.profile.sources["processing_resolution"] == "model_index.json default_processing_resolution"
    img = _images()[0]
    np.testing.assert_allclose(pipe([img]).depth_map[0], marigold_reference(path, img, 96), atol=TOL, rtol=0)


def test_marigold_v_prediction_is_not_decoded_as_x0(tmp_path):
    """The bug this profile exists for: decoding a v-prediction U-Net's output directly."""
    path = build_marigold_checkpoint(tmp_path / "m", scheduler_prediction="v_prediction")
    pipe = SilicaPipeline.from_pretrained(path, device="cpu")
    img = _images()[0]
    right = pipe([img]).depth_map[0]
    import dataclasses

    pipe.config = dataclasses.replace(pipe.profile, prediction_type="sample", step="x0")
    wrong = pipe([img]).depth_map[0]
    assert float(np.abs(right - wrong).max()) > 0.05


def lotus_d_reference(path, image: np.ndarray, resolution: int = 768) -> np.ndarray:
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextModel, CLIPTokenizer

    unet = UNet2DConditionModel.from_pretrained(path / "unet").eval()
    vae = AutoencoderKL.from_pretrained(path / "vae").eval()
    tok = CLIPTokenizer.from_pretrained(path / "tokenizer")
    text = CLIPTextModel.from_pretrained(path / "text_encoder").eval()
    with torch.no_grad():
        rgb = torch.tensor(image.astype(np.float32)).permute(2, 0, 1)[None] / 127.5 - 1.0  # 1
        H, W = rgb.shape[-2:]
        if resolution > 0:  # 2
            f = min(resolution / W, resolution / H)
            rgb = F.interpolate(rgb, (int(H * f), int(W * f)), mode="bilinear", antialias=True)
        ids = tok("", padding="do_not_pad", max_length=tok.model_max_length, truncation=True,
                  return_tensors="pt").input_ids  # 3
        assert ids.shape[1] == 2
        emb = text(ids)[0]
        sf = vae.config.scaling_factor
        latents = vae.encode(rgb).latent_dist.mode() * sf  # 4 (Lotus: .sample())
        task = torch.tensor([[1.0, 0.0]])
        task_emb = torch.cat([torch.sin(task), torch.cos(task)], dim=-1)  # 5
        pred = unet(latents, torch.tensor(999), encoder_hidden_states=emb, class_labels=task_emb,
                    return_dict=False)[0]
        img = vae.decode(pred / sf, return_dict=False)[0]  # 6
        img = (img / 2 + 0.5).clamp(0, 1)
        img = F.interpolate(img, (H, W), mode="nearest-exact")  # 7
        return img[0].mean(dim=0).numpy()  # 8


@pytest.mark.parametrize("model_index", [True, False])
def test_lotus_d_matches_its_published_pipeline(tmp_path, model_index):
    path = build_lotus_d_checkpoint(tmp_path / "lotus", model_index=model_index)
    pipe = SilicaPipeline.from_pretrained(path, device="cpu")
    p = pipe.profile
    assert (p.family, p.tasks, p.prediction_type, p.conditioning) == ("lotus-d", ("depth",), "sample", "switcher")
    assert p.switcher == {"depth": (1.0, 0.0)} and p.prompt_padding == "none" and p.pad_mode == "none"
    assert p.processing_resolution == 768
    for res in (64, 100):
        out = pipe(_images(), processing_resolution=res)
        assert out.glass_prob == [None] * len(SIZES)
        for img, got in zip(_images(), out.depth_map):
            ref = lotus_d_reference(path, img, res)
            err = float(np.abs(got - ref).max())
            _measure(f"lotus-d ({'model_index.json' if model_index else 'unet config only'})", err)
            assert got.shape == ref.shape and err <= TOL, (res, img.shape, err)


def test_lotus_disparity_checkpoints_are_named_so(tmp_path):
    path = build_lotus_d_checkpoint(tmp_path / "lotus-depth-d-v2-0-disparity")
    assert SilicaPipeline.from_pretrained(path, device="cpu").depth_kind == "disparity"
    path = build_lotus_d_checkpoint(tmp_path / "lotus-depth-d-v1-0")
    assert SilicaPipeline.from_pretrained(path, device="cpu").depth_kind == "depth"


def test_lotus_g_and_multistep_marigold_are_refused(tmp_path):
    with pytest.raises(ModelLoadError, match="Lotus-G .*starts from noise"):
        SilicaPipeline.from_pretrained(build_lotus_d_checkpoint(tmp_path / "g", generative=True), device="cpu")
    with pytest.raises(ModelLoadError, match="Lotus-G"):
        SilicaPipeline.from_pretrained(build_lotus_d_checkpoint(tmp_path / "g2", generative=True, model_index=False),
                                       device="cpu")
    multi = build_marigold_checkpoint(tmp_path / "m10", steps=10)
    with pytest.raises(ModelLoadError, match="multi-step Marigold.*--family marigold"):
        SilicaPipeline.from_pretrained(multi, device="cpu")
    pipe = SilicaPipeline.from_pretrained(multi, device="cpu", family="marigold")  # the user's explicit choice
    assert pipe.profile.sources["family"] == "argument"


# ----------------------------------------------------------------------------------------------
# the paper authors' release (public GitHub rtarun1/Silica): its published steps, restated from the table in
# docs/models.md in tests/release_reference.py


RELEASE_SIZES = [(131, 200), (97, 64), (48, 80), (61, 61)]
#: native (0), then resolutions that shrink the 200-px frame as 512 shrinks a 640-px one (0.8) and enlarge it as
#: 768 does (1.2)
RELEASE_RESOLUTIONS = (0, 160, 240)


@pytest.fixture(scope="module")
def release_dir(tmp_path_factory):
    from silica_core.model.factory import build_release_checkpoint

    return build_release_checkpoint(tmp_path_factory.mktemp("release") / "silica-v1-0", fp16=True)


@pytest.fixture(scope="module")
def release_pipe(release_dir):
    return SilicaPipeline.from_pretrained(release_dir, device="cpu")


def _release_images(seed: int = 11):
    rng = np.random.default_rng(seed)
    out = []
    for h, w in RELEASE_SIZES:  # smooth structure plus noise: maps with real variation at every size
        yy, xx = np.mgrid[0:h, 0:w]
        base = np.stack([128 + 100 * np.sin(xx / 9.0), 128 + 100 * np.cos(yy / 7.0), 255 * xx / w], -1)
        out.append(np.clip(base + rng.normal(0, 25, (h, w, 3)), 0, 255).astype(np.uint8))
    return out


def test_the_release_is_recognised_with_its_conventions(release_dir, release_pipe):
    import safetensors

    with safetensors.safe_open(str(release_dir / "unet" / "diffusion_pytorch_model.safetensors"), "pt") as f:
        assert f.get_tensor(next(iter(f.keys()))).dtype == torch.float16  # fp16 weights in the plain file
    p = release_pipe.profile
    assert (p.family, p.layout, p.tasks, p.depth_output) == ("silica", "silica-release", ("segmentation", "depth"),
                                                            "disparity")
    assert p.sources["family"] == "model_index.json _class_name='SILICA'"
    assert (p.conditioning, p.prompt_padding, p.prediction_type, p.step, p.timestep) == \
        ("prompt+switcher", "max_length", "sample", "x0", 999)
    assert p.prompts == {"segmentation": "predict glass segmentation", "depth": "predict depth map"}
    assert p.switcher == {"segmentation": (1.0, 0.0), "depth": (0.0, 1.0)}
    assert (p.size_rounding, p.resize_input, p.pad_mode, p.resize_output, p.glass_reduce, p.fit_select) == \
        ("trunc", "bilinear-antialias", "none", "nearest-exact", "minmax-max", "release")
    assert (p.processing_resolution, p.mask_threshold) == (768, 0.5)
    assert p.sources["processing_resolution"] == "release default"
    # the scheduler folder (SD2's v-prediction leftover) is not read: the release decodes x0
    assert json.loads((release_dir / "scheduler" / "scheduler_config.json").read_text())["prediction_type"] == \
        "v_prediction"
    assert release_pipe.info()["layout"] == "silica-release" and release_pipe.info()["mask_threshold"] == 0.5


@pytest.mark.parametrize("res", RELEASE_RESOLUTIONS)
def test_release_matches_its_published_steps(release_dir, release_pipe, res):
    images = _release_images()
    out = release_pipe(images, processing_resolution=res, batch_size=4)  # frames of different sizes, one call
    for img, glass, mask, depth in zip(images, out.glass_prob, out.mask, out.depth_map):
        ref_glass, ref_mask, ref_depth = release_reference(release_dir, img, res)
        assert glass.shape == depth.shape == img.shape[:2]
        e_glass, e_depth = float(np.abs(glass - ref_glass).max()), float(np.abs(depth - ref_depth).max())
        _measure("silica release: glass map", e_glass)
        _measure("silica release: depth map", e_depth)
        assert e_glass <= TOL and e_depth <= TOL, (res, img.shape, e_glass, e_depth)
        differ = mask != ref_mask
        assert not (differ & (np.abs(ref_glass - 0.5) > TOL)).any(), (res, img.shape, int(differ.sum()))
        assert 0 < mask.mean() < 1 or ref_glass.max() - ref_glass.min() < 0.1  # a real cut through the map


def _sensor_from(depth_map: np.ndarray, mask: np.ndarray, rng) -> np.ndarray:
    """A 16-bit millimetre sensor frame whose background follows the map (so the fit is well posed): a hole
    pattern, and wrong readings (the wall behind) inside the glass."""
    disp = 0.2 + 1.6 * depth_map  # 1/m: 0.2 .. 1.8 -> 5 m .. 0.56 m
    mm = np.round(1000.0 / disp * (1 + rng.normal(0, 0.003, disp.shape)))
    mm[rng.random(disp.shape) < 0.05] = 0  # holes
    mm[mask] = 6000  # the sensor sees through the glass
    mm[:3, :3] = 1  # 1 mm readings: the release leaves them out of its fit
    return mm.astype(np.uint16)


@pytest.mark.parametrize("res", (0, 160))
def test_release_fused_depth_matches_its_published_steps(release_dir, release_pipe, res):
    from silica_protocol.maths.frame import process_frame
    from silica_protocol.maths.units import UnitDepth

    rng = np.random.default_rng(3)
    images = _release_images(seed=12)
    out = release_pipe(images, processing_resolution=res)
    compared = 0
    for img, mask, depth in zip(images, out.mask, out.depth_map):
        _, ref_mask, ref_depth = release_reference(release_dir, img, res)
        units = _sensor_from(ref_depth, ref_mask, rng)
        ref_fused, scale, ref_disp = release_fusion(ref_depth, ref_mask, units.astype(np.float32) / 1000.0)
        assert scale > 0
        for sensor in (units.astype(np.float32) / 1000.0, UnitDepth(units, 1000.0)):  # both sensor kinds
            res_ = process_frame(depth, mask, sensor, space=release_pipe.depth_kind, fusion="replace",
                                 fit_select=release_pipe.profile.fit_select)
            assert res_.alignment.ok, res_.alignment
            fused = res_.fused_depth
            posed = (mask == ref_mask) & (ref_disp > 1e-3)  # the fit is well posed there
            both = posed & (ref_fused > 0)
            err = float(np.abs(fused[both] - ref_fused[both]).max())
            _measure("silica release: fused depth (metres, where the fit is well posed)", err, tolerance=1e-3)
            assert err <= 1e-3, (res, img.shape, err)
            assert np.isnan(fused[posed & (ref_fused == 0)]).all()  # no reading: invalid in both
            compared += int(both.sum())
    assert compared > 10000


@pytest.mark.parametrize("inverted", [False, True])
def test_the_releases_own_rule_is_available_and_exact(release_dir, release_pipe, inverted):
    """``alignment="release"``: what the release's infer.py / ROS node write, pixel for pixel (0 = no reading),
    including a fit with a negative scale (which this project refuses) and the clip that gives 1000 m."""
    from silica_protocol.maths.frame import process_frame

    img = _release_images(seed=16)[1]
    _, ref_mask, ref_depth = release_reference(release_dir, img, 0)
    pred = release_pipe([img], processing_resolution=0)[0]
    units = _sensor_from(1.0 - ref_depth if inverted else ref_depth, ref_mask, np.random.default_rng(5))
    sensor = units.astype(np.float32) / 1000.0
    ref_fused, scale, ref_disp = release_fusion(ref_depth, ref_mask, sensor)
    assert (scale < 0) == inverted
    checked = process_frame(pred.depth_map, pred.mask, sensor, fit_select="release")
    released = process_frame(pred.depth_map, pred.mask, sensor, alignment="release")
    assert checked.alignment.ok != inverted and released.alignment.ok
    got = np.nan_to_num(released.fused_depth)
    np.testing.assert_allclose(got, ref_fused, rtol=2e-5, atol=0)
    if inverted:
        assert "used anyway" in released.alignment.reason
        assert np.isnan(checked.fused_depth[pred.mask]).all()  # this project: no depth from a nonsense fit
    clipped = np.clip(ref_disp, -1.0, 0.5)  # a fit whose aligned disparity falls below 1e-3 somewhere: 1000 m there
    from silica_protocol.maths.geometry import Alignment, aligned_depth

    low = aligned_depth(clipped - 0.45, Alignment(1.0, 0.0, 100, 0.0, True), clip_disparity=1e-3)
    assert (low[clipped - 0.45 <= 1e-3] == np.float32(1) / np.float32(1e-3)).all() and (clipped - 0.45 <= 1e-3).any()


def test_release_fit_leaves_out_what_the_release_leaves_out(release_pipe):
    """The fit's pixel rule is the profile's: with this project's rule the 1 mm readings and the far clamped
    predictions (<= 1e-3) take part and move the fit."""
    from silica_protocol.maths.frame import process_frame

    img = _release_images(seed=13)[0]
    pred = release_pipe([img], processing_resolution=0)[0]
    depth = pred.depth_map.copy()
    depth[:20] = 0.0  # a saturated far region
    units = _sensor_from(depth, pred.mask, np.random.default_rng(4)).astype(np.float32) / 1000.0
    units[:20] = 20.0  # whose sensor readings do not follow the affine map
    a = process_frame(depth, pred.mask, units, fit_select="release").alignment
    b = process_frame(depth, pred.mask, units, fit_select="valid").alignment
    assert a.points_used < b.points_used and abs(a.scale - b.scale) > 1e-3 * abs(a.scale)


@pytest.fixture(scope="module")
def exported_default(tmp_path_factory):
    """The shipped (trained) default, exported to the release's layout: real weights, as batching meets them."""
    from silica_core.model.factory import export_release

    return SilicaPipeline.from_pretrained(export_release(None, tmp_path_factory.mktemp("exp") / "silica"),
                                          device="cpu")


@pytest.mark.parametrize("res", (0, 256))
def test_release_batching_does_not_change_a_frame(exported_default, shared_data, res):
    """A frame alone (the release's batch of 2: its two tasks) and batched with two other real photos of its size
    (a U-Net / decoder batch of 6) agree to 1e-5. (torch's CPU kernels round a float32 ulp differently at another
    batch size; the random tiny checkpoints of the conformance tests amplify that to 1.5e-5 through their
    untrained decoder, trained weights to 3e-6.)"""
    from PIL import Image

    names = ("cleargrasp_080_rgb.jpg", "cleargrasp_130_rgb.jpg", "translab_demo_2.png")
    frames = [np.asarray(Image.open(p).convert("RGB").resize((160, 120)))
              for p in [shared_data / "glass_gt" / names[0], shared_data / "glass_gt" / names[1],
                        shared_data / "glass_wild" / names[2]]]
    pipe = exported_default
    alone = pipe([frames[0]], processing_resolution=res)
    batched = pipe(frames, processing_resolution=res, batch_size=3)
    for name in ("glass_prob", "depth_map"):
        err = float(np.abs(getattr(alone, name)[0] - getattr(batched, name)[0]).max())
        _measure("silica release: a frame in a batch of 3 against alone (trained weights)", err, tolerance=1e-5)
        assert err <= 1e-5, (name, err)
    assert np.abs(batched.depth_map[0] - batched.depth_map[1]).max() > 1e-3  # three frames, three answers


def test_release_at_model_size_enlarges_to_the_input_answer(release_pipe):
    from silica_protocol.maths.resize import enlarge

    img = _release_images(seed=14)[0]
    prepared = release_pipe.prepare(img, processing_resolution=100)
    raw = release_pipe.forward([prepared])[0]
    full = release_pipe.finish(prepared, raw)
    small = release_pipe.finish(prepared, raw, at="model")
    assert small.glass_prob.shape[0] < img.shape[0]
    big = enlarge(small.glass_prob, img.shape[:2], release_pipe.map_resize)
    np.testing.assert_array_equal(big, full.glass_prob)
    np.testing.assert_array_equal(big > 0.5, full.mask)


def test_a_silica_json_that_disagrees_with_the_release_is_an_error(tmp_path):
    from silica_core.model.factory import build_release_checkpoint
    from silica_core.model.profile import resolve_profile

    path = build_release_checkpoint(tmp_path / "r", fp16=False)
    (path / "silica.json").write_text(json.dumps({"processing_resolution": 512, "mask_threshold": 0.4}))
    p = resolve_profile(path)  # the release's run-time parameters: agreed
    assert (p.layout, p.processing_resolution, p.mask_threshold) == ("silica-release", 512, 0.4)
    assert p.sources["processing_resolution"] == "silica.json"
    for bad, field in (({"task_switcher": "clip"}, "task_switcher"), ({"pad_multiple": 64}, "pad_multiple"),
                       ({"prompts": {"segmentation": "glass", "depth": "depth"}}, "prompts"),
                       ({"family": "lotus-d"}, "family")):
        (path / "silica.json").write_text(json.dumps(bad))
        with pytest.raises(ModelLoadError, match=f"{field}.*(disagree|release)"):
            resolve_profile(path)
    (path / "silica.json").write_text(json.dumps({"task_switcher": "clip+positional", "pad_mode": "none"}))
    assert resolve_profile(path).layout == "silica-release"  # what the release computes anyway


@pytest.mark.parametrize("repo_id", ["silica-mirage/silica-v1-0", "rtarun1/silica-v1-0"])
def test_the_release_hub_ids_load_from_the_cache_first_and_say_what_to_do_offline(tmp_path, monkeypatch, repo_id):
    """The hub ids the release names: a copy in the local hub cache loads with no network (as the hub library
    lays a download out: refs/main -> snapshots/<commit>/); without one, the message says how to bring it."""
    import huggingface_hub.constants as hub_constants

    from silica_core.model.factory import build_release_checkpoint
    from silica_core.model.pipeline import check_load_args

    monkeypatch.setattr(hub_constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(hub_constants, "HF_HUB_OFFLINE", True)
    t0 = time.monotonic()
    with pytest.raises(ModelLoadError, match=f"{repo_id}.*paper authors' SILICA release.*--model /models/silica-v1-0"):
        check_load_args(repo_id)
    assert time.monotonic() - t0 < 30
    repo = tmp_path / "hub" / ("models--" + repo_id.replace("/", "--"))
    commit = "0" * 40
    build_release_checkpoint(repo / "snapshots" / commit, fp16=False)
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit)
    pipe = SilicaPipeline.from_pretrained(repo_id, device="cpu")
    assert (pipe.profile.family, pipe.profile.layout, pipe.source) == ("silica", "silica-release", repo_id)
    assert pipe.profile.name == "silica-v1-0"


def test_a_checkpoint_trained_here_exports_to_the_release_layout_and_loads_back_bit_identical(tmp_path):
    from silica_core.cli import main
    from silica_core.model.checkpoint import DEFAULT_MODEL_DIR
    from silica_core.model.factory import build_checkpoint, export_release
    from silica_core.model.pipeline import encode_prompts

    out = tmp_path / "exported"
    assert main(["export", "default", str(out)]) == 0
    exported = SilicaPipeline.from_pretrained(out, device="cpu")
    original = SilicaPipeline.from_pretrained(None, device="cpu")
    p = exported.profile
    assert (p.layout, p.name, p.processing_resolution) == ("silica-release", original.profile.name,
                                                           original.profile.processing_resolution)
    assert json.loads((out / "model_index.json").read_text())["_class_name"] == "SILICA"
    for name in ("vae", "unet"):
        got, want = getattr(exported, name).state_dict(), getattr(original, name).state_dict()
        extra = {k for k in got if k.startswith("class_embedding.")}
        assert set(got) - extra == set(want) and (name == "unet") == bool(extra)
        assert all(torch.equal(got[k], want[k]) for k in want)
        assert all(not got[k].any() for k in extra if "linear_2" in k)
    for t in ("segmentation", "depth"):
        assert torch.equal(exported.conditions[t], original.conditions[t])
    for f in ("model.safetensors", "config.json"):
        assert (out / "text_encoder" / f).read_bytes() == (DEFAULT_MODEL_DIR / "text_encoder" / f).read_bytes()
    # the original's own U-Net (no class embedding) under the release's conventions computes the same, bit for bit
    import dataclasses

    as_release = SilicaPipeline(original.unet, original.vae, encode_prompts(DEFAULT_MODEL_DIR, p), dataclasses.replace(
        p, conditioning="prompt", switcher=None), device=original.device, dtype=original.dtype)
    img = _release_images(seed=15)[0]
    a, b = exported([img]), as_release([img])
    assert np.array_equal(a.glass_prob[0], b.glass_prob[0]) and np.array_equal(a.depth_map[0], b.depth_map[0])
    # what the release would not compute faithfully is refused
    positional = build_checkpoint(tmp_path / "pos", positional_switcher=True)
    with pytest.raises(ModelLoadError, match="positional conditioning"):
        export_release(positional, tmp_path / "no")
    assert main(["export", str(positional), str(tmp_path / "no2")]) == 1
    assert main(["export", "default", str(out)]) == 1  # never over a non-empty folder
