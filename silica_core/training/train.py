"""The paper's joint training (eq. 4) and the small-VAE pre-stage: the loop.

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

:func:`train` runs the stages in order; each lives in its own module of ``silica_core.training``:
``config`` (:class:`TrainConfig`), ``start`` (the run directory and starting checkpoint), ``data``
(the pairs and their targets), ``vae`` (stage 1 and the latent cache), ``step`` (conditioning, the
joint step, the optimiser and LR schedule), ``state`` (saved training states), ``validate`` and
``export`` (the exported checkpoint, :func:`export_state`, :func:`ship`). The names they define are
importable from here too.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict
from typing import Optional

import numpy as np

from silica_core.datasets import open_records
from silica_core.training.config import TrainConfig
from silica_core.training.data import TrainData, _resize, load_data, load_pairs, normalize_disparity, to_unit
from silica_core.training.export import build_pipeline, export, export_state, ship
from silica_core.training.start import Run, init_checkpoint, start_run
from silica_core.training.state import latest_state, load_state, save_state
from silica_core.training.step import (
    Conditioning,
    LatentSet,
    UNetStage,
    _autocast,
    _lr_factor,
    joint_step,
    optimizer_step,
    set_peak_lr,
    setup_unet,
)
from silica_core.training.vae import (
    _latent_key,
    encode,
    encode_latents,
    encode_targets,
    latent_scaling,
    prepare_vae,
    train_vae,
    vae_batch_from,
)
from silica_core.training.validate import validate

__all__ = [
    # the loop
    "train",
    # re-exported from the stage modules (the names this module defined before it was split)
    "TrainConfig", "normalize_disparity", "_resize", "load_pairs", "to_unit", "_autocast", "init_checkpoint",
    "vae_batch_from", "train_vae", "encode", "encode_targets", "_latent_key", "latent_scaling", "_lr_factor",
    "LatentSet", "Conditioning", "joint_step", "save_state", "latest_state", "build_pipeline", "export",
    "export_state", "ship", "validate",
]

log = logging.getLogger(__name__)


def train(cfg: TrainConfig, *, resume: bool = True, progress: bool = True, stop_after: Optional[int] = None) -> dict:
    """Run both stages; returns a summary (losses, validation scores, paths).

    ``stop_after``: stop (after saving a state) once this many U-Net steps are done - used to test
    that a resumed run matches an uninterrupted one.
    """
    # 1. the run: threads, seed, device, OUT/train_config.json, the starting checkpoint in OUT/init
    run = start_run(cfg)
    # 2. the data: segmentation and depth pairs at the training size
    data = load_data(cfg)
    _log_data(cfg, data)
    # 3. stage 1: the frozen VAE (trained first for the tiny family; reused from OUT/vae on a relaunch)
    summary: dict = {"config": asdict(cfg)}
    vae, summary["vae"] = prepare_vae(cfg, run.out, run.init_dir, data, run.device, progress)
    # 4. the latents of every pair, encoded once (cached in OUT/latents, keyed by what went in)
    t0 = time.perf_counter()
    summary["latents_from_cache"] = []
    latents = encode_latents(cfg, data, vae, run.out, run.device, summary["latents_from_cache"])
    summary["encode_seconds"] = time.perf_counter() - t0
    # 5. stage 2: the U-Net, its optimiser, LR schedule and batch generator; the latest state restored
    u = setup_unet(cfg, run.init_dir, run.scfg, run.device)
    step, history = _resume(run, u, summary) if resume else (0, [])
    # 6. the U-Net steps (eq. 4), with periodic states and validation
    val_records = _val_records(cfg)
    val_log: list = []
    end = cfg.steps if stop_after is None else min(cfg.steps, stop_after)
    t_unet = time.perf_counter()
    done = _run_steps(run, u, vae, latents, history, val_records, val_log, step, end, progress)
    summary["unet_seconds"] = time.perf_counter() - t_unet
    summary.update(_loss_summary(history))
    # 7. a run stopped early (``stop_after``) ends here; its last state is saved
    if stop_after is not None and done < cfg.steps:
        summary["stopped_at"] = done
        return summary
    # 8. the final validation, the exported checkpoint in OUT/model, OUT/summary.json
    return _finish(run, u, vae, val_records, val_log, summary)


# ----------------------------------------------------------------------------------------------
# the loop's steps


def _log_data(cfg: TrainConfig, data: TrainData) -> None:
    log.info("data: %s seg pairs, %s depth pairs at %dx%d", None if data.seg_img is None else len(data.seg_img),
             None if data.dep_img is None else len(data.dep_img), cfg.width, cfg.height)


def _resume(run: Run, u: UNetStage, summary: dict) -> tuple[int, list]:
    """Restore the latest state in ``OUT/checkpoints`` (if any); returns ``(step, history)``. A new
    ``cfg.lr`` is applied (and said) rather than the saved peak."""
    cfg = run.cfg
    st = latest_state(run.out)
    if st is None:
        return 0, []
    step, history = load_state(st, u.unet, u.opt, u.sched, u.gen, run.device, u.scaler)
    summary["resumed"] = {"step": step}
    saved_lr = float(u.sched.base_lrs[0])
    if saved_lr != cfg.lr:
        # the scheduler's state would silently keep the saved peak lr: a new one is applied, and said
        log.warning("resume: lr changed from %g to %g (the cosine over %d steps continues at step %d)",
                    saved_lr, cfg.lr, cfg.steps, step)
        set_peak_lr(u.opt, u.sched, cfg.lr)
        summary["resumed"]["lr"] = {"from": saved_lr, "to": cfg.lr}
    log.info("resumed from %s at step %d", st, step)
    return step, history


def _val_records(cfg: TrainConfig) -> list:
    return open_records(cfg.val_data)[: cfg.val_samples] if cfg.val_data else []


def _run_steps(run: Run, u: UNetStage, vae, latents: tuple[Optional[LatentSet], Optional[LatentSet]],
               history: list, val_records: list, val_log: list, start: int, end: int, progress: bool) -> int:
    """U-Net steps ``start`` .. ``end`` (appended to ``history``); returns the number of steps done."""
    from tqdm import tqdm

    cfg = run.cfg
    seg_lat, dep_lat = latents
    bar = tqdm(range(start, end), desc="unet", disable=not progress, initial=start, total=cfg.steps)
    done = start
    for step in bar:
        loss, parts = joint_step(u.unet, u.cond, seg_lat, dep_lat, u.gen, cfg, run.device, run.positional,
                                 u.autocast)
        optimizer_step(u, loss, cfg.grad_clip)
        history.append({"step": step + 1, "loss": loss.item(), **parts})
        done = step + 1
        if done % cfg.log_every == 0:
            bar.set_postfix(loss=f"{np.mean([h['loss'] for h in history[-cfg.log_every:]]):.4f}")
        if cfg.ckpt_every and (done % cfg.ckpt_every == 0 or done == end):
            save_state(run.out / "checkpoints" / f"step_{done:07d}.pt", u.unet, u.opt, u.sched, u.gen, done,
                       history, u.scaler)
        if val_records and cfg.val_every and done % cfg.val_every == 0 and done != cfg.steps:
            val_log.append({"step": done, **validate(u.unet, vae, u.cond, run.scfg, run.device, val_records)})
            log.info("val @%d: %s", done, val_log[-1])
    return done


def _loss_summary(history: list) -> dict:
    return {"history_tail": history[-5:],
            "loss_first": float(np.mean([h["loss"] for h in history[:20]])) if history else None,
            "loss_last": float(np.mean([h["loss"] for h in history[-20:]])) if history else None}


def _finish(run: Run, u: UNetStage, vae, val_records: list, val_log: list, summary: dict) -> dict:
    """The final validation, the export to ``OUT/model`` and ``OUT/summary.json``."""
    u.unet.eval()
    if val_records:
        val_log.append({"step": run.cfg.steps, **validate(u.unet, vae, u.cond, run.scfg, run.device, val_records)})
    summary["val"] = val_log
    summary["model_dir"] = str(export(run.out / "model", run.init_dir, u.unet, vae, run.scfg))
    summary["total_seconds"] = time.perf_counter() - run.t_start
    (run.out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    return summary
