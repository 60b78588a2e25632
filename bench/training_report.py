"""Collect the training figures of issue #5 into bench/results/ from the runs/ that
scripts/train_default.sh and the ablation loop (README "Ablations") leave behind.

    python bench/training_report.py                       # default + ablations
    python bench/training_report.py --runs runs --out bench/results

Reads each run's ``summary.json`` and the ``results.json`` that ``silica eval`` wrote; computes
nothing itself, so the JSON says exactly what the eval printed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
from pathlib import Path

STAGES = (  # (run dir, what it is)
    ("default", "stages 1-2: VAE 250 steps, U-Net 2000 steps, resumed to 4000"),
    ("default_long", "stage 3: resumed from step 4000 to 11000 (peak lr 8e-4, cosine stretched to 11000)"),
    ("default_xl", "stage 4: fine-tune of stage 3 on 6000 + 2000 pairs (configs/train_default_finetune_cpu.json)"),
)
MODELS = (  # (eval dir under runs/eval, label)
    ("xl", "shipped: stage 4"),
    ("long", "stage 3 (11000 steps), the previous default"),
)
ABLATIONS = (
    ("clip", "CLIP conditioning, glass-free depth pairs (the paper's recipe)", ""),
    ("positional", "positional task switcher (eq. 3) instead of CLIP", " --task-switcher positional"),
    ("withglass", "depth pairs include glass scenes (glass-aware depth labels)", " --depth-with-glass"),
)


def _load(p: Path):
    return json.loads(p.read_text()) if p.exists() else None


def _eval(p: Path):
    ev = _load(p)
    if ev is None:
        return None
    ev.pop("per_image", None)
    ev.get("model", {}).pop("source", None)
    return ev


def _train(run: Path):
    s = _load(run / "summary.json")
    if s is None:
        return None
    keep = ("vae", "encode_seconds", "unet_seconds", "total_seconds", "loss_first", "loss_last", "val", "resumed")
    return {"run_dir": str(run), **{k: s.get(k) for k in keep if k in s}, "config": s.get("config")}


def _env() -> dict:
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    return {"machine": f"{os.cpu_count()}-core CPU, no GPU", "python": platform.python_version(), "commit": commit}


def _pct(x) -> str:
    return "-" if x is None or x != x else f"{100 * x:.1f}"


def _num(x) -> str:
    return "-" if x is None or x != x else f"{x:.3f}"


def _row(label: str, ev: dict | None) -> str:
    """One markdown row: table I (all images, glass images, pooled), II, III and the filter gain."""
    if not ev:
        return f"| {label} | (not evaluated) |"
    s, d, g = ev["segmentation"], ev["depth"], ev.get("glass_depth", {})
    raw, nf, mf, gtm = (g.get(k, {}).get("abs_rel") for k in ("sensor", "no_filter", "mask_filter", "gt_mask_filter"))
    gain = f"{nf / mf:.2f}x" if nf and mf else "-"
    return (f"| {label} | {_pct(s.get('glass_iou'))} | {_pct(s.get('glass_iou_glass_images'))} | "
            f"{_pct(s.get('pooled_glass_iou'))} | {_pct(s.get('miou'))} | {_num(d.get('abs_rel'))} | "
            f"{_pct(d.get('delta1'))} | {_num(raw)} | {_num(nf)} | {_num(mf)} | {gain} | {_num(gtm)} |")


HEADER = ("| model / data | glass IoU % | glass IoU %, glass images | pooled glass IoU % | mIoU % | AbsRel | "
          "delta1 % | glass AbsRel, raw sensor | fused, no filter | fused, mask filter | filter gain | "
          "GT mask (oracle) |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|")


def markdown(default: dict, abl: dict) -> str:
    """The README / model-card tables, from the two JSON documents."""
    lines = [HEADER]
    for label, m in default["models"].items():
        lines.append(_row(f"{label}, synthetic test", m["synthetic_test"]))
        lines.append(_row(f"{label}, ClearGrasp real", m["cleargrasp"]))
    lines += ["", HEADER.replace("model / data", "ablation (synthetic test)")]
    for v, r in abl["runs"].items():
        loss = (r.get("train") or {}).get("loss_last")
        lines.append(_row(f"{r['variant']} (final loss {_num(loss)})", r["test"]))
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="runs")
    ap.add_argument("--out", default="bench/results")
    ap.add_argument("--ablation-prefix", default="abl6k_", help="ablation run dirs are RUNS/PREFIX{clip,...}")
    ap.add_argument("--markdown", action="store_true", help="also print the README / model-card tables")
    a = ap.parse_args(argv)
    runs, out = Path(a.runs), Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    env = _env()
    default = {
        "what": "the shipped default (silica_core/weights/default): tiny model trained from scratch on synthetic "
                "scenes, four stages",
        "command": "scripts/train_default.sh",
        "env": env,
        "stages": [{"stage": what, **(_train(runs / d) or {"run_dir": str(runs / d), "missing": True})}
                   for d, what in STAGES],
        "models": {label: {"eval_dir": str(runs / "eval" / d),
                           "synthetic_test": _eval(runs / "eval" / d / "test" / "results.json"),
                           "cleargrasp": _eval(runs / "eval" / d / "cleargrasp" / "results.json")}
                   for d, label in MODELS},
    }
    (out / "training_default.json").write_text(json.dumps(default, indent=2, default=float) + "\n")
    abl = {"what": "ablations from scratch on one schedule (configs/train_ablation_cpu.json), same data and "
                   "frozen VAE, scored on the whole synthetic test split",
           "env": env, "runs": {}}
    for v, desc, flag in ABLATIONS:
        name = f"{a.ablation_prefix}{v}"
        abl["runs"][v] = {"variant": desc,
                          "command": f"silica train --config configs/train_ablation_cpu.json --out runs/{name}{flag}",
                          "train": _train(runs / name),
                          "test": _eval(runs / "eval" / name / "test" / "results.json")}
    (out / "training_ablations.json").write_text(json.dumps(abl, indent=2, default=float) + "\n")
    print(f"wrote {out / 'training_default.json'} and {out / 'training_ablations.json'}")
    if a.markdown:
        print(markdown(default, abl))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
