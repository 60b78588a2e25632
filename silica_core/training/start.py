"""The start of a run: torch threads and seed, the device, ``OUT/train_config.json`` and the starting
checkpoint in ``OUT/init`` (a random tiny model, or a copy of ``cfg.init``)."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from silica_core.model.config import SilicaConfig
from silica_core.training.config import TrainConfig


def init_checkpoint(cfg: TrainConfig, out: Path) -> Path:
    """Write the starting checkpoint to ``out/init`` (tiny random, or a copy of ``cfg.init``)."""
    from silica_core.model.factory import build_checkpoint

    dst = out / "init"
    if (dst / "unet").is_dir():
        return dst
    positional = cfg.task_switcher == "positional"
    scfg = SilicaConfig(name=cfg.name, task_switcher=cfg.task_switcher, processing_resolution=cfg.processing_resolution)
    if cfg.init == "tiny":
        build_checkpoint(dst, family="tiny", positional_switcher=positional, seed=cfg.seed, config=scfg)
        return dst
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextModel, CLIPTokenizer

    from silica_core.model.factory import save_checkpoint
    from silica_core.model.pipeline import resolve_source

    src = resolve_source(cfg.init)
    extra = dict(class_embed_type="projection", projection_class_embeddings_input_dim=4) if positional else {}
    unet = UNet2DConditionModel.from_pretrained(src / "unet", low_cpu_mem_usage=False, **extra)
    vae = AutoencoderKL.from_pretrained(src / "vae")
    text = CLIPTextModel.from_pretrained(src / "text_encoder")
    tok = CLIPTokenizer.from_pretrained(src / "tokenizer")
    save_checkpoint(dst, unet, vae, text, tok, scfg)
    return dst


@dataclass
class Run:
    """A started run: its directory, starting checkpoint, the :class:`SilicaConfig` the exported model
    gets, the device, and when it started."""

    cfg: TrainConfig
    out: Path
    init_dir: Path
    scfg: SilicaConfig
    device: torch.device
    t_start: float

    @property
    def positional(self) -> bool:
        return self.cfg.task_switcher == "positional"


def start_run(cfg: TrainConfig) -> Run:
    """Set threads and the seed, write ``OUT/train_config.json`` and the starting checkpoint."""
    from silica_core.model.pipeline import _resolve_device

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    device = _resolve_device(cfg.device)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "train_config.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")
    t_start = time.perf_counter()
    init_dir = init_checkpoint(cfg, out)
    scfg = SilicaConfig.load(init_dir / "silica.json")
    scfg.name, scfg.task_switcher = cfg.name, cfg.task_switcher
    scfg.processing_resolution = cfg.processing_resolution
    return Run(cfg, out, init_dir, scfg, device, t_start)
