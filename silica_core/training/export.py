"""Out of training: a :class:`SilicaPipeline` over the in-memory modules, the exported checkpoint
(``OUT/model``, or any saved state's U-Net with :func:`export_state`), and :func:`ship`, which copies a
checkpoint to where the service loads it."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from silica_core.model.config import SilicaConfig
from silica_core.training.config import TrainConfig
from silica_core.training.state import latest_state
from silica_core.training.step import Conditioning
from silica_protocol.errors import InputError


def build_pipeline(unet, vae, cond: Conditioning, config: SilicaConfig, device):
    """A :class:`SilicaPipeline` over the in-memory modules (validation = inference)."""
    from silica_core.model.pipeline import SilicaPipeline

    conditions = {"segmentation": cond.seg, "depth": cond.depth}
    return SilicaPipeline(unet, vae, conditions, config, device=device, dtype=torch.float32, source="training")


def export(out_dir: Path, init_dir: Path, unet, vae, config: SilicaConfig, *, half: bool = False) -> Path:
    """Write a diffusers-layout checkpoint (the text encoder and tokenizer of the init)."""
    from transformers import CLIPTextModel, CLIPTokenizer

    from silica_core.model.factory import save_checkpoint

    text = CLIPTextModel.from_pretrained(init_dir / "text_encoder")
    tok = CLIPTokenizer.from_pretrained(init_dir / "tokenizer")
    u, v = unet, vae
    if half:
        import copy

        u, v, text = copy.deepcopy(unet).half(), copy.deepcopy(vae).half(), text.half()
    return save_checkpoint(out_dir, u, v, text, tok, config)


def export_state(run_dir: str | Path, state: str | Path | None = None, out: str | Path | None = None) -> Path:
    """Export the U-Net of a saved training state (default: the latest) of ``run_dir`` as a
    checkpoint (``run_dir/model_step_N`` unless ``out``), with the run's frozen VAE; for a run
    stopped before its last step."""
    from diffusers import AutoencoderKL, UNet2DConditionModel

    run = Path(run_dir)
    st = Path(state) if state else latest_state(run)
    if st is None or not st.exists():
        raise InputError(f"no training state in {run / 'checkpoints'}")
    s = torch.load(st, map_location="cpu", weights_only=False)
    unet = UNet2DConditionModel.from_pretrained(run / "init" / "unet")
    unet.load_state_dict(s["unet"])
    vae_dir = run / "vae" if (run / "vae" / "config.json").exists() else run / "init" / "vae"
    vae = AutoencoderKL.from_pretrained(vae_dir)
    cfg = TrainConfig(**{k: v for k, v in json.loads((run / "train_config.json").read_text()).items()})
    scfg = SilicaConfig.load(run / "init" / "silica.json")
    scfg.name, scfg.task_switcher, scfg.processing_resolution = cfg.name, cfg.task_switcher, cfg.processing_resolution
    dst = Path(out) if out else run / f"model_step_{int(s['step'])}"
    return export(dst, run / "init", unet.eval(), vae.eval(), scfg)


def ship(model_dir: str | Path, dest: str | Path, *, card: str | None = None, half: bool = False) -> Path:
    """Copy a trained checkpoint to ``dest`` (atomically replacing it), optionally with the U-Net and
    VAE in float16 (the pipeline casts to the dtype it is asked for; outputs move by ~1e-3); the text
    encoder stays float32 so the task embeddings match."""
    import shutil

    from diffusers import AutoencoderKL, UNet2DConditionModel

    src, dst = Path(model_dir), Path(dest)
    tmp = dst.with_name(dst.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    unet = UNet2DConditionModel.from_pretrained(src / "unet")
    vae = AutoencoderKL.from_pretrained(src / "vae")
    if half:
        unet, vae = unet.half(), vae.half()
    unet.save_pretrained(tmp / "unet", safe_serialization=True)
    vae.save_pretrained(tmp / "vae", safe_serialization=True)
    for sub in ("text_encoder", "tokenizer"):
        shutil.copytree(src / sub, tmp / sub)
    shutil.copy(src / "silica.json", tmp / "silica.json")
    if card:
        (tmp / "MODEL_CARD.md").write_text(card)
    if dst.exists():
        shutil.rmtree(dst)
    tmp.rename(dst)
    return dst
