"""``silica eval``: the paper's tables I-III for a checkpoint on a folder dataset or the shared frames."""

from __future__ import annotations

from silica_core.cli.model_args import add_model_arguments, load_pipeline


def configure(p):
    p.add_argument("data", nargs="+",
                   help="folder dataset(s) (images/, masks/, depth/, sensor_depth/, intrinsics/), the shared "
                        "data directory or its glass_gt/ folder, or 'cleargrasp'")
    p.add_argument("--out", help="directory for results.json and grid.png (one sub-folder per dataset)")
    add_model_arguments(p)
    p.add_argument("--limit", type=int, default=0, help="evaluate only the first N images")
    p.add_argument("--max-depth", type=float, default=30.0, help="ground-truth depth range, metres")
    p.add_argument("--min-depth", type=float, default=1e-3)
    p.add_argument("--grid-images", type=int, default=6)
    p.add_argument("--eigen-crop", action="store_true",
                   help="NYUv2 protocol: score depth inside the Eigen crop only (rows 45:471, cols 41:601 of 480x640)")


def run(args) -> int:
    from pathlib import Path

    from silica_core.datasets import open_records
    from silica_core.evaluation.evaluate import EvalOptions, evaluate_records, write_result
    pipe = load_pipeline(args)
    opts = EvalOptions(min_depth=args.min_depth, max_depth=args.max_depth, grid_images=args.grid_images,
                       eigen_crop=args.eigen_crop)
    for data in args.data:
        recs = open_records(data)[: args.limit or None]
        out = None
        if args.out:
            out = Path(args.out) / (Path(str(data)).name or "data")
            out.mkdir(parents=True, exist_ok=True)
        res = evaluate_records(pipe, recs, options=opts, grid_path=(out / "grid.png") if out else None)
        print(f"== {data}  ({len(recs)} images, model {pipe.info()['name']} [{pipe.source}])")
        print(res.tables())
        if out:
            write_result(res, out / "results.json", {"data": str(data), "model": pipe.info()})
            print(f"wrote {out / 'results.json'} and {out / 'grid.png'}")
    return 0
