"""Edge fusion: the service sends the model's maps at its processing size, the robot does the rest.

With ``resolution=model`` the service answers a frame with ``glass_prob`` and ``depth_map`` at the model's
size (a few tens of KB) and ``maps`` saying how it would have enlarged them. :func:`fuse_locally` enlarges
them to the sensor depth's size exactly as the pipeline does (``silica_protocol.maths.resize``), thresholds
the mask, and runs the same alignment, fusion and back-projection as the service
(``silica_protocol.maths.frame.process_frame``): numpy only, no torch on the robot. The result is the
:class:`~silica_client.results.PredictResult` a server-side frame would have given, within the maps'
quantisation (:func:`edge_formats`; ``tests/clients/test_link_options.py`` compares the two).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from silica_protocol import wire
from silica_protocol.maths.frame import process_frame
from silica_protocol.maths.geometry import Intrinsics
from silica_protocol.maths.resize import enlarge
from silica_protocol.wire import codecs

from .results import PredictResult


def edge_formats() -> dict[str, str]:
    """How the maps of an edge-fusion frame travel: the glass probability as an 8-bit PNG (the mask
    differs only where it is within 1/510 of the threshold) and the depth map in 12 bits as JPEG XL when
    this install has ``imagecodecs`` (about 23 KB at 256x144), else 16-bit zstd (about 74 KB)."""
    return {"glass_prob": "png8", "depth_map": "jxl12" if codecs.imagecodecs is not None else "u16.zst"}


def fuse_locally(result: PredictResult, sensor_m: Optional[np.ndarray], intrinsics: Optional[Intrinsics] = None, *,
                 outputs=None, fusion: str = "replace", point_stride: int = 1) -> PredictResult:
    """``result`` (maps at the model's size, ``header["maps"]``) + the sensor depth in metres (NaN / 0
    invalid; None: the maps only, enlarged) -> the full-resolution result. ``outputs``: which outputs to
    keep (default: mask, fused_depth, and points with intrinsics)."""
    doc = result.document or wire.ResultDocument.parse(result.header)
    maps = doc.maps
    if maps is None:
        raise ValueError("the result has no 'maps' description: it was not asked for at resolution=model")
    prob, dmap = result.outputs.get("glass_prob"), result.outputs.get("depth_map")
    if dmap is None:
        raise ValueError("edge fusion needs the depth_map output")
    size = tuple(sensor_m.shape) if sensor_m is not None else tuple(maps.for_size)
    depth_map = enlarge(dmap, size, maps.resize)
    glass_prob = enlarge(prob, size, maps.resize) if prob is not None else None
    mask = glass_prob > float(maps.mask_threshold) if glass_prob is not None else None
    kind = doc.depth_kind
    want = tuple(outputs) if outputs is not None else \
        ("mask", "fused_depth") + (("points",) if intrinsics is not None else ())
    arrays = {"glass_prob": glass_prob, "mask": mask, "depth_map": depth_map}
    if kind == "disparity":
        arrays["disparity"] = depth_map
    alignment, fused = None, {}
    if sensor_m is not None:
        res = process_frame(depth_map, mask, np.asarray(sensor_m, np.float32), intrinsics, want_points="points" in want,
                            point_stride=point_stride, space=kind, fusion=fusion,
                            fit_select=maps.fit_select, alignment=maps.alignment)
        arrays.update(aligned_depth=res.aligned_depth, fused_depth=res.fused_depth, points=res.points)
        alignment = res.alignment
        fused = {"alignment": res.alignment.to_dict(), "fusion": res.fusion}
    kept = {k: v for k, v in arrays.items() if k in want and v is not None}
    glass_fraction = float(np.mean(mask)) if mask is not None else None
    edge = wire.EdgeResult(**{**doc.to_header(), **fused, "image": {"height": size[0], "width": size[1]},
                              "outputs": {k: {"shape": list(v.shape), "edge": True} for k, v in kept.items()},
                              "glass_fraction": glass_fraction, "edge_fusion": True})
    header = {**result.header, **edge.to_header()}
    return dataclasses.replace(result, height=size[0], width=size[1], outputs=kept, alignment=alignment,
                               glass_fraction=glass_fraction, meta=header["outputs"], header=header, document=edge)
