"""Validation during training: the inference pipeline itself, run over the in-memory modules, so the
exported checkpoint reproduces the scores."""

from __future__ import annotations

from silica_core.evaluation.evaluate import evaluate_records
from silica_core.model.config import SilicaConfig
from silica_core.training.export import build_pipeline
from silica_core.training.step import Conditioning


def validate(unet, vae, cond: Conditioning, scfg: SilicaConfig, device, records) -> dict:
    """Run the inference pipeline over the in-memory modules on validation records."""
    was = unet.training
    unet.eval()
    pipe = build_pipeline(unet, vae, cond, scfg, device)
    res = evaluate_records(pipe, records, progress=False)
    unet.train(was)
    return res.headline()
