"""The binary container (``application/x-silica``): what binary HTTP responses, WebSocket replies and
WebSocket frames are made of::

    bytes 0..3   magic: b"SLC1" (results) or b"SLF1" (frames sent to the service)
    bytes 4..7   uint32 little-endian N: length of the JSON header
    bytes 8..8+N UTF-8 JSON header; header["blobs"][name] = {"offset": o, "length": n}
    then         the blobs, concatenated; blob `name` is payload[8+N+o : 8+N+o+n]

A C++ robot parses it with two reads and a JSON parser; nothing is base64-encoded.
"""

from __future__ import annotations

import struct

import orjson

from silica_protocol.errors import CodecError

RESULT_MAGIC = b"SLC1"
FRAME_MAGIC = b"SLF1"
MAX_HEADER_BYTES = 1 << 20


def pack(header: dict, blobs: dict[str, bytes], *, magic: bytes = RESULT_MAGIC) -> bytes:
    """``magic | u32 len | JSON header (with "blobs" offsets) | blobs``."""
    table, offset = {}, 0
    for name, blob in blobs.items():
        table[name] = {"offset": offset, "length": len(blob)}
        offset += len(blob)
    head = orjson.dumps({**header, "blobs": table}, option=orjson.OPT_SERIALIZE_NUMPY)
    return b"".join([magic, struct.pack("<I", len(head)), head, *blobs.values()])


def unpack(data: bytes, *, magic: bytes | tuple[bytes, ...] = (RESULT_MAGIC, FRAME_MAGIC)) -> tuple[dict, dict[str, bytes]]:
    """Inverse of :func:`pack`; every length and offset is checked: integers, inside the body, and no two blobs
    overlapping, so that the blobs copied out are at most the body (one range named a thousand times would
    be copied a thousand times)."""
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
    spans = []
    for name, loc in table.items():
        o, ln = (loc.get("offset"), loc.get("length")) if isinstance(loc, dict) else (None, None)
        if type(o) is not int or type(ln) is not int:  # (not a bool, a float or a string)
            raise CodecError(f"blob {str(name)[:64]!r} needs integer offset and length", code="bad_frame")
        if o < 0 or ln < 0 or o + ln > len(body):
            raise CodecError(f"blob {str(name)[:64]!r} ({o}+{ln}) lies outside the {len(body)}-byte body",
                             code="bad_frame")
        spans.append((o, o + ln, name))
    spans.sort(key=lambda span: span[:2])
    reach, last = 0, None  # the furthest end so far, and whose
    for start, end, name in spans:
        if start < reach:
            raise CodecError(f"blobs {str(last)[:64]!r} and {str(name)[:64]!r} overlap: each byte of the body "
                             "belongs to one blob at most", code="bad_frame")
        if end > reach:
            reach, last = end, name
    return header, {name: bytes(body[o:end]) for o, end, name in spans}
