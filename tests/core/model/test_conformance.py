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
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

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


def _measure(case: str, err: float, n: int = 1) -> None:
    m = MEASURED.setdefault(case, {"max_abs": 0.0, "maps": 0, "tolerance": TOL})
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
