"""Tiny random checkpoints in other projects' layouts, written by those projects' own savers.

- Marigold: ``diffusers.MarigoldDepthPipeline(...).save_pretrained`` (model_index.json, scheduler/,
  unet/ with 8 input channels, vae/, text_encoder/, tokenizer/), exactly what a hub download holds.
- Lotus-D: the layout of Lotus' published checkpoints (a Stable Diffusion 2 folder whose U-Net has
  ``class_embed_type="projection"`` with a 4-d input and 4 input channels), saved module by module
  with diffusers / transformers; ``model_index.json`` names ``LotusDPipeline`` when asked.
"""

from __future__ import annotations

import json
from pathlib import Path

from silica_core.model_factory import build_modules, build_tokenizer, tiny_configs

#: Marigold's real DDIM settings (v1-1: trailing spacing); tests vary prediction type and spacing.
MARIGOLD_SCHEDULER = dict(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012, clip_sample=False,
                          num_train_timesteps=1000, set_alpha_to_one=False, steps_offset=1)


def build_marigold(out: Path, *, prediction_type: str = "depth", scheduler_prediction: str = "v_prediction",
                   spacing: str = "trailing", processing_resolution: int = 64, steps: int = 1,
                   seed: int = 0) -> Path:
    from diffusers import DDIMScheduler, MarigoldDepthPipeline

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


def build_lotus_d(out: Path, *, model_index: bool = True, seed: int = 0, generative: bool = False) -> Path:
    from diffusers import DDIMScheduler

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
