"""Stage 1, the VAE, and the latents it encodes.

Only for a checkpoint without a pretrained VAE (the tiny family): train the VAE to reconstruct RGB
images, glass masks (replicated to 3 channels in [-1, 1]) and normalised disparity maps; then freeze it
and set ``scaling_factor`` = 1 / std of the image latents. Every pair is then encoded once by the
frozen VAE (``latent_dist.mode() * scaling_factor``) and the latents are cached in the run directory,
keyed by a digest of what went in (:func:`_latent_key`), so a resume does not re-encode.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F

from silica_core.training.config import TrainConfig
from silica_core.training.data import TrainData, to_unit, wants
from silica_core.training.step import LatentSet, _lr_factor


def vae_batch_from(images: torch.Tensor, targets: list[torch.Tensor], gen: torch.Generator, n: int,
                   crop: int) -> torch.Tensor:
    """A mixed batch ``[n, 3, crop, crop]`` in [-1, 1]: RGB images, and masks / disparities replicated
    to 3 channels (the same kinds of inputs the frozen VAE will see)."""
    N, _, H, W = images.shape
    out = []
    for _ in range(n):
        kind = int(torch.randint(0, 1 + len(targets), (1,), generator=gen))
        i = int(torch.randint(0, N if kind == 0 else len(targets[kind - 1]), (1,), generator=gen))
        y = int(torch.randint(0, H - crop + 1, (1,), generator=gen))
        x = int(torch.randint(0, W - crop + 1, (1,), generator=gen))
        if kind == 0:
            a = to_unit(images[i:i + 1, :, y:y + crop, x:x + crop])
        else:
            a = targets[kind - 1][i:i + 1, None, y:y + crop, x:x + crop].float().expand(1, 3, crop, crop)
        out.append(a)
    return torch.cat(out)


def train_vae(vae, images, targets, cfg: TrainConfig, device, progress=True) -> list[float]:
    """Reconstruction (L1 + MSE) + small KL on mixed batches; returns the loss history."""
    from tqdm import tqdm

    gen = torch.Generator().manual_seed(cfg.seed + 1)
    vae.train().requires_grad_(True).to(device)
    opt = torch.optim.AdamW(vae.parameters(), lr=cfg.vae_lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: _lr_factor(s, cfg.vae_steps, 50))
    crop = min(cfg.vae_crop, images.shape[2], images.shape[3])
    hist = []
    bar = tqdm(range(cfg.vae_steps), desc="vae", disable=not progress)
    for step in bar:
        x = vae_batch_from(images, targets, gen, cfg.vae_batch, crop).to(device)
        post = vae.encode(x).latent_dist
        rec = vae.decode(post.mode() if step % 2 else post.sample(), return_dict=False)[0]
        loss = F.l1_loss(rec, x) + F.mse_loss(rec, x) + cfg.vae_kl * post.kl().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(vae.parameters(), 1.0)
        opt.step()
        sched.step()
        hist.append(loss.item())
        if step % 20 == 0:
            bar.set_postfix(loss=f"{np.mean(hist[-20:]):.4f}")
    vae.eval().requires_grad_(False)
    return hist


@torch.no_grad()
def encode(vae, x: torch.Tensor, scaling: float, device, batch: int = 32) -> torch.Tensor:
    """``[N, 3, H, W]`` in [-1, 1] (or uint8) -> latents ``[N, C, H/8, W/8]`` (mode x scaling), on CPU."""
    outs = []
    for s in range(0, len(x), batch):
        b = x[s:s + batch]
        b = to_unit(b) if b.dtype == torch.uint8 else b.float()
        outs.append(vae.encode(b.to(device)).latent_dist.mode().mul(scaling).float().cpu())
    return torch.cat(outs)


def encode_targets(vae, t: torch.Tensor, scaling: float, device, batch: int = 32) -> torch.Tensor:
    """``[N, H, W]`` in [-1, 1] -> latents of the 3-channel replicated map."""
    outs = []
    for s in range(0, len(t), batch):
        b = t[s:s + batch].float()[:, None].expand(-1, 3, -1, -1)
        outs.append(encode(vae, b, scaling, device, batch))
    return torch.cat(outs)


def _latent_key(vae, scaling: float, images: torch.Tensor, targets: torch.Tensor, hflip: bool) -> str:
    """Digest of what a latent set is computed from: the VAE weights, scaling, the pixels, the flip."""
    h = hashlib.blake2b(digest_size=16)
    for t in vae.state_dict().values():
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    h.update(f"{scaling!r}|{hflip}|{tuple(images.shape)}|{tuple(targets.shape)}".encode())
    h.update(images.contiguous().numpy().tobytes())
    h.update(targets.contiguous().numpy().tobytes())
    return h.hexdigest()


def latent_scaling(vae, images: torch.Tensor, device, n: int = 64) -> float:
    """``1 / std`` of the image latents (SD's convention for ``scaling_factor``)."""
    z = encode(vae, images[:n], 1.0, device)
    return float(1.0 / z.std().clamp_min(1e-6))


# ----------------------------------------------------------------------------------------------
# the run's VAE


def fit_vae(vae, data: TrainData, cfg: TrainConfig, device, progress: bool) -> dict:
    """Train ``vae`` on the run's images and targets and set its ``scaling_factor``; returns the stage's
    summary."""
    imgs = torch.cat([t for t in (data.seg_img, data.dep_img) if t is not None])[: cfg.vae_samples * 2]
    tg = [t[: cfg.vae_samples] for t in (data.seg_tgt, data.dep_tgt) if t is not None]
    t0 = time.perf_counter()
    hist = train_vae(vae, imgs, tg, cfg, device, progress)
    sf = latent_scaling(vae, imgs, device)
    vae.register_to_config(scaling_factor=sf)
    return {"steps": cfg.vae_steps, "loss_first": float(np.mean(hist[:20])),
            "loss_last": float(np.mean(hist[-20:])), "scaling_factor": sf, "seconds": time.perf_counter() - t0}


def prepare_vae(cfg: TrainConfig, out: Path, init_dir: Path, data: TrainData, device, progress: bool):
    """The run's frozen VAE and the summary of stage 1, as ``(vae, summary)``.

    A VAE an earlier launch saved in ``out/vae`` is reused as it is. Otherwise the init's VAE is trained
    first when ``cfg.train_vae`` says so (default: for ``init="tiny"`` only), then frozen and saved.
    """
    from diffusers import AutoencoderKL

    vae_dir = out / "vae"
    do_vae = cfg.train_vae if cfg.train_vae is not None else (cfg.init == "tiny")
    if (vae_dir / "config.json").exists():
        vae = AutoencoderKL.from_pretrained(vae_dir).to(device).eval().requires_grad_(False)
        saved = out / "vae_summary.json"
        return vae, json.loads(saved.read_text()) if saved.exists() else {}
    vae = AutoencoderKL.from_pretrained(init_dir / "vae").to(device)
    vsum = fit_vae(vae, data, cfg, device, progress) if do_vae else {}
    vae.eval().requires_grad_(False)
    vae.save_pretrained(vae_dir, safe_serialization=True)
    (out / "vae_summary.json").write_text(json.dumps(vsum, indent=2) + "\n")
    return vae, vsum


# ----------------------------------------------------------------------------------------------
# the latent cache


def task_latents(task: str, img: Optional[torch.Tensor], tgt: Optional[torch.Tensor], vae, cfg: TrainConfig,
                 out: Path, device, from_cache: list) -> Optional[LatentSet]:
    """One task's latents (flipped copies appended with ``cfg.hflip``), from ``out/latents/<task>.pt``
    when it was computed from the same inputs (``task`` is then appended to ``from_cache``), else
    encoded and saved there."""
    if img is None:
        return None
    sf = float(vae.config.scaling_factor or 1.0)
    # cached in the run dir, keyed by everything that went in: a resume does not re-encode
    path, key = out / "latents" / f"{task}.pt", _latent_key(vae, sf, img, tgt, cfg.hflip)
    if path.exists():
        c = torch.load(path, map_location="cpu", weights_only=True)
        if c.get("key") == key:
            from_cache.append(task)
            return LatentSet(c["x"], c["y"])
    x, y = encode(vae, img, sf, device), encode_targets(vae, tgt, sf, device)
    if cfg.hflip:
        x = torch.cat([x, encode(vae, img.flip(-1), sf, device)])
        y = torch.cat([y, encode_targets(vae, tgt.flip(-1), sf, device)])
    path.parent.mkdir(exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({"key": key, "x": x, "y": y}, tmp)
    os.replace(tmp, path)
    return LatentSet(x, y)


def encode_latents(cfg: TrainConfig, data: TrainData, vae, out: Path, device,
                   from_cache: list) -> tuple[Optional[LatentSet], Optional[LatentSet]]:
    """The segmentation and depth latent sets of the tasks the run trains (``None`` for the others)."""
    want_seg, want_depth = wants(cfg)
    seg = dep = None
    if want_seg:
        seg = task_latents("segmentation", data.seg_img, data.seg_tgt, vae, cfg, out, device, from_cache)
    if want_depth:
        dep = task_latents("depth", data.dep_img, data.dep_tgt, vae, cfg, out, device, from_cache)
    return seg, dep
