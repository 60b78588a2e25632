"""silica_protocol.wire.result: the typed result document, how the SDK reads one, and the HTTP schema made
from it (the answers of the real app are held to that schema in tests/app/test_result_document.py)."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from silica_protocol import wire
from silica_protocol.errors import CodecError
from silica_protocol.wire.result import SOMETIMES, STREAM_ONLY, http_json_schema

MASK_META = wire.encode_output("mask", np.zeros((2, 3), bool))[0]


def full(**over) -> dict:
    """The fields an HTTP answer always carries, at plausible values."""
    doc = {"request_id": "r1", "frame": {"frame_id": None, "seq": None, "stamp": None}, "model": "m",
           "image": {"height": 2, "width": 3}, "outputs": {"mask": MASK_META}, "alignment": None, "fusion": None,
           "glass_fraction": 0.0, "depth_kind": "disparity", "batch_size": 1,
           "timings_ms": {k: 1.0 for k in ("decode", "queue", "compute", "postprocess", "encode", "total")}}
    return {**doc, **over}


def test_the_service_cannot_build_a_document_with_a_field_the_declaration_lacks():
    wire.ResultDocument(**full())
    with pytest.raises(ValidationError, match="extra"):
        wire.ResultDocument(**full(), mapz={"size": [1, 1]})
    maps = {"size": [1, 1], "for_size": [2, 3], "resize": "bilinear", "mask_threshold": 0.5}
    wire.ResultDocument(**full(maps=maps))
    with pytest.raises(ValidationError, match="extra"):  # in a part too: a new maps field is declared first
        wire.ResultDocument(**full(maps={**maps, "clip": 0.001}))


def test_what_is_set_is_what_travels():
    """An HTTP answer has no stream fields and, at the input's resolution, no maps; the outputs' optional
    metadata (scale, size) only where its encoding has it."""
    header = wire.ResultDocument(**full()).to_header()
    assert list(header) == list(full()) and header["outputs"]["mask"] == MASK_META
    meta, _ = wire.encode_output("fused_depth", np.ones((2, 3), np.float32))
    got = wire.ResultDocument(**full(outputs={"fused_depth": meta})).to_header()["outputs"]["fused_depth"]
    assert got == meta and got["scale"] == 1000 and isinstance(got["scale"], int)


def test_the_sdk_reads_a_newer_services_document_and_an_older_streams_flat_tags():
    newer = {**full(), "brand_new": {"x": 1}, "image": {"height": 2, "width": 3, "depth": 1},
             "outputs": {"mask": {**MASK_META, "quality": 1}}, "timings_ms": {"gpu": 1.0, "total": 2.0}}
    doc = wire.ResultDocument.parse(newer)
    assert doc.image.height == 2 and not hasattr(doc, "brand_new") and doc.timings_ms.total == 2.0
    assert doc.outputs["mask"].encoding == "png1"
    flat = {k: v for k, v in full(type="result", seq=4, frame_id="f", stamp=2.5).items() if k != "frame"}
    assert wire.ResultDocument.parse(flat).frame.seq == 4 and wire.ResultDocument.parse(flat).frame.frame_id == "f"


@pytest.mark.parametrize("bad, where", [({"image": {"height": 0, "width": 3}}, "image.height"),
                                        ({"depth_kind": "colour"}, "depth_kind"),
                                        ({"maps": {"size": [1, 1]}}, "maps.for_size")])
def test_a_document_that_breaks_the_declaration_is_a_codec_error(bad, where):
    with pytest.raises(CodecError, match=f"^the result document's {where}"):
        wire.ResultDocument.parse(full(**bad))
    with pytest.raises(CodecError, match="must be an object"):
        wire.ResultDocument.parse([1])


def test_an_edge_result_says_so_and_carries_arrays_only():
    edge = wire.EdgeResult(**full(outputs={"mask": {"shape": [2, 3], "edge": True}}), edge_fusion=True)
    assert edge.to_header()["edge_fusion"] is True and edge.to_header()["outputs"] == {"mask": {"shape": [2, 3],
                                                                                                "edge": True}}
    with pytest.raises(ValidationError):
        wire.EdgeResult(**full(), edge_fusion=True)  # an encoded output is no edge output


def test_the_http_schema_is_the_document_minus_the_streams_fields():
    schema = http_json_schema()
    fields = [n for n in wire.ResultDocument.model_fields if n not in STREAM_ONLY]
    assert list(schema["properties"]) == fields
    assert schema["required"] == [n for n in fields if n not in SOMETIMES]
    assert schema["additionalProperties"] is False  # an undeclared field in an answer fails validation
    output = schema["properties"]["outputs"]["additionalProperties"]
    assert output["required"] == ["encoding", "dtype", "shape", "units", "data"] and not output["additionalProperties"]
    assert "$ref" not in str(schema) and "$defs" not in schema  # inlined: OpenAPI resolves refs from its root
    maps = schema["properties"]["maps"]["anyOf"][0]
    assert set(maps["properties"]) == {"size", "for_size", "resize", "mask_threshold", "fit_select", "alignment"}
    assert all(p.get("description") for p in schema["properties"].values() if "anyOf" not in p)


def test_media_types_are_declared_once():
    assert wire.MEDIA_TYPES == {"json": "application/json", "binary": "application/x-silica",
                                "msgpack": "application/msgpack"}
    assert set(wire.MEDIA_TYPE_ALIASES.values()) <= set(wire.MEDIA_TYPES)
