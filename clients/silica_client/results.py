"""Typed results: what ``predict`` returns and what a stream yields, with decoded numpy arrays.

Decoded arrays (``silica_protocol.wire``): ``mask`` bool ``[H, W]``; ``glass_prob`` and ``disparity``
float32 ``[H, W]`` in [0, 1]; ``aligned_depth`` and ``fused_depth`` float32 ``[H, W]`` metres with NaN
invalid; ``points`` float32 ``[N, 3]`` metres in the camera optical frame.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from silica_protocol import wire
from silica_protocol.maths.geometry import Alignment


def _f(v: Any) -> float:
    return float("nan") if v is None else float(v)


@dataclass(frozen=True)
class Timings:
    """Milliseconds. Server-side stages as the service reports them, plus the client's own view:
    ``round_trip`` (request sent to response read, last attempt) and ``client_decode``."""

    decode: float = math.nan
    queue: float = math.nan
    compute: float = math.nan
    postprocess: float = math.nan
    encode: float = math.nan
    total: float = math.nan
    round_trip: float = math.nan
    client_decode: float = math.nan
    server: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: Optional[dict], *, round_trip: float = math.nan, client_decode: float = math.nan) -> "Timings":
        d = dict(d or {})
        return cls(*(_f(d.get(k)) for k in ("decode", "queue", "compute", "postprocess", "encode", "total")),
                   round_trip=round_trip, client_decode=client_decode, server=d)


@dataclass(frozen=True)
class FrameInfo:
    """The caller's frame identity, echoed untouched by the service."""

    frame_id: Optional[str] = None
    seq: Optional[int] = None
    stamp: Optional[float] = None

    @classmethod
    def from_dict(cls, d: Optional[dict]) -> "FrameInfo":
        d = d or {}
        seq = d.get("seq")
        stamp = d.get("stamp")
        return cls(d.get("frame_id"), None if seq is None else int(seq), None if stamp is None else float(stamp))


@dataclass
class PredictResult:
    """One frame's outputs, decoded.

    Attributes:
        outputs: every returned output by name (the attributes below are shortcuts, None if absent).
        alignment: the depth fit, None when no depth was sent.
        timings: server stages and client round trip, ms.
        meta: per-output metadata as sent (encoding, dtype, shape, units).
        header: the whole response document without the array data, as sent.
        document: the same, typed (:class:`silica_protocol.wire.ResultDocument`, whose fields say what each
            holds; an edge-fused result's is an :class:`~silica_protocol.wire.EdgeResult`).
        format: ``"binary"``, ``"json"`` or ``"msgpack"``; ``nbytes``: response body size; ``attempts``: tries made.
    """

    request_id: Optional[str]
    model: Optional[str]
    height: Optional[int]
    width: Optional[int]
    outputs: dict[str, np.ndarray]
    alignment: Optional[Alignment]
    glass_fraction: Optional[float]
    timings: Timings
    frame: FrameInfo
    meta: dict[str, dict]
    header: dict
    format: str = "binary"
    nbytes: int = 0
    attempts: int = 1
    document: Optional[wire.ResultDocument] = None

    def _get(self, name: str) -> Optional[np.ndarray]:
        return self.outputs.get(name)

    mask = property(lambda self: self._get("mask"), doc="bool [H, W]")
    glass_prob = property(lambda self: self._get("glass_prob"), doc="float32 [H, W] in [0, 1]")
    disparity = property(lambda self: self._get("disparity"), doc="float32 [H, W] in [0, 1], affine-invariant")
    depth_map = property(lambda self: self._get("depth_map"),
                         doc="float32 [H, W] in [0, 1], the depth head's map as predicted (see depth_kind)")
    depth_kind = property(lambda self: self.document.depth_kind if self.document else "disparity",
                          doc="'disparity' or 'depth': what the model's depth map holds")
    fusion = property(lambda self: self.header.get("fusion"),
                      doc="{'mode', 'kept', 'replaced', 'filled', 'invalidated'}: what fusion did to the pixels "
                          "(None without depth)")
    aligned_depth = property(lambda self: self._get("aligned_depth"), doc="float32 [H, W] m, NaN invalid")
    fused_depth = property(lambda self: self._get("fused_depth"), doc="float32 [H, W] m, NaN invalid")
    points = property(lambda self: self._get("points"), doc="float32 [N, 3] m, camera optical frame")

    @classmethod
    def from_document(cls, header: dict, blobs: dict[str, bytes], *, fmt: str, nbytes: int = 0,
                      attempts: int = 1, round_trip_ms: float = math.nan) -> "PredictResult":
        """A received document (``header``, its outputs' metadata; typed by
        :meth:`silica_protocol.wire.ResultDocument.parse`) and its blobs, decoded."""
        t0 = time.perf_counter()
        doc = wire.ResultDocument.parse(header)
        outputs = {}
        meta = {}
        for name, m in (header.get("outputs") or {}).items():
            meta[name] = {k: v for k, v in m.items() if k != "data"}
            outputs[name] = _as_documented(name, wire.decode_output(name, m, blobs[name]))
        decode_ms = (time.perf_counter() - t0) * 1000.0
        head = {k: v for k, v in header.items() if k != "outputs"}
        head["outputs"] = meta
        return cls(
            request_id=doc.request_id, model=doc.model, height=doc.image.height, width=doc.image.width,
            outputs=outputs, alignment=Alignment.from_dict(doc.alignment.model_dump() if doc.alignment else None),
            glass_fraction=doc.glass_fraction,
            timings=Timings.from_dict(header.get("timings_ms"), round_trip=round_trip_ms, client_decode=decode_ms),
            frame=FrameInfo(doc.frame.frame_id, doc.frame.seq, doc.frame.stamp), meta=meta, header=head, format=fmt,
            nbytes=nbytes, attempts=attempts, document=doc)

    @classmethod
    def from_body(cls, body: bytes, fmt: str = "binary", **kw) -> "PredictResult":
        """A response body in one of the service's formats (``wire.decode_result``: one layout for all)."""
        header, blobs = wire.decode_result(body, fmt)
        return cls.from_document(header, blobs, fmt=fmt, nbytes=len(body), **kw)

    @classmethod
    def from_binary(cls, body: bytes, **kw) -> "PredictResult":
        return cls.from_body(body, "binary", **kw)

    @classmethod
    def from_msgpack(cls, body: bytes, **kw) -> "PredictResult":
        return cls.from_body(body, "msgpack", **kw)

    @classmethod
    def from_json(cls, body: bytes, **kw) -> "PredictResult":
        return cls.from_body(body, "json", **kw)


def _as_documented(name: str, arr: np.ndarray) -> np.ndarray:
    """Make the decoded dtype exactly what the docs promise, whatever the encoding."""
    if name == "mask":
        return np.asarray(arr, dtype=bool)
    arr = np.asarray(arr, dtype=np.float32)
    if name == "points":
        return arr.reshape(-1, 3)
    return arr


@dataclass
class StreamEvent:
    """One message of a stream: a ``result`` (with :attr:`result`) or a status.

    ``kind`` is ``"result"``, ``"superseded"`` (a newer frame of this stream replaced it before
    compute), ``"expired"`` (its deadline passed before compute), ``"error"`` (the service refused the
    frame; :attr:`error` says why), ``"dropped"`` (never sent: a newer frame was queued on this client
    before the link could take it) or ``"lost"`` (sent, but the connection dropped before a reply).
    ``age`` is seconds from the frame's capture ``stamp`` to the moment the event was received. ``mode`` is
    the uplink rung the frame travelled in (``full``, ``lean_depth``, ``model_image`` or ``edge_fusion``:
    :mod:`silica_client.uplink`), None for a frame never sent.
    """

    kind: str
    seq: Optional[int]
    frame_id: Optional[str]
    stamp: Optional[float]
    received_at: float
    result: Optional[PredictResult] = None
    error: Optional[dict] = None
    mode: Optional[str] = None

    @property
    def age(self) -> Optional[float]:
        return None if self.stamp is None else self.received_at - self.stamp

    @property
    def ok(self) -> bool:
        return self.kind == "result"
