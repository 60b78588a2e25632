"""The training run's settings (:class:`TrainConfig`): what ``silica train --config`` reads."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Optional

from silica_protocol.errors import InputError


@dataclass
class TrainConfig:
    """Everything a run needs; a JSON file with these keys is what ``silica train --config`` reads."""

    out_dir: str = "runs/train"
    seg_data: list = field(default_factory=list)  # folder datasets of segmentation pairs (image, mask)
    depth_data: list = field(default_factory=list)  # folder datasets of depth pairs (image, depth)
    val_data: Optional[str] = None
    init: str = "tiny"  # "tiny" (random tiny SD2-shaped model) or a diffusers-layout checkpoint dir
    task_switcher: str = "clip"  # "clip" (the paper) or "positional" (ablation, eq. 3)
    tasks: str = "joint"  # "joint" | "segmentation" | "depth" (single-task ablations)
    depth_with_glass: bool = False  # ablation: also draw depth pairs from the segmentation (glass) set
    height: int = 192  # training resolution (images are resized to it)
    width: int = 256
    max_seg_samples: int = 0  # 0 = all
    max_depth_samples: int = 0
    hflip: bool = False  # cache horizontally flipped copies too
    latent_crop: int = 0  # train the U-Net on random square latent crops of this size (0 = whole latents)
    # stage 1: VAE
    train_vae: Optional[bool] = None  # None = only for init="tiny"
    vae_steps: int = 1500
    vae_batch: int = 8
    vae_lr: float = 1e-3
    vae_crop: int = 128
    vae_kl: float = 1e-6
    vae_samples: int = 1500
    # stage 2: U-Net
    steps: int = 3000
    batch_size: int = 8  # per task
    lr: float = 3e-4
    weight_decay: float = 1e-2
    warmup: int = 100
    grad_clip: float = 1.0
    mixed_precision: str = "auto"  # auto (bf16 on CUDA, none on CPU) | no | bf16 | fp16
    device: str = "auto"
    threads: int = 0  # torch.set_num_threads; 0 = leave
    seed: int = 0
    log_every: int = 50
    val_every: int = 500
    ckpt_every: int = 500
    val_samples: int = 32
    name: str = "silica-tiny-synthetic"
    processing_resolution: int = 256

    def __post_init__(self):
        if self.task_switcher not in ("clip", "positional"):
            raise InputError("task_switcher must be 'clip' or 'positional'")
        if self.tasks not in ("joint", "segmentation", "depth"):
            raise InputError("tasks must be 'joint', 'segmentation' or 'depth'")
        if self.height % 64 or self.width % 64:
            raise InputError("training height and width must be multiples of 64 (U-Net levels x VAE factor)")

    @classmethod
    def from_file(cls, path: str | Path, **overrides) -> "TrainConfig":
        raw = json.loads(Path(path).read_text())
        known = {f.name for f in fields(cls)}
        unknown = set(raw) - known - {"_comment"}
        if unknown:
            raise InputError(f"{path}: unknown keys {sorted(unknown)}")
        raw = {k: v for k, v in raw.items() if k in known}
        raw.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**raw)
