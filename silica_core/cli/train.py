"""``silica train``: the paper's joint training (VAE pre-stage for the tiny family, then the U-Net)."""

from __future__ import annotations


def configure(p):
    p.add_argument("--config", help="JSON file of TrainConfig keys (configs/train_*.json)")
    p.add_argument("--out", dest="out_dir", help="run directory (checkpoints/, vae/, model/, summary.json)")
    p.add_argument("--seg-data", action="append", help="folder dataset of segmentation pairs (repeatable)")
    p.add_argument("--depth-data", action="append", help="folder dataset of depth pairs (repeatable)")
    p.add_argument("--val-data", help="folder dataset for validation")
    p.add_argument("--init", help="'tiny' or a diffusers-layout checkpoint (e.g. Stable Diffusion 2)")
    p.add_argument("--task-switcher", choices=["clip", "positional"])
    p.add_argument("--tasks", choices=["joint", "segmentation", "depth"])
    p.add_argument("--depth-with-glass", action="store_true", default=None,
                   help="ablation: depth pairs include glass scenes (default: glass-free depth pairs only)")
    p.add_argument("--steps", type=int)
    p.add_argument("--vae-steps", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--height", type=int)
    p.add_argument("--width", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--device")
    p.add_argument("--mixed-precision", choices=["auto", "no", "bf16", "fp16"])
    p.add_argument("--threads", type=int)
    p.add_argument("--max-seg-samples", type=int)
    p.add_argument("--max-depth-samples", type=int)
    p.add_argument("--no-resume", action="store_true", help="ignore saved states in the run directory")
    p.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    import json

    from silica_core.training.train import TrainConfig, train

    keys = ["out_dir", "val_data", "init", "task_switcher", "tasks", "depth_with_glass", "steps", "vae_steps",
            "batch_size", "lr", "height", "width", "seed", "device", "mixed_precision", "threads",
            "max_seg_samples", "max_depth_samples"]
    over = {k: getattr(args, k) for k in keys}
    over["seg_data"] = args.seg_data
    over["depth_data"] = args.depth_data
    cfg = TrainConfig.from_file(args.config, **over) if args.config else TrainConfig(
        **{k: v for k, v in over.items() if v is not None})
    summary = train(cfg, resume=not args.no_resume, progress=not args.no_progress)
    print(json.dumps({k: summary.get(k) for k in ("loss_first", "loss_last", "val", "model_dir", "total_seconds")},
                     indent=2, default=float))
    return 0
