"""The SILICA wire format, shared by the service and the client SDK (numpy, Pillow, zstandard only).

Two pieces:

1. **Output encodings.** Each output array travels as one blob in one encoding, described by a small
   metadata dict ``{"encoding", "dtype", "shape", "units", ...}``:

   ============== ============================ =====================================================
   output         encodings (first = default)  decoded as
   ============== ============================ =====================================================
   mask           png1, rle, u8.zst            bool [H, W]
   glass_prob     png8, f16.zst, f32.zst,      float32 [H, W] in [0, 1]
                  u16.zst, jxl16, jxl12
   disparity      f16.zst, f32.zst, png8,      float32 [H, W] in [0, 1] (affine-invariant)
                  u16.zst, jxl16, jxl12
   depth_map      (as disparity)               float32 [H, W] in [0, 1]: the depth head's map as predicted
                                               (``depth_kind`` in the document says disparity or depth)
   aligned_depth  u16.zst, png16, jxl16,       float32 [H, W] metres, NaN invalid
                  f32.zst, f16.zst
   fused_depth    (as aligned_depth)           float32 [H, W] metres, NaN invalid
   points         f32.zst, ply                 float32 [N, 3] metres, camera optical frame
   ============== ============================ =====================================================

   ``u16.zst``, ``png16`` and ``jxl16`` (lossless JPEG XL) of depth are millimetres (``"scale": 1000`` units
   per metre), 0 = invalid; of a [0, 1] map they are ``round(v * 65535)`` (``"scale": 65535``; ``jxl12``:
   ``round(v * 4095)``, a third of the bytes, for edge fusion's depth map); ``*.zst``
   is a zstd-compressed little-endian ``.npy`` (never pickled); ``rle`` is COCO RLE, whose blob is the
   pycocotools ``counts`` string in ASCII and whose metadata carries ``"size": [H, W]``.

2. **The binary container** (``application/x-silica``): what binary HTTP responses, WebSocket replies
   and WebSocket frames are made of::

       bytes 0..3   magic: b"SLC1" (results) or b"SLF1" (frames sent to the service)
       bytes 4..7   uint32 little-endian N: length of the JSON header
       bytes 8..8+N UTF-8 JSON header; header["blobs"][name] = {"offset": o, "length": n}
       then         the blobs, concatenated; blob `name` is payload[8+N+o : 8+N+o+n]

   A C++ robot parses it with two reads and a JSON parser; nothing is base64-encoded.
"""

from __future__ import annotations

import base64
import struct
from typing import Any

import numpy as np
import orjson

from silica_protocol.errors import CodecError, InputError
from silica_protocol.maths.units import FusedDepth, UnitDepth
from silica_protocol.wire import codecs

RESULT_MAGIC = b"SLC1"
FRAME_MAGIC = b"SLF1"
BINARY_MEDIA_TYPE = "application/x-silica"
MAX_HEADER_BYTES = 1 << 20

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
        from silica_protocol.maths.geometry import ply_bytes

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


# ----------------------------------------------------------------------------------------------
# the response document: one layout for HTTP (JSON, msgpack, binary) and WebSocket results

#: response kinds and their media types
RESULT_MEDIA_TYPES = {"json": "application/json", "binary": BINARY_MEDIA_TYPE, "msgpack": "application/msgpack"}


def encode_result(doc: dict, metas: dict[str, dict], blobs: dict[str, bytes], kind: str = "binary") -> bytes:
    """The response document as bytes: ``doc`` (every field but ``outputs``) plus each output's metadata
    and blob, as JSON (``data`` in base64; rle as its counts string), msgpack (``data`` raw) or the
    binary container (metadata in the header, blobs after it). HTTP and WebSocket results share it."""
    if kind == "json":
        return orjson.dumps({**doc, "outputs": {n: output_to_json(metas[n], blobs[n]) for n in metas}},
                            option=orjson.OPT_SERIALIZE_NUMPY)
    if kind == "msgpack":
        import msgpack

        return msgpack.packb({**doc, "outputs": {n: {**metas[n], "data": blobs[n]} for n in metas}},
                             use_bin_type=True)
    if kind == "binary":
        return pack({**doc, "outputs": metas}, blobs)
    raise InputError(f"response kind must be one of {', '.join(RESULT_MEDIA_TYPES)}, got {kind!r}")


def decode_result(body: bytes, kind: str = "binary") -> tuple[dict, dict[str, bytes]]:
    """Inverse of :func:`encode_result`: ``(document with outputs' metadata only, blobs by name)``."""
    if kind == "binary":
        return unpack(body, magic=RESULT_MAGIC)
    if kind == "json":
        doc = orjson.loads(body)
    elif kind == "msgpack":
        import msgpack

        doc = msgpack.unpackb(body, raw=False)
    else:
        raise InputError(f"response kind must be one of {', '.join(RESULT_MEDIA_TYPES)}, got {kind!r}")
    if not isinstance(doc, dict):
        raise CodecError("a result document must be an object")
    metas, blobs = {}, {}
    for name, item in (doc.get("outputs") or {}).items():
        if kind == "json":
            metas[name], blobs[name] = output_from_json(item)
        else:
            metas[name] = {k: v for k, v in item.items() if k != "data"}
            blobs[name] = bytes(item.get("data") or b"")
    return {**doc, "outputs": metas}, blobs


# ----------------------------------------------------------------------------------------------
# the binary container


def pack(header: dict, blobs: dict[str, bytes], *, magic: bytes = RESULT_MAGIC) -> bytes:
    """``magic | u32 len | JSON header (with "blobs" offsets) | blobs``."""
    table, offset = {}, 0
    for name, blob in blobs.items():
        table[name] = {"offset": offset, "length": len(blob)}
        offset += len(blob)
    head = orjson.dumps({**header, "blobs": table}, option=orjson.OPT_SERIALIZE_NUMPY)
    return b"".join([magic, struct.pack("<I", len(head)), head, *blobs.values()])


def unpack(data: bytes, *, magic: bytes | tuple[bytes, ...] = (RESULT_MAGIC, FRAME_MAGIC)) -> tuple[dict, dict[str, bytes]]:
    """Inverse of :func:`pack`; every length and offset is checked."""
    magics = (magic,) if isinstance(magic, bytes) else magic
    mv = memoryview(data)
    if len(mv) < 8 or bytes(mv[:4]) not in magics:
        raise CodecError(f"message does not start with {' or '.join(m.decode() for m in magics)}", code="bad_frame")
    (n,) = struct.unpack_from("<I", mv, 4)
    if n > MAX_HEADER_BYTES or 8 + n > len(mv):
        raise CodecError(f"header length {n} does not fit in a {len(mv)}-byte message", code="bad_frame")
    try:
        header = orjson.loads(mv[8:8 + n])
    except orjson.JSONDecodeError as exc:
        raise CodecError(f"header is not JSON: {exc}", code="bad_frame") from exc
    if not isinstance(header, dict):
        raise CodecError("header must be a JSON object", code="bad_frame")
    table = header.pop("blobs", {}) or {}
    if not isinstance(table, dict):
        raise CodecError("header 'blobs' must be an object", code="bad_frame")
    body = mv[8 + n:]
    blobs: dict[str, bytes] = {}
    for name, loc in table.items():
        try:
            o, ln = int(loc["offset"]), int(loc["length"])
        except Exception as exc:
            raise CodecError(f"blob {name!r} needs integer offset and length", code="bad_frame") from exc
        if o < 0 or ln < 0 or o + ln > len(body):
            raise CodecError(f"blob {name!r} ({o}+{ln}) lies outside the {len(body)}-byte body", code="bad_frame")
        blobs[name] = bytes(body[o:o + ln])
    return header, blobs


def decode_outputs(header: dict, blobs: dict[str, bytes]) -> dict[str, np.ndarray]:
    """All arrays of an unpacked result message."""
    return {name: decode_output(name, meta, blobs[name]) for name, meta in (header.get("outputs") or {}).items()}
