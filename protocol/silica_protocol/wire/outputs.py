"""Output encodings: each output array travels as one blob in one encoding, described by a small metadata
dict ``{"encoding", "dtype", "shape", "units", ...}`` (the table in :mod:`silica_protocol.wire`), and the JSON
form of an output (its blob inline as base64; rle: the counts string as is)."""

from __future__ import annotations

import base64
from dataclasses import dataclass
from typing import Any

import numpy as np

from silica_protocol.errors import CodecError, InputError
from silica_protocol.maths.geometry import ply_bytes
from silica_protocol.maths.units import FusedDepth, UnitDepth
from silica_protocol.wire import codecs

OUTPUTS: dict[str, tuple[str, ...]] = {
    "mask": ("png1", "rle", "u8.zst"),
    "glass_prob": ("png8", "f16.zst", "f32.zst", "u16.zst", "jxl16", "jxl12"),
    "depth_map": ("f16.zst", "f32.zst", "png8", "u16.zst", "jxl16", "jxl12"),
    "disparity": ("f16.zst", "f32.zst", "png8", "u16.zst", "jxl16", "jxl12"),
    "aligned_depth": ("u16.zst", "png16", "jxl16", "f32.zst", "f16.zst"),
    "fused_depth": ("u16.zst", "png16", "jxl16", "f32.zst", "f16.zst"),
    "points": ("f32.zst", "ply"),
}
#: Outputs that need sensor depth (metric scale).
METRIC_OUTPUTS = ("aligned_depth", "fused_depth", "points")
#: Outputs that need the model's glass head (checkpoints of the depth-only families have none).
MASK_OUTPUTS = ("mask", "glass_prob")

_UNITS = {"mask": None, "glass_prob": "probability", "disparity": "relative", "depth_map": "relative",
          "aligned_depth": "m", "fused_depth": "m", "points": "m"}


def model_outputs(has_mask: bool, depth_kind: str) -> tuple[str, ...]:
    """The outputs a model can give: no mask outputs without a glass head, no ``disparity`` from a
    model that predicts depth (its map is ``depth_map``)."""
    return tuple(o for o in OUTPUTS if (has_mask or o not in MASK_OUTPUTS)
                 and (depth_kind == "disparity" or o != "disparity"))


def base_outputs(has_mask: bool, depth_kind: str) -> tuple[str, ...]:
    """The default outputs of a frame without sensor depth: the mask (if any) and the model's depth map."""
    return (("mask",) if has_mask else ()) + (("disparity",) if depth_kind == "disparity" else ("depth_map",))


@dataclass(frozen=True)
class ModelOutputs:
    """What a model can give (``available``) and what a frame without sensor depth gets by default
    (``base``): the request rules (:meth:`silica_protocol.wire.options.FrameFields.check`) read them.

    >>> ModelOutputs.of(has_mask=False, depth_kind="depth").base
    ('depth_map',)
    """

    available: tuple[str, ...] = tuple(OUTPUTS)
    base: tuple[str, ...] = ("mask", "disparity")

    @classmethod
    def of(cls, has_mask: bool, depth_kind: str) -> "ModelOutputs":
        """A model's: :func:`model_outputs` and :func:`base_outputs`."""
        return cls(model_outputs(has_mask, depth_kind), base_outputs(has_mask, depth_kind))


#: a model with every output (the rules before a model is named)
ANY_MODEL = ModelOutputs()


def default_format(output: str) -> str:
    check_format(output, None)
    return OUTPUTS[output][0]


def check_format(output: str, fmt: str | None) -> None:
    if output not in OUTPUTS:
        raise InputError(f"unknown output {output!r}; choose from {', '.join(OUTPUTS)}", code="bad_outputs")
    if fmt is not None and fmt not in OUTPUTS[output]:
        raise InputError(f"output {output!r} cannot be encoded as {fmt!r}; choose from {', '.join(OUTPUTS[output])}",
                         code="bad_format")


#: depth as integer millimetres: the encoders (of the uint16 units) and decoders of each encoding
_DEPTH_UNIT_ENCODERS = {"u16.zst": lambda u: codecs.encode_npy(u, compress=True, level=1),
                        "png16": codecs.encode_units_png16, "jxl16": codecs.encode_units_jxl}
_DEPTH_UNIT_DECODERS = {"u16.zst": codecs.decode_depth_u16zst, "png16": codecs.decode_depth_png16,
                        "jxl16": codecs.decode_depth_jxl}


#: [0, 1] maps as integers: the largest value of each encoding
_MAP_SCALES = {"u16.zst": 65535, "jxl16": 65535, "jxl12": 4095}


def encode_output(output: str, array, fmt: str | None = None) -> tuple[dict, bytes]:
    """Encode one output array; returns ``(metadata, blob)``. A depth may also be a
    :class:`~silica_protocol.maths.units.FusedDepth` or :class:`~silica_protocol.maths.units.UnitDepth`: the
    millimetre encodings then take its integer units as they are kept, without making float metres."""
    fmt = fmt or default_format(output)
    check_format(output, fmt)
    unit_depth = fmt in _DEPTH_UNIT_ENCODERS and output in METRIC_OUTPUTS
    a = array if unit_depth and isinstance(array, (FusedDepth, UnitDepth)) else np.asarray(array)
    meta: dict[str, Any] = {"encoding": fmt, "shape": list(a.shape), "units": _UNITS[output]}
    if fmt == "png1":
        blob, meta["dtype"] = codecs.encode_mask_png1(a), "bool"
    elif fmt == "rle":
        rle = codecs.encode_mask_rle(a, compressed=True)
        blob, meta["dtype"], meta["size"] = rle["counts"].encode("ascii"), "bool", rle["size"]
    elif fmt == "png8":
        blob, meta["dtype"], meta["scale"] = codecs.encode_prob_png8(a), "uint8", 255
    elif unit_depth:
        mm = a.to_units(1000.0) if isinstance(a, (FusedDepth, UnitDepth)) else codecs.depth_to_units(a, 1000.0)
        blob, meta["dtype"], meta["scale"], meta["units"] = _DEPTH_UNIT_ENCODERS[fmt](mm), "uint16", 1000, "mm"
    elif fmt in _MAP_SCALES:  # a [0, 1] map in 16 (or 12) bits
        top = _MAP_SCALES[fmt]
        q = np.rint(np.clip(np.nan_to_num(np.asarray(a, np.float32)), 0.0, 1.0) * np.float32(top)).astype(np.uint16)
        blob = codecs.encode_npy(q, level=1) if fmt == "u16.zst" else codecs.encode_units_jxl(q)
        meta["dtype"], meta["scale"] = "uint16", top
    elif fmt == "ply":
        blob, meta["dtype"] = ply_bytes(a), "float32"
    else:  # u8.zst / f16.zst / f32.zst
        dtype = {"u8.zst": "uint8", "f16.zst": "float16", "f32.zst": "float32"}[fmt]
        blob, meta["dtype"] = codecs.encode_npy(a, dtype=dtype), dtype
    return meta, blob


def decode_output(output: str, meta: dict, blob: bytes) -> np.ndarray:
    """Inverse of :func:`encode_output`, to the documented decoded dtype and units."""
    fmt = meta.get("encoding")
    if fmt is None:
        raise CodecError(f"output {output!r} has no encoding", code="bad_frame")
    check_format(output, fmt)
    if fmt == "png1":
        return codecs.decode_mask_png(blob)
    if fmt == "rle":
        return codecs.decode_mask_rle({"size": meta["size"], "counts": blob.decode("ascii")})
    if fmt == "png8":
        return codecs.decode_prob_png8(blob)
    if fmt in _DEPTH_UNIT_DECODERS and output in METRIC_OUTPUTS:
        return _DEPTH_UNIT_DECODERS[fmt](blob, float(meta.get("scale", 1000)))
    if fmt in _MAP_SCALES:
        q = codecs.decode_npy(blob) if fmt == "u16.zst" else codecs.decode_units_jxl(blob)
        return (q.astype(np.float32) / np.float32(meta.get("scale", _MAP_SCALES[fmt]))).astype(np.float32)
    if fmt == "ply":
        return _decode_ply_points(blob)
    arr = codecs.decode_npy(blob)
    if output == "mask":
        return arr.astype(bool)
    return arr.astype(np.float32)


def _decode_ply_points(blob: bytes) -> np.ndarray:
    end = blob.find(b"end_header\n")
    if end < 0:
        raise CodecError("PLY has no end_header")
    header = blob[:end].decode("ascii", errors="replace").split("\n")
    n = next((int(line.split()[-1]) for line in header if line.startswith("element vertex")), None)
    if n is None:
        raise CodecError("PLY has no vertex count")
    has_color = any("red" in line for line in header)
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + ([("r", "u1"), ("g", "u1"), ("b", "u1")] if has_color else [])
    rec = np.frombuffer(blob, dtype=dtype, count=n, offset=end + len(b"end_header\n"))
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# JSON form: blobs inline as base64 (rle: the counts string as is)


def output_to_json(meta: dict, blob: bytes) -> dict:
    out = dict(meta)
    out["data"] = blob.decode("ascii") if meta["encoding"] == "rle" else base64.b64encode(blob).decode("ascii")
    return out


def output_from_json(item: dict) -> tuple[dict, bytes]:
    meta = {k: v for k, v in item.items() if k != "data"}
    data = item.get("data", "")
    try:
        blob = data.encode("ascii") if meta.get("encoding") == "rle" else base64.b64decode(data, validate=True)
    except Exception as exc:
        raise CodecError(f"output data is not valid base64: {exc}") from exc
    return meta, blob
