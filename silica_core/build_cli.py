"""``silica build-model``: write a randomly initialised checkpoint of the tiny or SD2 configs."""

from __future__ import annotations


def configure(p):
    p.add_argument("out", help="output directory")
    p.add_argument("--family", choices=["tiny", "sd2"], default="tiny")
    p.add_argument("--positional-switcher", action="store_true",
                   help="U-Net with class_embed_type='projection' (paper eq. 3) instead of CLIP prompts")
    p.add_argument("--seed", type=int, default=0)


def run(args) -> int:
    from .model_factory import build_checkpoint

    path = build_checkpoint(args.out, family=args.family, positional_switcher=args.positional_switcher, seed=args.seed)
    print(path)
    return 0
