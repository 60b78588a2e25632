"""Datasets on disk: the SILICA folder format and an adapter for the shared ClearGrasp frames.

Folder format (what ``silica synth`` writes and ``silica eval`` / ``silica train`` read)::

    ROOT/images/NAME.{png,jpg,jpeg}        RGB (required)
    ROOT/masks/NAME.png                    glass mask, any non-zero pixel = glass (optional)
    ROOT/depth/NAME.png                    ground-truth, glass-aware depth: 16-bit PNG, mm, 0 = invalid
    ROOT/sensor_depth/NAME.png             raw RGB-D sensor depth, same encoding (optional)
    ROOT/background_depth/NAME.png         first opaque surface (synthetic data only, optional)
    ROOT/intrinsics/NAME.json | ROOT/intrinsics.json   {"fx", "fy", "cx", "cy"} in pixels (optional)
    ROOT/dataset.json                      optional; "depth_scale" (PNG units per metre, default 1000)

Depth may also be given as ``.npy`` float metres (NaN = invalid) under the same names.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from silica_protocol.errors import InputError
from silica_protocol.maths.geometry import Intrinsics
from silica_protocol.wire.io import read_depth, read_image, read_mask

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".webp", ".ppm", ".bmp")


@dataclass
class Record:
    """Paths of one sample; ``None`` where the dataset lacks that modality."""

    name: str
    image: Path
    mask: Optional[Path] = None
    depth: Optional[Path] = None
    sensor_depth: Optional[Path] = None
    intrinsics: Optional[Intrinsics] = None
    depth_scale: float = 1000.0


@dataclass
class Item:
    """A loaded sample: ``rgb [H, W, 3]`` uint8, ``mask [H, W]`` bool, depths ``[H, W]`` float32 m (NaN invalid)."""

    name: str
    rgb: np.ndarray
    mask: Optional[np.ndarray]
    depth: Optional[np.ndarray]
    sensor_depth: Optional[np.ndarray]
    intrinsics: Optional[Intrinsics]


def load_item(r: Record) -> Item:
    rgb = read_image(r.image)
    hw = rgb.shape[:2]

    def check(a, what):
        if a is not None and a.shape != hw:
            raise InputError(f"{r.name}: {what} is {a.shape}, image is {hw}", code="shape_mismatch")
        return a

    mask = check(read_mask(r.mask), "mask") if r.mask else None
    depth = check(read_depth(r.depth, r.depth_scale), "depth") if r.depth else None
    sensor = check(read_depth(r.sensor_depth, r.depth_scale), "sensor depth") if r.sensor_depth else None
    return Item(r.name, rgb, mask, depth, sensor, r.intrinsics)


def _find(folder: Path, name: str, exts) -> Optional[Path]:
    for e in exts:
        p = folder / f"{name}{e}"
        if p.exists():
            return p
    return None


def _read_intrinsics(path: Path) -> Intrinsics:
    try:
        k = json.loads(path.read_text())
        return Intrinsics(float(k["fx"]), float(k["fy"]), float(k["cx"]), float(k["cy"]))
    except (KeyError, ValueError, TypeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: intrinsics must be JSON with fx, fy, cx, cy ({exc})", code="bad_intrinsics") from exc


def folder_records(root: str | Path) -> list[Record]:
    """Records of a folder-format dataset, sorted by name."""
    root = Path(root)
    img_dir = root / "images"
    if not img_dir.is_dir():
        raise InputError(f"{root} is not a folder dataset: no images/ directory")
    scale = 1000.0
    if (root / "dataset.json").exists():
        scale = float(json.loads((root / "dataset.json").read_text()).get("depth_scale", 1000.0))
    shared_k = _read_intrinsics(root / "intrinsics.json") if (root / "intrinsics.json").exists() else None
    out = []
    for p in sorted(img_dir.iterdir()):
        if p.suffix.lower() not in IMAGE_EXTS:
            continue
        n = p.stem
        k_path = root / "intrinsics" / f"{n}.json"
        out.append(Record(
            name=n, image=p,
            mask=_find(root / "masks", n, (".png",)),
            depth=_find(root / "depth", n, (".png", ".npy")),
            sensor_depth=_find(root / "sensor_depth", n, (".png", ".npy")),
            intrinsics=_read_intrinsics(k_path) if k_path.exists() else shared_k,
            depth_scale=scale,
        ))
    if not out:
        raise InputError(f"{img_dir} holds no images")
    return out


def cleargrasp_records(shared_data: str | Path = "/work/shared/data") -> list[Record]:
    """The shared ClearGrasp D435 frames (manifest.json ``glass_gt``): RGB, transparent-object mask,
    sensor depth (objects transparent) and ground truth (opaque replicas), 16-bit mm."""
    root = Path(shared_data)
    if root.name == "glass_gt":
        root = root.parent
    man_path = root / "manifest.json"
    if not man_path.exists():
        raise InputError(f"{man_path} not found (expected the shared data manifest)")
    gg = json.loads(man_path.read_text())["glass_gt"]
    k = gg["intrinsics"]
    intr = Intrinsics(float(k["fx"]), float(k["fy"]), float(k["cx"]), float(k["cy"]))
    out = []
    for fid, fr in sorted(gg["frames"].items()):
        out.append(Record(
            name=f"cleargrasp_{fid}", image=root / fr["rgb"], mask=root / fr["mask"],
            depth=root / fr["depth_gt"], sensor_depth=root / fr["depth_sensor"],
            intrinsics=intr, depth_scale=float(fr.get("depth_scale", 1000)),
        ))
    return out


def open_records(path: str | Path) -> list[Record]:
    """A folder dataset, or the shared ClearGrasp frames (``path`` = the shared data dir, its
    ``glass_gt/`` folder, or the word ``cleargrasp``)."""
    if str(path) == "cleargrasp":
        return cleargrasp_records()
    p = Path(path)
    if (p / "images").is_dir():
        return folder_records(p)
    if (p / "manifest.json").exists() or (p.name == "glass_gt" and (p.parent / "manifest.json").exists()):
        return cleargrasp_records(p)
    raise InputError(f"{p}: neither a folder dataset (images/) nor the shared data with manifest.json")
