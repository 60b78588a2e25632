"""``silica build-model``: write a randomly initialised checkpoint: this project's (tiny or SD2 configs),
or a tiny one in the paper authors' release layout, Marigold's or Lotus-D's (to try loading other projects'
checkpoints)."""

from __future__ import annotations


def configure(p):
    p.add_argument("out", help="output directory")
    p.add_argument("--family", choices=["tiny", "sd2"], default="tiny", help="size of this project's layout")
    p.add_argument("--layout", choices=["silica", "silica-release", "marigold", "lotus-d"], default="silica",
                   help="whose layout: this project's (with silica.json), the paper authors' release (model_index.json "
                        "naming SILICA, fp16 weights), Marigold's (saved by diffusers' MarigoldDepthPipeline) or "
                        "Lotus-D's; the last three are always tiny")
    p.add_argument("--positional-switcher", action="store_true",
                   help="U-Net with class_embed_type='projection' (paper eq. 3) instead of CLIP prompts")
    p.add_argument("--seed", type=int, default=0)


def run(args) -> int:
    from silica_core.model.factory import (
        build_checkpoint,
        build_lotus_d_checkpoint,
        build_marigold_checkpoint,
        build_release_checkpoint,
    )

    if args.layout == "silica-release":
        path = build_release_checkpoint(args.out, seed=args.seed)
    elif args.layout == "marigold":
        path = build_marigold_checkpoint(args.out, seed=args.seed)
    elif args.layout == "lotus-d":
        path = build_lotus_d_checkpoint(args.out, seed=args.seed)
    else:
        path = build_checkpoint(args.out, family=args.family, positional_switcher=args.positional_switcher,
                                seed=args.seed)
    print(path)
    return 0
