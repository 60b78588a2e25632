"""Stage 2's training step (eq. 4): the task conditioning, the cached latents, one joint batch and its
loss, the optimiser step and the warmup + cosine learning-rate schedule.

One shared U-Net, run at the fixed timestep ``t = T`` with no noise, maps the image latent to the
target latent; the task is chosen by the CLIP text embedding of its prompt (or, for the paper's
ablation, by the positional switcher through ``class_labels``):

    L_T = || z^s - f(z^{x_s}, T, c_s) ||^2 + || z^d - f(z^{x_d}, T, c_d) ||^2
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import torch
import torch.nn.functional as F

from silica_core.model.config import SilicaConfig
from silica_core.training.config import TrainConfig


def _lr_factor(step: int, total: int, warmup: int) -> float:
    if step < warmup:
        return (step + 1) / warmup
    p = (step - warmup) / max(1, total - warmup)
    return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, p)))


def _autocast(device: torch.device, mode: str):
    if mode == "auto":
        mode = "bf16" if device.type == "cuda" else "no"
    if mode == "no":
        return torch.autocast(device.type, enabled=False), None
    dt = {"bf16": torch.bfloat16, "fp16": torch.float16}[mode]
    scaler = torch.amp.GradScaler("cuda") if (mode == "fp16" and device.type == "cuda") else None
    return torch.autocast(device.type, dtype=dt), scaler


@dataclass
class LatentSet:
    """Cached latents of one task's pairs: inputs and targets ``[N, C, h, w]``."""

    x: torch.Tensor
    y: torch.Tensor


class Conditioning:
    """The exact task conditioning :class:`SilicaPipeline` uses (text embeddings, switcher labels)."""

    def __init__(self, ckpt: Path, config: SilicaConfig, device):
        from silica_core.model.pipeline import encode_prompts, profile_from_config
        from silica_core.model.profile import SWITCHERS

        emb = encode_prompts(ckpt, profile_from_config(config))  # [1, L, C] each
        self.seg, self.depth = emb["segmentation"].float().to(device), emb["depth"].float().to(device)
        sw = torch.tensor([SWITCHERS["silica"]["segmentation"], SWITCHERS["silica"]["depth"]], dtype=torch.float32)
        self.labels = torch.cat([torch.sin(sw), torch.cos(sw)], dim=-1).to(device)  # [2, 4]

    def batch(self, n_seg: int, n_depth: int, positional: bool):
        cond = torch.cat([self.seg.expand(n_seg, -1, -1), self.depth.expand(n_depth, -1, -1)])
        labels = None
        if positional:
            labels = torch.cat([self.labels[0:1].expand(n_seg, -1), self.labels[1:2].expand(n_depth, -1)])
        return cond, labels


def _draw(ls: LatentSet, gen: torch.Generator, cfg: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """``cfg.batch_size`` random pairs of one task (random ``cfg.latent_crop`` square crops if set)."""
    i = torch.randint(0, len(ls.x), (cfg.batch_size,), generator=gen)
    x, y = ls.x[i], ls.y[i]
    c = cfg.latent_crop
    if c and (c < x.shape[2] or c < x.shape[3]):
        c0, c1 = min(c, x.shape[2]), min(c, x.shape[3])
        oy = torch.randint(0, x.shape[2] - c0 + 1, (len(i),), generator=gen).tolist()
        ox = torch.randint(0, x.shape[3] - c1 + 1, (len(i),), generator=gen).tolist()
        x = torch.stack([x[k, :, a:a + c0, b:b + c1] for k, (a, b) in enumerate(zip(oy, ox))])
        y = torch.stack([y[k, :, a:a + c0, b:b + c1] for k, (a, b) in enumerate(zip(oy, ox))])
    return x, y


def joint_step(unet, cond: Conditioning, seg: Optional[LatentSet], dep: Optional[LatentSet], gen, cfg,
               device, positional: bool, autocast) -> tuple[torch.Tensor, dict]:
    """Eq. 4 on one batch: sum of the two latent MSEs (a single-task run has one term)."""
    xs, ys, n_s, n_d = [], [], 0, 0
    if seg is not None:
        x, y = _draw(seg, gen, cfg)
        xs.append(x)
        ys.append(y)
        n_s = cfg.batch_size
    if dep is not None:
        x, y = _draw(dep, gen, cfg)
        xs.append(x)
        ys.append(y)
        n_d = cfg.batch_size
    x = torch.cat(xs).to(device)
    y = torch.cat(ys).to(device)
    c, labels = cond.batch(n_s, n_d, positional)
    t = torch.full((len(x),), 999, device=device, dtype=torch.long)
    with autocast:
        pred = unet(x, t, encoder_hidden_states=c, class_labels=labels, return_dict=False)[0]
    pred = pred.float()
    parts = {}
    loss = torch.zeros((), device=device)
    if n_s:
        parts["seg"] = F.mse_loss(pred[:n_s], y[:n_s])
        loss = loss + parts["seg"]
    if n_d:
        parts["depth"] = F.mse_loss(pred[n_s:], y[n_s:])
        loss = loss + parts["depth"]
    return loss, {k: v.item() for k, v in parts.items()}


# ----------------------------------------------------------------------------------------------
# the U-Net and its optimisation


@dataclass
class UNetStage:
    """What stage 2 trains with: the U-Net, its conditioning, optimiser, schedule, batch generator and
    mixed precision (``scaler`` only for fp16 on CUDA)."""

    unet: Any
    cond: Conditioning
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LambdaLR
    gen: torch.Generator
    autocast: Any
    scaler: Any = None


def setup_unet(cfg: TrainConfig, init_dir: Path, scfg: SilicaConfig, device) -> UNetStage:
    """The init's U-Net in train mode, AdamW, warmup + cosine over ``cfg.steps``, a generator seeded
    ``cfg.seed + 2`` (it draws every batch)."""
    from diffusers import UNet2DConditionModel

    unet = UNet2DConditionModel.from_pretrained(init_dir / "unet").to(device).train()
    cond = Conditioning(init_dir, scfg, device)
    opt = torch.optim.AdamW(unet.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: _lr_factor(s, cfg.steps, cfg.warmup))
    gen = torch.Generator().manual_seed(cfg.seed + 2)
    autocast, scaler = _autocast(device, cfg.mixed_precision)
    return UNetStage(unet, cond, opt, sched, gen, autocast, scaler)


def optimizer_step(u: UNetStage, loss: torch.Tensor, grad_clip: float) -> None:
    """Backward (scaled for fp16), gradient clipping, the AdamW step and the schedule's step."""
    u.opt.zero_grad(set_to_none=True)
    if u.scaler is not None:
        u.scaler.scale(loss).backward()
        u.scaler.unscale_(u.opt)
        torch.nn.utils.clip_grad_norm_(u.unet.parameters(), grad_clip)
        u.scaler.step(u.opt)
        u.scaler.update()
    else:
        loss.backward()
        torch.nn.utils.clip_grad_norm_(u.unet.parameters(), grad_clip)
        u.opt.step()
    u.sched.step()


def set_peak_lr(opt: torch.optim.Optimizer, sched: torch.optim.lr_scheduler.LambdaLR, lr: float) -> None:
    """Make ``lr`` the schedule's peak, the cosine continuing where it is (a restored scheduler would
    otherwise silently keep the saved peak)."""
    sched.base_lrs = [lr for _ in opt.param_groups]
    for g, lam in zip(opt.param_groups, sched.lr_lambdas):
        g["initial_lr"], g["lr"] = lr, lr * lam(sched.last_epoch)
