"""Build SILICA checkpoints from the real diffusers / transformers classes.

Two families of configs:

- ``tiny``: a few-MB model with the Stable Diffusion 2 architecture shape (4-level VAE with an 8x
  latent, 4-level cross-attention U-Net, CLIP text encoder + BPE tokenizer). It is what the
  project trains on CPU and ships as the default (``silica_core/weights/default``).
- ``sd2``: the full-size Stable Diffusion 2 configs (U-Net 866 M, VAE 84 M), with random weights,
  for GPU benchmarks when no real checkpoint is at hand.

``build_marigold_checkpoint`` / ``build_lotus_d_checkpoint`` write tiny random checkpoints in those
projects' own layouts (Marigold's saved by diffusers' ``MarigoldDepthPipeline`` itself).

``build_checkpoint(out_dir, ...)`` writes a diffusers-layout directory (``vae/``, ``unet/``,
``text_encoder/``, ``tokenizer/``) plus ``silica.json`` that ``SilicaPipeline.from_pretrained``
loads.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from silica_core.model.config import SilicaConfig

# ----------------------------------------------------------------------------------------------
# tokenizer: a small byte-level BPE vocabulary in CLIP's format

#: Words that get whole-word tokens; anything else still tokenises, byte by byte.
TOKENIZER_WORDS = (
    "predict", "glass", "segmentation", "depth", "map", "estimate", "mask", "the", "a", "of",
    "transparent", "surface", "disparity", "normal", "image",
)


def _bytes_to_unicode() -> dict[int, str]:
    """CLIP/GPT-2's reversible byte -> printable unicode mapping."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, (chr(c) for c in cs)))


def build_tokenizer_files(out_dir: str | os.PathLike, words=TOKENIZER_WORDS) -> None:
    """Write ``vocab.json`` and ``merges.txt`` of a tiny CLIP BPE vocabulary to ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    chars = list(_bytes_to_unicode().values())
    vocab: list[str] = chars + [c + "</w>" for c in chars]
    merges: list[tuple[str, str]] = []
    seen = set(vocab)
    for word in words:
        symbols = list(word[:-1]) + [word[-1] + "</w>"]
        while len(symbols) > 1:
            pair = (symbols[0], symbols[1])
            merged = pair[0] + pair[1]
            if pair not in merges:
                merges.append(pair)
            if merged not in seen:
                vocab.append(merged)
                seen.add(merged)
            symbols = [merged] + symbols[2:]
    vocab += ["<|startoftext|>", "<|endoftext|>"]
    (out / "vocab.json").write_text(json.dumps({tok: i for i, tok in enumerate(vocab)}, ensure_ascii=False))
    (out / "merges.txt").write_text("#version: 0.2\n" + "\n".join(f"{a} {b}" for a, b in merges) + "\n")


def build_tokenizer(words=TOKENIZER_WORDS):
    from transformers import CLIPTokenizer

    with tempfile.TemporaryDirectory() as tmp:
        build_tokenizer_files(tmp, words)
        return CLIPTokenizer(vocab=str(Path(tmp) / "vocab.json"), merges=str(Path(tmp) / "merges.txt"),
                             model_max_length=77)


# ----------------------------------------------------------------------------------------------
# configs


def tiny_configs(*, positional_switcher: bool = False, vocab_size: int = 600) -> dict[str, dict[str, Any]]:
    """Configs of the tiny SD2-shaped model (about 1 M VAE, 3-4 M U-Net, 0.1 M text parameters)."""
    text_dim = 64
    unet: dict[str, Any] = dict(
        sample_size=32,
        in_channels=4,
        out_channels=4,
        down_block_types=("CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
        block_out_channels=(32, 64, 64, 96),
        layers_per_block=1,
        norm_num_groups=16,
        cross_attention_dim=text_dim,
        attention_head_dim=8,
        use_linear_projection=True,
    )
    if positional_switcher:
        unet.update(class_embed_type="projection", projection_class_embeddings_input_dim=4)
    vae = dict(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        block_out_channels=(16, 32, 64, 64),
        layers_per_block=1,
        latent_channels=4,
        norm_num_groups=8,
        sample_size=256,
        scaling_factor=1.0,
    )
    text = dict(
        vocab_size=vocab_size,
        hidden_size=text_dim,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        max_position_embeddings=77,
        projection_dim=text_dim,
        bos_token_id=vocab_size - 2,
        eos_token_id=vocab_size - 1,
        pad_token_id=vocab_size - 1,
    )
    return {"unet": unet, "vae": vae, "text_encoder": text}


def sd2_configs(*, positional_switcher: bool = False) -> dict[str, dict[str, Any]]:
    """Stable Diffusion 2 (768-v) configs: U-Net 866 M, VAE 84 M, OpenCLIP-H text tower (1024-d)."""
    unet: dict[str, Any] = dict(
        sample_size=96,
        in_channels=4,
        out_channels=4,
        down_block_types=("CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
        block_out_channels=(320, 640, 1280, 1280),
        layers_per_block=2,
        cross_attention_dim=1024,
        attention_head_dim=(5, 10, 20, 20),
        use_linear_projection=True,
        norm_num_groups=32,
    )
    if positional_switcher:
        unet.update(class_embed_type="projection", projection_class_embeddings_input_dim=4)
    vae = dict(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        block_out_channels=(128, 256, 512, 512),
        layers_per_block=2,
        latent_channels=4,
        norm_num_groups=32,
        sample_size=768,
        scaling_factor=0.18215,
    )
    text = dict(
        vocab_size=49408,
        hidden_size=1024,
        intermediate_size=4096,
        num_hidden_layers=23,
        num_attention_heads=16,
        max_position_embeddings=77,
        projection_dim=512,
        hidden_act="gelu",
    )
    return {"unet": unet, "vae": vae, "text_encoder": text}


def build_modules(configs: dict[str, dict[str, Any]], *, seed: int = 0):
    """Instantiate ``(unet, vae, text_encoder)`` with seeded random weights."""
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    torch.manual_seed(seed)
    unet = UNet2DConditionModel(**configs["unet"])
    vae = AutoencoderKL(**configs["vae"])
    text = CLIPTextModel(CLIPTextConfig(**configs["text_encoder"]))
    return unet, vae, text


def save_checkpoint(out_dir, unet, vae, text_encoder, tokenizer, config: SilicaConfig) -> Path:
    """Write a diffusers-layout checkpoint with ``silica.json``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    unet.save_pretrained(out / "unet", safe_serialization=True)
    vae.save_pretrained(out / "vae", safe_serialization=True)
    text_encoder.save_pretrained(out / "text_encoder", safe_serialization=True)
    tokenizer.save_pretrained(out / "tokenizer")
    config.save(out / "silica.json")
    return out


def build_checkpoint(
    out_dir,
    *,
    family: str = "tiny",
    positional_switcher: bool = False,
    seed: int = 0,
    config: SilicaConfig | None = None,
) -> Path:
    """Build and save a randomly initialised checkpoint of the given family."""
    tok = build_tokenizer()
    if family == "tiny":
        cfgs = tiny_configs(positional_switcher=positional_switcher, vocab_size=len(tok))
    elif family == "sd2":
        cfgs = sd2_configs(positional_switcher=positional_switcher)
    else:
        raise ValueError(f"unknown family {family!r} (tiny, sd2)")
    unet, vae, text = build_modules(cfgs, seed=seed)
    cfg = config or SilicaConfig(
        name=f"silica-{family}-random",
        task_switcher="positional" if positional_switcher else "clip",
        processing_resolution=256 if family == "tiny" else 768,
    )
    return save_checkpoint(out_dir, unet, vae, text, tok, cfg)


# ----------------------------------------------------------------------------------------------
# other projects' layouts (tiny, random): what users bring, for the loader and its conformance tests

#: Marigold's real DDIM settings (v1-1: trailing spacing); tests vary prediction type and spacing.
MARIGOLD_SCHEDULER = dict(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012, clip_sample=False,
                          num_train_timesteps=1000, set_alpha_to_one=False, steps_offset=1)


def build_marigold_checkpoint(out, *, prediction_type: str = "depth", scheduler_prediction: str = "v_prediction",
                   spacing: str = "trailing", processing_resolution: int = 64, steps: int = 1,
                   seed: int = 0) -> Path:
    """A tiny random Marigold depth checkpoint saved by ``diffusers.MarigoldDepthPipeline.save_pretrained``
    (model_index.json, scheduler/, an 8-channel U-Net, vae/, text_encoder/, tokenizer/): what a hub
    download of a Marigold-family checkpoint holds, for trying the loader and the conformance tests."""
    from diffusers import DDIMScheduler, MarigoldDepthPipeline

    out = Path(out)
    tok = build_tokenizer()
    cfgs = tiny_configs(vocab_size=len(tok))
    cfgs["unet"]["in_channels"] = 8
    unet, vae, text = build_modules(cfgs, seed=seed)
    scheduler = DDIMScheduler(prediction_type=scheduler_prediction, timestep_spacing=spacing, **MARIGOLD_SCHEDULER)
    pipe = MarigoldDepthPipeline(unet=unet, vae=vae, scheduler=scheduler, text_encoder=text, tokenizer=tok,
                                 prediction_type=prediction_type, default_denoising_steps=steps,
                                 default_processing_resolution=processing_resolution)
    pipe.save_pretrained(out)
    return out


def build_lotus_d_checkpoint(out, *, model_index: bool = True, seed: int = 0, generative: bool = False) -> Path:
    """A tiny random checkpoint in Lotus-D's layout (an SD2 folder whose U-Net has a 4-d projection class
    embedding and 4 input channels; SD2's v-prediction scheduler left in place), module by module;
    ``model_index.json`` names ``LotusDPipeline`` when asked; ``generative=True`` gives Lotus-G's layout."""
    from diffusers import DDIMScheduler

    out = Path(out)
    tok = build_tokenizer()
    cfgs = tiny_configs(positional_switcher=True, vocab_size=len(tok))
    if generative:  # Lotus-G: image latent + noise latent
        cfgs["unet"]["in_channels"] = 8
    unet, vae, text = build_modules(cfgs, seed=seed)
    out.mkdir(parents=True, exist_ok=True)
    unet.save_pretrained(out / "unet")
    vae.save_pretrained(out / "vae")
    text.save_pretrained(out / "text_encoder")
    tok.save_pretrained(out / "tokenizer")
    # what SD2 left behind: a v-prediction scheduler that Lotus' x0 method does not use
    DDIMScheduler(prediction_type="v_prediction", **MARIGOLD_SCHEDULER).save_pretrained(out / "scheduler")
    if model_index:
        (out / "model_index.json").write_text(json.dumps({
            "_class_name": "LotusGPipeline" if generative else "LotusDPipeline", "_diffusers_version": "0.28.0",
            "scheduler": ["diffusers", "DDIMScheduler"], "text_encoder": ["transformers", "CLIPTextModel"],
            "tokenizer": ["transformers", "CLIPTokenizer"], "unet": ["diffusers", "UNet2DConditionModel"],
            "vae": ["diffusers", "AutoencoderKL"]}))
    return out


# ----------------------------------------------------------------------------------------------
# the paper authors' release (public GitHub rtarun1/Silica): a diffusers pipeline folder named SILICA

#: what the release's ``model_index.json`` lists (``SILICA`` subclasses diffusers' Stable Diffusion pipeline:
#: its optional safety checker, feature extractor and image encoder are saved as null)
RELEASE_MODEL_INDEX = {
    "_class_name": "SILICA", "_diffusers_version": "0.30.0",
    "feature_extractor": [None, None], "image_encoder": [None, None], "requires_safety_checker": False,
    "safety_checker": [None, None], "scheduler": ["diffusers", "DDIMScheduler"],
    "text_encoder": ["transformers", "CLIPTextModel"], "tokenizer": ["transformers", "CLIPTokenizer"],
    "unet": ["diffusers", "UNet2DConditionModel"], "vae": ["diffusers", "AutoencoderKL"],
}


def _write_release_index(out: Path) -> None:
    (out / "model_index.json").write_text(json.dumps(RELEASE_MODEL_INDEX, indent=2) + "\n")
    # what SD2 left behind in the folder: a v-prediction DDIM scheduler that the release's single step ignores
    from diffusers import DDIMScheduler

    DDIMScheduler(prediction_type="v_prediction", **MARIGOLD_SCHEDULER).save_pretrained(out / "scheduler")


def build_release_checkpoint(out, *, seed: int = 0, fp16: bool = True) -> Path:
    """A tiny random checkpoint in the release's layout: ``model_index.json`` naming ``SILICA`` (safety checker,
    feature extractor and image encoder null), an SD2-shaped U-Net with 4 input channels and a projection class
    embedding over the 4-d sin/cos switcher, the VAE, CLIP text encoder and tokenizer, SD2's leftover
    v-prediction scheduler, and no ``silica.json``. ``fp16``: the weights stored as float16 in the plain files
    (no variant), as the release's ``from_pretrained(..., torch_dtype=float16)`` reads them."""
    out = Path(out)
    tok = build_tokenizer()
    unet, vae, text = build_modules(tiny_configs(positional_switcher=True, vocab_size=len(tok)), seed=seed)
    if fp16:
        unet, vae, text = unet.half(), vae.half(), text.half()
    out.mkdir(parents=True, exist_ok=True)
    unet.save_pretrained(out / "unet")
    vae.save_pretrained(out / "vae")
    text.save_pretrained(out / "text_encoder")
    tok.save_pretrained(out / "tokenizer")
    _write_release_index(out)
    return out


def export_release(source, out) -> Path:
    """Write a checkpoint trained here (``silica.json``, CLIP task prompts) in the release's layout, so the
    release's own code and every tool built for it load it: the VAE, text encoder and tokenizer copied byte for
    byte; the U-Net given the release's projection class embedding, initialised to zero so that it adds exactly
    nothing (the U-Net computes what it computed before, bit for bit); ``model_index.json`` naming ``SILICA``;
    and a ``silica.json`` holding only the release's run-time parameters (name, processing resolution, mask
    threshold, timestep). The release always conditions on its two text prompts with 77 tokens: a checkpoint
    trained with other prompts, or with the positional switcher, cannot be exported and is refused."""
    import shutil

    from diffusers import UNet2DConditionModel

    from silica_core.model.checkpoint import check_modules, resolve_source
    from silica_core.model.profile import _SILICA_RELEASE, RELEASE_PARAMETERS, resolve_profile
    from silica_protocol.errors import ModelLoadError

    src = resolve_source(source)
    profile = resolve_profile(src)
    check_modules(src)
    if profile.layout != "silica":
        raise ModelLoadError(f"{src}: only this project's checkpoints (silica.json) are exported; this one is "
                             f"layout {profile.layout!r}")
    if profile.conditioning != "prompt" or profile.prompts != _SILICA_RELEASE["prompts"] or \
            profile.prompt_padding != "max_length" or profile.tasks != _SILICA_RELEASE["tasks"]:
        raise ModelLoadError(f"{src}: the release conditions on the prompts {_SILICA_RELEASE['prompts']} padded to 77 "
                             f"tokens; this checkpoint was trained with {profile.task_switcher} conditioning and "
                             f"prompts {profile.prompts}, so the release would not compute what it learnt")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise ModelLoadError(f"{out} exists and is not empty")
    out.mkdir(parents=True, exist_ok=True)
    for module in ("vae", "text_encoder", "tokenizer"):
        shutil.copytree(src / module, out / module)
    unet = UNet2DConditionModel.from_pretrained(src / "unet")
    cfg = dict(unet.config)
    cfg.update(class_embed_type="projection", projection_class_embeddings_input_dim=4)
    released = UNet2DConditionModel.from_config(cfg)
    missing, unexpected = released.load_state_dict(unet.state_dict(), strict=False)
    if unexpected or any(not k.startswith("class_embedding.") for k in missing):
        raise ModelLoadError(f"{src}: the U-Net's weights do not fit the release's U-Net ({missing}, {unexpected})")
    with torch.no_grad():
        for param in released.class_embedding.parameters():
            param.zero_()  # linear_2 = 0: the switcher's embedding is 0, and emb + 0 == emb exactly
    if unet.dtype != released.dtype:
        released = released.to(dtype=unet.dtype)
    released.save_pretrained(out / "unet")
    _write_release_index(out)
    params = {k: getattr(profile, k) for k in RELEASE_PARAMETERS}
    (out / "silica.json").write_text(json.dumps(params, indent=2) + "\n")
    return out
