"""Every way a real checkpoint folder used to load silently wrong or fail confusingly now gives either
the right computation or one clear message (issue: real checkpoints)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from silica_core.model import checkpoint
from silica_core.model.factory import build_checkpoint, build_lotus_d_checkpoint, build_marigold_checkpoint
from silica_core.model.pipeline import SilicaPipeline, encode_prompts
from silica_core.model.profile import resolve_profile
from silica_protocol.errors import ModelLoadError


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return build_checkpoint(tmp_path_factory.mktemp("ck") / "tiny", seed=1)


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _edit_json(path: Path, **changes) -> None:
    d = json.loads(path.read_text())
    d.update(changes)
    path.write_text(json.dumps(d))


def test_fp16_variant_only_folder_is_found_and_loaded(tmp_path, tiny, rng):
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextModel

    out = _copy(tiny, tmp_path / "variant")
    for name, cls in (("unet", UNet2DConditionModel), ("vae", AutoencoderKL), ("text_encoder", CLIPTextModel)):
        m = cls.from_pretrained(tiny / name)
        shutil.rmtree(out / name)
        m.save_pretrained(out / name, variant="fp16")  # fp32 tensors, variant file names only
        assert not list((out / name).glob("*model.safetensors"))
    assert checkpoint.weight_variant(out / "unet") == "fp16"
    img = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    a = SilicaPipeline.from_pretrained(tiny, device="cpu")([img])
    b = SilicaPipeline.from_pretrained(out, device="cpu")([img])
    np.testing.assert_array_equal(a.depth_map[0], b.depth_map[0])
    with pytest.raises(ModelLoadError, match="no weight file of variant 'bf16'"):
        SilicaPipeline.from_pretrained(out, device="cpu", variant="bf16")


def test_text_encoder_runs_in_the_requested_dtype(tiny):
    from transformers import CLIPTextModel, CLIPTokenizer

    profile = resolve_profile(tiny)
    emb = encode_prompts(tiny, profile, torch.float16)
    assert emb["depth"].dtype == torch.float16
    tok = CLIPTokenizer.from_pretrained(tiny / "tokenizer")
    te = CLIPTextModel.from_pretrained(tiny / "text_encoder", torch_dtype=torch.float16)
    ids = tok(["predict depth map"], padding="max_length", max_length=77, truncation=True, return_tensors="pt").input_ids
    with torch.no_grad():
        ref = te(ids)[0]
    torch.testing.assert_close(emb["depth"], ref, rtol=0, atol=0)


@pytest.mark.parametrize("part,message", [
    ("tokenizer", r"tokenizer/ is missing \(expected a CLIP tokenizer"),
    ("text_encoder", r"text_encoder/ is missing \(expected config.json and model"),
    ("vae", r"missing vae/"),
])
def test_a_missing_part_is_named_with_what_belongs_there(tmp_path, tiny, part, message):
    out = _copy(tiny, tmp_path / "broken")
    shutil.rmtree(out / part)
    with pytest.raises(ModelLoadError, match=message):
        SilicaPipeline.from_pretrained(out, device="cpu")


def test_a_module_without_weights_is_named(tmp_path, tiny):
    out = _copy(tiny, tmp_path / "noweights")
    (out / "unet" / "diffusion_pytorch_model.safetensors").unlink()
    with pytest.raises(ModelLoadError, match=r"unet/ has no weight file"):
        SilicaPipeline.from_pretrained(out, device="cpu")


def test_no_silica_json_and_no_model_index_is_refused_not_guessed(tmp_path, tiny):
    out = _copy(tiny, tmp_path / "bare")
    (out / "silica.json").unlink()
    with pytest.raises(ModelLoadError, match="cannot tell which family.*--family"):
        SilicaPipeline.from_pretrained(out, device="cpu")
    pipe = SilicaPipeline.from_pretrained(out, device="cpu", family="silica")  # the user says so
    assert pipe.profile.family == "silica" and pipe.profile.sources["family"] == "argument"


def test_a_marigold_folder_is_served_as_marigold_depth(tmp_path):
    path = build_marigold_checkpoint(tmp_path / "m", prediction_type="depth")
    p = resolve_profile(path)
    assert (p.family, p.depth_output, p.prompt_padding, p.conditioning) == ("marigold", "depth", "none", "prompt")
    assert p.sources["depth_output"] == "model_index.json prediction_type"
    assert p.sources["prediction_type"] == "scheduler/scheduler_config.json prediction_type"


def test_switcher_setting_against_the_unet_is_an_error(tmp_path, tiny):
    out = _copy(tiny, tmp_path / "contra")
    _edit_json(out / "silica.json", task_switcher="positional")
    with pytest.raises(ModelLoadError, match="positional switcher.*class_embed_type=None"):
        SilicaPipeline.from_pretrained(out, device="cpu")
    lotus = build_lotus_d_checkpoint(tmp_path / "lotus")
    (lotus / "silica.json").write_text(json.dumps({"family": "silica", "task_switcher": "clip"}))
    with pytest.raises(ModelLoadError, match="class_embed_type='projection'.*prompt conditioning"):
        SilicaPipeline.from_pretrained(lotus, device="cpu")


def test_pad_multiple_that_misaligns_the_decoder_is_an_error(tmp_path, tiny):
    out = _copy(tiny, tmp_path / "pad1")
    _edit_json(out / "silica.json", pad_multiple=1)
    with pytest.raises(ModelLoadError, match="pad_multiple=1 is not a multiple of the VAE's downsampling factor 8"):
        SilicaPipeline.from_pretrained(out, device="cpu")


def test_lcm_and_thresholding_schedulers_are_refused(tmp_path):
    path = build_marigold_checkpoint(tmp_path / "m")
    cfg = path / "scheduler" / "scheduler_config.json"
    _edit_json(cfg, _class_name="LCMScheduler")
    with pytest.raises(ModelLoadError, match="LCMScheduler is not supported"):
        resolve_profile(path)
    _edit_json(cfg, _class_name="DDIMScheduler", thresholding=True)
    with pytest.raises(ModelLoadError, match="thresholding"):
        resolve_profile(path)
    (cfg).unlink()
    with pytest.raises(ModelLoadError, match="missing scheduler/scheduler_config.json"):
        resolve_profile(path)


def test_marigold_normals_are_refused(tmp_path):
    path = build_marigold_checkpoint(tmp_path / "m")
    _edit_json(path / "model_index.json", _class_name="MarigoldNormalsPipeline")
    with pytest.raises(ModelLoadError, match="surface normals, not depth"):
        resolve_profile(path)


def test_hub_repos_with_only_bin_weights_fetch_the_bin_files(tmp_path, monkeypatch):
    """A hub id downloads json/txt/safetensors first; folders left without weights get their .bin."""
    import huggingface_hub

    calls = []

    def fake_snapshot_download(repo_id, local_files_only=False, allow_patterns=None, **kw):  # noqa: ARG001
        calls.append((local_files_only, tuple(allow_patterns or ())))
        if local_files_only:
            raise FileNotFoundError("not cached")
        root = tmp_path / "snap"
        for m in ("unet", "vae", "text_encoder"):
            (root / m).mkdir(parents=True, exist_ok=True)
            (root / m / "config.json").write_text("{}")
        (root / "unet" / "diffusion_pytorch_model.safetensors").write_bytes(b"x")
        if any(p.endswith(".bin") for p in allow_patterns):
            (root / "vae" / "diffusion_pytorch_model.bin").write_bytes(b"x")
            (root / "text_encoder" / "pytorch_model.bin").write_bytes(b"x")
        return str(root)

    monkeypatch.setattr(huggingface_hub, "snapshot_download", fake_snapshot_download)
    path = checkpoint.resolve_source("someone/marigold-old")
    assert calls[0][0] is True and "*.safetensors" in calls[1][1] and "*.bin" not in calls[1][1]
    assert calls[2][1] == ("vae/*.bin", "text_encoder/*.bin")
    assert (path / "vae" / "diffusion_pytorch_model.bin").exists()


def test_a_depth_only_family_asked_for_a_mask_is_an_error(tmp_path):
    path = build_marigold_checkpoint(tmp_path / "m")
    (path / "silica.json").write_text(json.dumps({"family": "marigold", "tasks": ["segmentation", "depth"]}))
    with pytest.raises(ModelLoadError, match="silica.json asks a marigold checkpoint for glass segmentation.*depth-only"):
        resolve_profile(path)
