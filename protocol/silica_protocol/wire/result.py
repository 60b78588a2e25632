"""The result document: one frame's answer, one layout for HTTP (JSON, msgpack, binary) and WebSocket
results, and the media types of its kinds (declared here once: the service's ``Accept`` negotiation, its
OpenAPI document and ``/v1/info``, and the SDK's ``Accept`` header read :data:`MEDIA_TYPES`)."""

from __future__ import annotations

import msgpack
import numpy as np
import orjson

from silica_protocol.errors import CodecError, InputError
from silica_protocol.wire.container import RESULT_MAGIC, pack, unpack
from silica_protocol.wire.outputs import decode_output, output_from_json, output_to_json

#: the kinds of answer and their media types: the one declaration
MEDIA_TYPES = {"json": "application/json", "binary": "application/x-silica", "msgpack": "application/msgpack"}
#: other names of the same kinds a client may send in ``Accept``
MEDIA_TYPE_ALIASES = {"application/x-msgpack": "msgpack", "application/vnd.msgpack": "msgpack"}


def encode_result(doc: dict, metas: dict[str, dict], blobs: dict[str, bytes], kind: str = "binary") -> bytes:
    """The response document as bytes: ``doc`` (every field but ``outputs``) plus each output's metadata
    and blob, as JSON (``data`` in base64; rle as its counts string), msgpack (``data`` raw) or the
    binary container (metadata in the header, blobs after it). HTTP and WebSocket results share it."""
    if kind == "json":
        return orjson.dumps({**doc, "outputs": {n: output_to_json(metas[n], blobs[n]) for n in metas}},
                            option=orjson.OPT_SERIALIZE_NUMPY)
    if kind == "msgpack":
        return msgpack.packb({**doc, "outputs": {n: {**metas[n], "data": blobs[n]} for n in metas}},
                             use_bin_type=True)
    if kind == "binary":
        return pack({**doc, "outputs": metas}, blobs)
    raise InputError(f"response kind must be one of {', '.join(MEDIA_TYPES)}, got {kind!r}")


def decode_result(body: bytes, kind: str = "binary") -> tuple[dict, dict[str, bytes]]:
    """Inverse of :func:`encode_result`: ``(document with outputs' metadata only, blobs by name)``."""
    if kind == "binary":
        return unpack(body, magic=RESULT_MAGIC)
    if kind == "json":
        doc = orjson.loads(body)
    elif kind == "msgpack":
        doc = msgpack.unpackb(body, raw=False)
    else:
        raise InputError(f"response kind must be one of {', '.join(MEDIA_TYPES)}, got {kind!r}")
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




def decode_outputs(header: dict, blobs: dict[str, bytes]) -> dict[str, np.ndarray]:
    """All arrays of an unpacked result message."""
    return {name: decode_output(name, meta, blobs[name]) for name, meta in (header.get("outputs") or {}).items()}
