"""``silica synth``: render a synthetic glass-scene split in the folder format ``silica eval`` reads."""

from __future__ import annotations


def configure(p):
    p.add_argument("out", help="output directory (images/, masks/, depth/, background_depth/, sensor_depth/, intrinsics/)")
    p.add_argument("--split", default="train", help="train | depth | val | test (disjoint seed ranges)")
    p.add_argument("--count", type=int, default=100, help="number of samples")
    p.add_argument("--start", type=int, default=0, help="first sample index within the split")
    p.add_argument("--height", type=int, default=192)
    p.add_argument("--width", type=int, default=256)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--glass-only", action="store_true", help="every scene has glass")
    g.add_argument("--no-glass", action="store_true", help="no scene has glass (depth pairs, as Hypersim in the paper)")
    p.add_argument("--workers", type=int, default=1, help="render processes")


def run(args) -> int:
    import time

    from silica_core.training.synth import write_split
    from silica_protocol.errors import InputError

    if args.count < 1:
        raise InputError("--count must be >= 1")
    glass = True if args.glass_only else (False if args.no_glass else None)
    t0 = time.perf_counter()
    root = write_split(args.out, args.split, args.count, height=args.height, width=args.width, glass=glass,
                       start=args.start, progress=True, workers=args.workers)
    print(f"wrote {args.count} {args.split} samples to {root} in {time.perf_counter() - t0:.1f} s")
    return 0
