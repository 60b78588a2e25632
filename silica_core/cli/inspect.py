"""``silica inspect DIR_OR_ID``: the checkpoint profile the service would run, where each field came
from, the modules' parameter counts, dtypes and weight files; exits 1 on a checkpoint it would refuse.

Nothing is loaded onto a device: parameter counts and dtypes are read from the weight files' headers.
"""

from __future__ import annotations

import json
import struct
from collections import Counter
from pathlib import Path

from silica_core.cli.model_args import add_model_arguments
from silica_protocol import wire

#: how ``silica inspect`` names each layout
LAYOUT_NAMES = {"silica": "this project's layout, silica.json", "silica-release": "the paper authors' release layout",
                "lotus-d": "Lotus-D's layout", "marigold": "diffusers' Marigold layout"}


def configure(p):
    p.add_argument("source", nargs="?", default=None, help="checkpoint directory or hub id (default: embedded model)")
    add_model_arguments(p, device=False)
    p.add_argument("--json", action="store_true", help="print one JSON document instead of tables")


def _safetensors_header(path: Path) -> dict:
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        return json.loads(f.read(n))


def weights_summary(folder: Path, variant: str | None) -> dict:
    """Parameter count, dtypes and files of one module folder (safetensors headers, or a .bin read on the CPU)."""
    from silica_core.model.checkpoint import weight_variant

    v = weight_variant(folder, variant)
    files = [p for p in sorted(folder.glob("*")) if p.suffix in (".safetensors", ".bin")]
    chosen = [p for p in files if (v is None and len(p.name.split(".")) == 2)
              or (v is not None and p.name.split(".")[-2].split("-")[0] == v)]
    if any(p.suffix == ".safetensors" for p in chosen):
        chosen = [p for p in chosen if p.suffix == ".safetensors"]
    params, dtypes = 0, Counter()
    for p in chosen:
        if p.suffix == ".safetensors":
            for name, t in _safetensors_header(p).items():
                if name == "__metadata__":
                    continue
                n = 1
                for d in t["shape"]:
                    n *= int(d)
                params += n
                dtypes[t["dtype"]] += n
        else:
            import torch

            for t in torch.load(p, map_location="cpu", weights_only=True, mmap=True).values():
                params += t.numel()
                dtypes[str(t.dtype).replace("torch.", "")] += t.numel()
    cfg = json.loads((folder / "config.json").read_text())
    return {"class": cfg.get("_class_name") or (cfg.get("architectures") or ["?"])[0], "parameters": params,
            "dtypes": dict(dtypes), "variant": v,
            "files": [{"name": p.name, "bytes": p.stat().st_size, "used": p in chosen} for p in files]}


def inspect_checkpoint(source, *, family=None, variant=None, processing_resolution=None) -> dict:
    from silica_core.model.checkpoint import MODULES, check_modules, resolve_source
    from silica_core.model.profile import describe, resolve_profile

    path = resolve_source(source)
    profile = resolve_profile(path, family=family, label=str(source or ""),
                              overrides={"processing_resolution": processing_resolution})
    check_modules(path)
    modules = {m: weights_summary(path / m, variant) for m in MODULES}
    return {"source": str(source or "default"), "path": str(path), "profile": profile.to_dict(),
            "fields": [{"field": f, "value": v, "source": s} for f, v, s in describe(profile)],
            "outputs": list(wire.model_outputs(profile.has_mask, profile.depth_output)), "modules": modules}


def run(args) -> int:
    doc = inspect_checkpoint(args.source or args.model, family=args.family, variant=args.variant,
                             processing_resolution=args.processing_resolution)
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    p = doc["profile"]
    print(f"{doc['source']}  ->  {doc['path']}")
    layout = LAYOUT_NAMES.get(p["layout"], p["layout"])
    print(f"family {p['family']} ({layout}), tasks {', '.join(p['tasks'])}, depth head predicts "
          f"{p['depth_output']}; outputs: {', '.join(doc['outputs'])}\n")
    w = max(len(r["field"]) for r in doc["fields"])
    wv = min(48, max(len(r["value"]) for r in doc["fields"]))
    for r in doc["fields"]:
        print(f"  {r['field']:<{w}}  {r['value']:<{wv}}  {r['source']}")
    print()
    for name, m in doc["modules"].items():
        dt = ", ".join(f"{k} {v / max(1, m['parameters']):.0%}" for k, v in m["dtypes"].items())
        print(f"  {name:<13} {m['class']:<22} {m['parameters'] / 1e6:9.2f} M parameters  ({dt})"
              f"{'  variant ' + m['variant'] if m['variant'] else ''}")
        for f in m["files"]:
            print(f"      {'*' if f['used'] else ' '} {f['name']}  {f['bytes'] / 1e6:.1f} MB")
    return 0
