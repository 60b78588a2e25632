"""The result document: one frame's answer, one layout for HTTP (JSON, msgpack, binary) and WebSocket results.

:class:`ResultDocument` declares every field once, with its docs. The service builds one per frame
(``app.service``), edge fusion on the robot builds an :class:`EdgeResult` from the service's
(``silica_client.edge``), the SDK parses them (:meth:`ResultDocument.parse`, ``silica_client.results``), and
the OpenAPI response schema of ``POST /v1/predict`` is generated from it (:func:`http_json_schema`; the
tests fail when an answer carries a field the declaration lacks). The kinds of answer and their media types
are declared here too (:data:`MEDIA_TYPES`), for the service's ``Accept`` negotiation, its OpenAPI document
and ``/v1/info``, and the SDK's ``Accept`` header.

As bytes (:func:`encode_result`): JSON with each output's blob as base64 ``data`` (rle: its counts string),
msgpack with ``data`` raw, or the binary container (:mod:`.container`: the document is the header, the
blobs follow).
"""

from __future__ import annotations

import copy
import typing
from typing import Any, Literal, Optional

import msgpack
import numpy as np
import orjson
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from silica_protocol.errors import CodecError, InputError
from silica_protocol.wire.container import RESULT_MAGIC, pack, unpack
from silica_protocol.wire.options import FrameMeta
from silica_protocol.wire.outputs import decode_output, output_from_json, output_to_json

#: the kinds of answer and their media types: the one declaration
MEDIA_TYPES = {"json": "application/json", "binary": "application/x-silica", "msgpack": "application/msgpack"}
#: other names of the same kinds a client may send in ``Accept``
MEDIA_TYPE_ALIASES = {"application/x-msgpack": "msgpack", "application/vnd.msgpack": "msgpack"}


class _Part(BaseModel):
    # built with a field the declaration lacks, any part raises: the service cannot grow one unseen;
    # ResultDocument.parse leaves a newer service's fields aside before it validates (the SDK's side)
    model_config = ConfigDict(extra="forbid", frozen=True)


def _known(data: Any, model: type[BaseModel]) -> Any:
    """``data`` without the keys ``model`` (and the parts inside it) does not declare."""
    if not isinstance(data, dict):
        return data
    out = {}
    for name, value in data.items():
        field = model.model_fields.get(name)
        if field is None:
            continue
        if typing.get_origin(field.annotation) is dict:  # outputs: name -> part
            item = typing.get_args(field.annotation)[1]
            if isinstance(value, dict) and isinstance(item, type) and issubclass(item, BaseModel):
                value = {k: _known(v, item) for k, v in value.items()}
        else:  # a part, or an optional one
            kinds = [a for a in (typing.get_args(field.annotation) or (field.annotation,)) if a is not type(None)]
            part = next((k for k in kinds if isinstance(k, type) and issubclass(k, BaseModel)), None)
            if part is not None:
                value = _known(value, part)
        out[name] = value
    return out


class ImageSize(_Part):
    """The size every full-size output is at: the image's, or the depth's when the image was sent downsized."""

    height: int = Field(ge=1)
    width: int = Field(ge=1)


class OutputMeta(_Part):
    """One output's metadata (:func:`silica_protocol.wire.outputs.encode_output`); its bytes travel beside
    it: a blob of the binary container, ``data`` in JSON (base64; rle: the counts string), raw ``data`` in
    msgpack."""

    encoding: str = Field(description="one of the output's encodings (silica_protocol.wire.OUTPUTS)")
    dtype: str = Field(description="dtype of the encoded values (`bool` for masks)")
    shape: list[int] = Field(description="the decoded array's shape: [H, W], or [N, 3] for points")
    units: Optional[str] = Field(description="`probability`, `relative`, `m`, `mm` (integer depth), or null (masks)")
    scale: Optional[int] = Field(None, description="integer encodings: units per metre (depth, 1000) or the "
                                 "value of 1.0 (maps: 255, 65535, 4095)")
    size: Optional[list[int]] = Field(None, description="rle only: [H, W]")


class AlignmentDoc(_Part):
    """The fit of the model's map to the sensor (paper III-C); null without depth."""

    ok: bool = Field(description="false when the fit was refused (then `reason`, and null numbers)")
    scale: Optional[float] = Field(description="s of `s * d + t`")
    shift: Optional[float] = Field(description="t of `s * d + t`")
    residual_rms: Optional[float] = Field(description="in the fit's units: 1/m (disparity) or m (depth)")
    points_used: int = Field(ge=0, description="valid background pixels the fit used")
    reason: Optional[str] = Field(description="why the fit was refused")
    space: Literal["disparity", "depth"] = Field(description="the model's space the fit was made in")


class FusionDoc(_Part):
    """What fusion did to the pixels, counted against the sensor's readings; null without depth."""

    mode: Literal["replace", "fill"] = Field(description="the request's `fusion` (`fill` for a model without a mask)")
    kept: int = Field(ge=0, description="the sensor's reading kept")
    replaced: int = Field(ge=0, description="a reading replaced by model depth (inside the mask)")
    filled: int = Field(ge=0, description="model depth where the sensor had none")
    invalidated: int = Field(ge=0, description="a reading dropped (replace with a refused fit)")


class StageTimings(_Part):
    """Milliseconds per stage of the frame's path; ``compute`` is its whole batch's model time."""

    decode: Optional[float] = Field(None, description="image and depth decoding and validation")
    queue: Optional[float] = Field(None, description="waiting for the model")
    compute: Optional[float] = Field(None, description="the model call of the frame's batch")
    postprocess: Optional[float] = Field(None, description="unpad, resize, alignment, fusion, back-projection")
    encode: Optional[float] = Field(None, description="the output codecs (the document's own serialisation "
                                    "comes after)")
    total: Optional[float] = Field(None, description="arrival to encoded")


class MapsDoc(_Part):
    """``resolution=model`` only: how to bring the maps to the image's size, as the service would have
    (``silica_protocol.maths.resize.enlarge(map, for_size, resize)``, then ``glass_prob > mask_threshold``)."""

    size: list[int] = Field(description="[h, w]: the maps' size (the model's processing size, unpadded)")
    for_size: list[int] = Field(description="[H, W]: the size the `input` answer's maps are at")
    resize: Literal["bilinear", "nearest-exact"] = Field(description="how the service enlarges them")
    mask_threshold: float = Field(gt=0, lt=1, description="the threshold the mask was (or is to be) cut at: "
                                  "the request's `mask_threshold`, else the checkpoint's")
    fit_select: Literal["valid", "release"] = Field(
        "valid", description="which pixels the service's fit would use (the checkpoint's: `release` for the paper's "
        "release: sensor > 1e-3 m and prediction > 1e-3); edge fusion fits the same pixels")
    alignment: Literal["checked", "release"] = Field(
        "checked", description="the rule the service's fit would follow (the request's `alignment`); edge fusion "
        "follows it too")


class ResultDocument(_Part):
    """One frame's answer. HTTP answers carry ``request_id``; stream results carry ``type: "result"`` and
    repeat the frame's tags flat (deprecated: read ``frame``). Every other field is in every answer but
    ``maps`` (``resolution=model`` only).

    Built with an unknown field, here or in any part, it raises (the service cannot grow a field this
    declaration lacks); :meth:`parse` leaves a newer service's fields aside."""

    request_id: Optional[str] = Field(None, description="HTTP: the request's id (X-Request-ID)")
    type: Optional[Literal["result"]] = Field(None, description="stream results: always `result`")
    frame: FrameMeta = Field(default_factory=FrameMeta, description="the caller's frame tags, echoed untouched "
                             "(null where not sent)")
    model: str = Field(description="the model's name (/v1/info)")
    image: ImageSize
    outputs: dict[str, OutputMeta] = Field(description="every output asked for, by name")
    alignment: Optional[AlignmentDoc] = None
    fusion: Optional[FusionDoc] = None
    glass_fraction: Optional[float] = Field(None, ge=0, le=1, description="share of the mask that is glass "
                                            "(null for a model without a glass head)")
    depth_kind: Literal["disparity", "depth"] = Field("disparity", description="what the model's depth map holds")
    batch_size: Optional[int] = Field(None, ge=1, description="frames that shared the model call")
    timings_ms: StageTimings = Field(default_factory=StageTimings)
    maps: Optional[MapsDoc] = None
    seq: Optional[int] = Field(None, description="stream results: `frame.seq` (deprecated)")
    frame_id: Optional[str] = Field(None, description="stream results: `frame.frame_id` (deprecated)")
    stamp: Optional[float] = Field(None, description="stream results: `frame.stamp` (deprecated)")

    @classmethod
    def parse(cls, header: dict) -> "ResultDocument":
        """A received document (the SDK's side): fields a newer service adds are left aside, and a stream
        result of a service that only tagged it flat gets its ``frame`` from the flat tags. A document
        that breaks the declaration raises :class:`~silica_protocol.errors.CodecError`."""
        if not isinstance(header, dict):
            raise CodecError("a result document must be an object")
        known = _known(header, cls)
        if not isinstance(known.get("frame"), dict):
            known["frame"] = {k: header.get(k) for k in FrameMeta.model_fields}
        try:
            return cls.model_validate(known)
        except ValidationError as exc:
            e = exc.errors()[0]
            where = ".".join(str(p) for p in e.get("loc", ()))
            raise CodecError(f"the result document's {where or 'fields'}: {e['msg']}") from exc

    def to_header(self) -> dict:
        """The document as the wire carries it: the fields that were set (an HTTP answer has no ``type``,
        a frame at the input's resolution no ``maps``), null for NaN."""
        return self.model_dump(exclude_unset=True)


class EdgeOutput(_Part):
    """An output computed on the robot (edge fusion): an array, never encoded."""

    shape: list[int]
    edge: Literal[True]


class EdgeResult(ResultDocument):
    """The full-size answer edge fusion makes on the robot from the service's maps (``silica_client.edge``):
    the service's document with the robot's image size, outputs, alignment, fusion and glass fraction."""

    outputs: dict[str, EdgeOutput]
    edge_fusion: Literal[True]


# ----------------------------------------------------------------------------------------------
# as bytes


def _kind(kind: str) -> str:
    if kind not in MEDIA_TYPES:
        raise InputError(f"response kind must be one of {', '.join(MEDIA_TYPES)}, got {kind!r}")
    return kind


def encode_result(doc: ResultDocument, blobs: dict[str, bytes], kind: str = "binary") -> bytes:
    """The answer as bytes: the document (its ``outputs`` the metadata) and each output's blob, as JSON
    (``data`` in base64; rle as its counts string), msgpack (``data`` raw) or the binary container
    (metadata in the header, blobs after it). HTTP and WebSocket results share it."""
    header = doc.to_header()
    if _kind(kind) == "json":
        header["outputs"] = {n: output_to_json(m, blobs[n]) for n, m in header["outputs"].items()}
        return orjson.dumps(header, option=orjson.OPT_SERIALIZE_NUMPY)
    if kind == "msgpack":
        header["outputs"] = {n: {**m, "data": blobs[n]} for n, m in header["outputs"].items()}
        return msgpack.packb(header, use_bin_type=True)
    return pack(header, {n: blobs[n] for n in header["outputs"]})


def decode_result(body: bytes, kind: str = "binary") -> tuple[dict, dict[str, bytes]]:
    """Inverse of :func:`encode_result`: ``(the document as sent, its outputs' metadata without data; the
    blobs by name)``. :meth:`ResultDocument.parse` types the document."""
    if _kind(kind) == "binary":
        return unpack(body, magic=RESULT_MAGIC)
    if kind == "json":
        doc = orjson.loads(body)
    else:
        doc = msgpack.unpackb(body, raw=False)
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


# ----------------------------------------------------------------------------------------------
# the OpenAPI response schema

#: fields of the document a ``POST /v1/predict`` answer never carries (the stream's)
STREAM_ONLY = ("type", "seq", "frame_id", "stamp")
#: fields an HTTP answer carries only sometimes
SOMETIMES = ("maps",)


def _inline(schema: dict, defs: dict) -> Any:
    """The schema with every ``$ref`` to its ``$defs`` replaced by the definition (OpenAPI documents
    resolve ``#/$defs/...`` against their own root, where there are none)."""
    if isinstance(schema, dict):
        if "$ref" in schema:
            return _inline(defs[schema["$ref"].rsplit("/", 1)[-1]], defs)
        return {k: _inline(v, defs) for k, v in schema.items() if k != "$defs"}
    if isinstance(schema, list):
        return [_inline(v, defs) for v in schema]
    return schema


def _closed(schema: Any) -> Any:
    """Every object with declared properties admits no others: an answer with a field the declaration
    lacks fails validation (the drift the hand-written schema had: ``maps`` was missing from it)."""
    if isinstance(schema, dict):
        out = {k: _closed(v) for k, v in schema.items()}
        if out.get("type") == "object" and "properties" in out:
            out["additionalProperties"] = False
        return out
    if isinstance(schema, list):
        return [_closed(v) for v in schema]
    return schema


def http_json_schema() -> dict:
    """The JSON answer of ``POST /v1/predict``, generated from :class:`ResultDocument`: the stream's
    fields left out, every other field required but ``maps``, each output with its base64 ``data``."""
    raw = ResultDocument.model_json_schema(mode="serialization")
    schema = _inline(raw, raw.get("$defs", {}))
    for name in STREAM_ONLY:
        schema["properties"].pop(name)
    schema["required"] = [n for n in schema["properties"] if n not in SOMETIMES]
    output = copy.deepcopy(schema["properties"]["outputs"]["additionalProperties"])
    output["properties"]["data"] = {"type": "string", "description": "the blob: base64 (rle: the counts string)"}
    output["required"] = ["encoding", "dtype", "shape", "units", "data"]
    schema["properties"]["outputs"]["additionalProperties"] = output
    schema["properties"]["frame"]["required"] = list(FrameMeta.model_fields)
    return _closed(schema)
