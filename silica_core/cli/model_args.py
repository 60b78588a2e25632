"""The model options every command that loads a checkpoint shares (``predict``, ``eval``, ``inspect``)."""

from __future__ import annotations

from silica_core.model.profile import FAMILIES


def add_model_arguments(p, *, device: bool = True) -> None:
    p.add_argument("--model", default=None, help="checkpoint directory or hub id (default: embedded model)")
    p.add_argument("--family", choices=FAMILIES, default=None,
                   help="checkpoint family, when silica.json / model_index.json do not say (see `silica inspect`)")
    p.add_argument("--variant", default=None, help="weight variant, e.g. fp16 (found by itself when it is the only one)")
    p.add_argument("--processing-resolution", type=int, default=None,
                   help="long edge the model sees, in pixels (0 = native; default: the checkpoint's)")
    if device:
        p.add_argument("--device", default=None)
        p.add_argument("--dtype", default=None)


def load_pipeline(args):
    from silica_core.model.pipeline import SilicaPipeline

    return SilicaPipeline.from_pretrained(args.model, device=args.device, dtype=args.dtype, family=args.family,
                                          variant=args.variant, processing_resolution=args.processing_resolution)
