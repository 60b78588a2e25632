"""The paper's joint training (eq. 4) and the small-VAE pre-stage.

Stage 1 (only for a checkpoint without a pretrained VAE, i.e. the tiny family): train the VAE to
reconstruct RGB images, glass masks (replicated to 3 channels in [-1, 1]) and normalised disparity
maps; then freeze it and set ``scaling_factor`` = 1 / std of the image latents.

Stage 2: one shared U-Net, run at the fixed timestep ``t = T`` with no noise, maps the image latent
to the target latent; the task is chosen by the CLIP text embedding of its prompt (or, for the
paper's ablation, by the positional switcher through ``class_labels``). Segmentation pairs and
depth pairs come from separate sample sets:

    L_T = || z^s - f(z^{x_s}, T, c_s) ||^2 + || z^d - f(z^{x_d}, T, c_d) ||^2

Targets are encoded by the frozen VAE (``latent_dist.mode() * scaling_factor``): the mask in
[-1, 1], and disparity ``1 / depth`` normalised to [-1, 1] between its 2 % and 98 % quantiles.
The conditioning tensors are the ones :class:`~silica_core.model.pipeline.SilicaPipeline` builds, and
validation runs a ``SilicaPipeline`` over the in-memory modules, so inference reproduces it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from silica_core.model.config import SilicaConfig
from silica_core.errors import InputError

log = logging.getLogger(__name__)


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


# ----------------------------------------------------------------------------------------------
# targets


def normalize_disparity(depth: np.ndarray) -> np.ndarray:
    """Depth ``[H, W]`` (m, NaN/<=0 invalid) -> disparity normalised to [-1, 1] between its 2 % and
    98 % quantiles (Lotus-D v2 / DESIGN.md); invalid pixels get -1 (far)."""
    d = np.asarray(depth, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    out = np.full(d.shape, -1.0, np.float32)
    if ok.sum() < 2:
        return out
    disp = 1.0 / d[ok]
    lo, hi = np.quantile(disp, [0.02, 0.98])
    span = max(hi - lo, 1e-8)
    out[ok] = np.clip((disp - lo) / span * 2.0 - 1.0, -1.0, 1.0)
    return out


def _resize(arr: np.ndarray, h: int, w: int, *, nearest: bool = False) -> np.ndarray:
    if arr.shape[:2] == (h, w):
        return arr
    if arr.dtype == np.uint8:
        return np.asarray(Image.fromarray(arr).resize((w, h), Image.BILINEAR))
    mode = Image.NEAREST if nearest else Image.BILINEAR
    return np.asarray(Image.fromarray(arr.astype(np.float32)).resize((w, h), mode))


def load_pairs(records, task: str, h: int, w: int, limit: int = 0):
    """Records -> ``(images [N, 3, h, w] uint8, targets [N, h, w] float16 in [-1, 1])``.

    ``task`` = "segmentation" (mask) or "depth" (normalised disparity of the depth label).
    """
    from silica_core.training.datasets import load_item

    recs = list(records)[: limit or None]
    imgs = np.empty((len(recs), 3, h, w), np.uint8)
    tgts = np.empty((len(recs), h, w), np.float16)
    for i, r in enumerate(recs):
        it = load_item(r)
        imgs[i] = _resize(it.rgb, h, w).transpose(2, 0, 1)
        if task == "segmentation":
            if it.mask is None:
                raise InputError(f"{r.name}: segmentation pair without a mask")
            m = _resize(it.mask.astype(np.float32), h, w, nearest=True) > 0.5
            tgts[i] = np.where(m, 1.0, -1.0)
        else:
            if it.depth is None:
                raise InputError(f"{r.name}: depth pair without a depth label")
            # normalise at native size, then resize (quantiles do not depend on the resize)
            tgts[i] = _resize(normalize_disparity(it.depth), h, w)
    return torch.from_numpy(imgs), torch.from_numpy(tgts)


def to_unit(images_u8: torch.Tensor) -> torch.Tensor:
    """uint8 ``[N, 3, H, W]`` -> float in [-1, 1]."""
    return images_u8.float().div(127.5).sub(1.0)


# ----------------------------------------------------------------------------------------------
# model setup


def _autocast(device: torch.device, mode: str):
    if mode == "auto":
        mode = "bf16" if device.type == "cuda" else "no"
    if mode == "no":
        return torch.autocast(device.type, enabled=False), None
    dt = {"bf16": torch.bfloat16, "fp16": torch.float16}[mode]
    scaler = torch.amp.GradScaler("cuda") if (mode == "fp16" and device.type == "cuda") else None
    return torch.autocast(device.type, dtype=dt), scaler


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


# ----------------------------------------------------------------------------------------------
# stage 1: the VAE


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
# stage 2: the U-Net


def _lr_factor(step: int, total: int, warmup: int) -> float:
    if step < warmup:
        return (step + 1) / warmup
    p = (step - warmup) / max(1, total - warmup)
    return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, p)))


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


def joint_step(unet, cond: Conditioning, seg: Optional[LatentSet], dep: Optional[LatentSet], gen, cfg,
               device, positional: bool, autocast) -> tuple[torch.Tensor, dict]:
    """Eq. 4 on one batch: sum of the two latent MSEs (a single-task run has one term)."""
    xs, ys, n_s, n_d = [], [], 0, 0

    def draw(ls: LatentSet):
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

    if seg is not None:
        x, y = draw(seg)
        xs.append(x); ys.append(y); n_s = cfg.batch_size
    if dep is not None:
        x, y = draw(dep)
        xs.append(x); ys.append(y); n_d = cfg.batch_size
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


def save_state(path: Path, unet, opt, sched, gen, step: int, history: list, scaler=None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({"unet": unet.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                "gen": gen.get_state(), "step": step, "history": history,
                "scaler": scaler.state_dict() if scaler else None}, tmp)
    tmp.replace(path)


def latest_state(out: Path) -> Optional[Path]:
    states = sorted((out / "checkpoints").glob("step_*.pt"))
    return states[-1] if states else None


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


def train(cfg: TrainConfig, *, resume: bool = True, progress: bool = True, stop_after: Optional[int] = None) -> dict:
    """Run both stages; returns a summary (losses, validation scores, paths).

    ``stop_after``: stop (after saving a state) once this many U-Net steps are done - used to test
    that a resumed run matches an uninterrupted one.
    """
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from tqdm import tqdm

    from silica_core.training.datasets import open_records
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
    positional = cfg.task_switcher == "positional"

    # ---- data
    want_seg = cfg.tasks in ("joint", "segmentation")
    want_depth = cfg.tasks in ("joint", "depth")
    seg_recs = [r for d in cfg.seg_data for r in open_records(d)]
    depth_recs = [r for d in cfg.depth_data for r in open_records(d)]
    if cfg.depth_with_glass:
        depth_recs = depth_recs + [r for r in seg_recs if r.depth is not None]
    if want_seg and not seg_recs:
        raise InputError("no segmentation pairs: give seg_data")
    if want_depth and not depth_recs:
        raise InputError("no depth pairs: give depth_data")
    H, W = cfg.height, cfg.width
    seg_img = seg_tgt = dep_img = dep_tgt = None
    if seg_recs:
        seg_img, seg_tgt = load_pairs(seg_recs, "segmentation", H, W, cfg.max_seg_samples)
    if depth_recs:
        lim = cfg.max_depth_samples
        if cfg.depth_with_glass and lim:
            # same size as the glass-free set, half of it glass scenes
            base = [r for d in cfg.depth_data for r in open_records(d)][: lim // 2]
            glassy = [r for r in seg_recs if r.depth is not None][: lim - len(base)]
            depth_recs, lim = base + glassy, 0
        dep_img, dep_tgt = load_pairs(depth_recs, "depth", H, W, lim)
    log.info("data: %s seg pairs, %s depth pairs at %dx%d", None if seg_img is None else len(seg_img),
             None if dep_img is None else len(dep_img), W, H)

    # ---- stage 1: VAE
    vae_dir = out / "vae"
    do_vae = cfg.train_vae if cfg.train_vae is not None else (cfg.init == "tiny")
    summary: dict = {"config": asdict(cfg)}
    if (vae_dir / "config.json").exists():
        vae = AutoencoderKL.from_pretrained(vae_dir).to(device).eval().requires_grad_(False)
        summary["vae"] = json.loads((out / "vae_summary.json").read_text()) if (out / "vae_summary.json").exists() else {}
    else:
        vae = AutoencoderKL.from_pretrained(init_dir / "vae").to(device)
        vsum = {}
        if do_vae:
            imgs = torch.cat([t for t in (seg_img, dep_img) if t is not None])[: cfg.vae_samples * 2]
            tg = [t[: cfg.vae_samples] for t in (seg_tgt, dep_tgt) if t is not None]
            t0 = time.perf_counter()
            hist = train_vae(vae, imgs, tg, cfg, device, progress)
            sf = latent_scaling(vae, imgs, device)
            vae.register_to_config(scaling_factor=sf)
            vsum = {"steps": cfg.vae_steps, "loss_first": float(np.mean(hist[:20])),
                    "loss_last": float(np.mean(hist[-20:])), "scaling_factor": sf, "seconds": time.perf_counter() - t0}
        vae.eval().requires_grad_(False)
        vae.save_pretrained(vae_dir, safe_serialization=True)
        (out / "vae_summary.json").write_text(json.dumps(vsum, indent=2) + "\n")
        summary["vae"] = vsum
    sf = float(vae.config.scaling_factor or 1.0)

    # ---- latents (cached once; the VAE is frozen)
    t0 = time.perf_counter()

    summary["latents_from_cache"] = []

    def latents(task, img, tgt):
        if img is None:
            return None
        # cached in the run dir, keyed by everything that went in: a resume does not re-encode
        path, key = out / "latents" / f"{task}.pt", _latent_key(vae, sf, img, tgt, cfg.hflip)
        if path.exists():
            c = torch.load(path, map_location="cpu", weights_only=True)
            if c.get("key") == key:
                summary["latents_from_cache"].append(task)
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

    seg_lat = latents("segmentation", seg_img, seg_tgt) if want_seg else None
    dep_lat = latents("depth", dep_img, dep_tgt) if want_depth else None
    summary["encode_seconds"] = time.perf_counter() - t0

    # ---- stage 2: U-Net
    unet = UNet2DConditionModel.from_pretrained(init_dir / "unet").to(device).train()
    cond = Conditioning(init_dir, scfg, device)
    opt = torch.optim.AdamW(unet.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: _lr_factor(s, cfg.steps, cfg.warmup))
    gen = torch.Generator().manual_seed(cfg.seed + 2)
    autocast, scaler = _autocast(device, cfg.mixed_precision)
    step, history = 0, []
    st = latest_state(out) if resume else None
    if st is not None:
        s = torch.load(st, map_location=device, weights_only=False)
        unet.load_state_dict(s["unet"])
        opt.load_state_dict(s["opt"])
        sched.load_state_dict(s["sched"])
        gen.set_state(s["gen"])
        step, history = int(s["step"]), list(s["history"])
        if scaler is not None and s.get("scaler"):
            scaler.load_state_dict(s["scaler"])
        summary["resumed"] = {"step": step}
        saved_lr = float(sched.base_lrs[0])
        if saved_lr != cfg.lr:
            # the scheduler's state would silently keep the saved peak lr: a new one is applied, and said
            log.warning("resume: lr changed from %g to %g (the cosine over %d steps continues at step %d)",
                        saved_lr, cfg.lr, cfg.steps, step)
            sched.base_lrs = [cfg.lr for _ in opt.param_groups]
            for g, lam in zip(opt.param_groups, sched.lr_lambdas):
                g["initial_lr"], g["lr"] = cfg.lr, cfg.lr * lam(sched.last_epoch)
            summary["resumed"]["lr"] = {"from": saved_lr, "to": cfg.lr}
        log.info("resumed from %s at step %d", st, step)
    val_records = open_records(cfg.val_data)[: cfg.val_samples] if cfg.val_data else []
    val_log = []
    end = cfg.steps if stop_after is None else min(cfg.steps, stop_after)
    bar = tqdm(range(step, end), desc="unet", disable=not progress, initial=step, total=cfg.steps)
    t_unet = time.perf_counter()
    done = step
    for step in bar:
        loss, parts = joint_step(unet, cond, seg_lat, dep_lat, gen, cfg, device, positional, autocast)
        opt.zero_grad(set_to_none=True)
        if scaler is not None:
            scaler.scale(loss).backward()
            scaler.unscale_(opt)
            torch.nn.utils.clip_grad_norm_(unet.parameters(), cfg.grad_clip)
            scaler.step(opt)
            scaler.update()
        else:
            loss.backward()
            torch.nn.utils.clip_grad_norm_(unet.parameters(), cfg.grad_clip)
            opt.step()
        sched.step()
        history.append({"step": step + 1, "loss": loss.item(), **parts})
        done = step + 1
        if done % cfg.log_every == 0:
            bar.set_postfix(loss=f"{np.mean([h['loss'] for h in history[-cfg.log_every:]]):.4f}")
        if cfg.ckpt_every and (done % cfg.ckpt_every == 0 or done == end):
            save_state(out / "checkpoints" / f"step_{done:07d}.pt", unet, opt, sched, gen, done, history, scaler)
        if val_records and cfg.val_every and done % cfg.val_every == 0 and done != cfg.steps:
            val_log.append({"step": done, **validate(unet, vae, cond, scfg, device, val_records)})
            log.info("val @%d: %s", done, val_log[-1])
    summary["unet_seconds"] = time.perf_counter() - t_unet
    summary["history_tail"] = history[-5:]
    summary["loss_first"] = float(np.mean([h["loss"] for h in history[:20]])) if history else None
    summary["loss_last"] = float(np.mean([h["loss"] for h in history[-20:]])) if history else None
    if stop_after is not None and done < cfg.steps:
        summary["stopped_at"] = done
        return summary
    unet.eval()
    if val_records:
        val_log.append({"step": cfg.steps, **validate(unet, vae, cond, scfg, device, val_records)})
    summary["val"] = val_log
    model_dir = export(out / "model", init_dir, unet, vae, scfg)
    summary["model_dir"] = str(model_dir)
    summary["total_seconds"] = time.perf_counter() - t_start
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    return summary


def validate(unet, vae, cond: Conditioning, scfg: SilicaConfig, device, records) -> dict:
    """Run the inference pipeline over the in-memory modules on validation records."""
    from silica_core.evaluation.evaluate import evaluate_records

    was = unet.training
    unet.eval()
    pipe = build_pipeline(unet, vae, cond, scfg, device)
    res = evaluate_records(pipe, records, progress=False)
    unet.train(was)
    return res.headline()
