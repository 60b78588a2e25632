"""The answers the real app gives are the typed result document (silica_protocol.wire.ResultDocument), and
the OpenAPI schema of POST /v1/predict is generated from it: a field the service starts sending without
declaring it fails here (the hand-written schema this replaced had drifted: `maps` was missing from it)."""

from __future__ import annotations

import re
from pathlib import Path

import jsonschema_rs
import orjson
import pytest

from silica_protocol import wire
from silica_protocol.wire.result import STREAM_ONLY, http_json_schema

DOCS = Path(__file__).resolve().parents[2] / "docs" / "api.md"

REQUESTS = {  # (fields, with depth): between them every field an answer can carry
    "default": ({}, False),
    "depth, points and fill": ({"outputs": "mask,fused_depth,points", "intrinsics": "100,100,80,60",
                                "fusion": "fill", "seq": "7", "frame_id": "f7", "stamp": "1.5"}, True),
    "maps at the model's size": ({"outputs": "glass_prob,depth_map", "resolution": "model"}, False),
    "every encoding option": ({"outputs": "mask,glass_prob,disparity,aligned_depth", "formats":
                               "mask:rle,glass_prob:png8,disparity:u16.zst,aligned_depth:png16"}, True),
}


@pytest.fixture(scope="module")
def schema(client):
    published = client.get("/openapi.json").json()
    return published["paths"]["/v1/predict"]["post"]["responses"]["200"]["content"]["application/json"]["schema"]


def test_the_published_schema_is_the_one_generated_from_the_document(schema):
    assert schema == http_json_schema()


@pytest.mark.parametrize("name", list(REQUESTS))
def test_every_answer_is_valid_against_the_published_schema(client, schema, small_jpeg, small_depth_png, name):
    fields, with_depth = REQUESTS[name]
    files = {"image": ("image.jpg", small_jpeg, "image/jpeg")}
    if with_depth:
        files["depth"] = ("depth.png", small_depth_png, "image/png")
    r = client.post("/v1/predict", files=files, data=fields)
    assert r.status_code == 200, r.text
    doc = orjson.loads(r.content)
    errors = [e.message for e in jsonschema_rs.validator_for(schema).iter_errors(doc)]
    assert not errors, errors
    assert ("maps" in doc) is (fields.get("resolution") == "model")
    # the binary answer's header is the same document, typed by the SDK's reading
    b = client.post("/v1/predict", files=files, data=fields, headers={"accept": wire.MEDIA_TYPES["binary"]})
    header, _ = wire.decode_result(b.content)
    typed = wire.ResultDocument.parse(header)
    assert typed.to_header().keys() == header.keys()
    assert {k: v for k, v in header.items() if k not in ("request_id", "timings_ms", "outputs")} == \
        {k: v for k, v in doc.items() if k not in ("request_id", "timings_ms", "outputs")}


def test_a_stream_result_is_the_same_document_with_the_streams_fields(client, small_jpeg):
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_text(orjson.dumps({"outputs": ["mask"]}).decode())
        assert orjson.loads(ws.receive_text())["type"] == "ready"
        ws.send_bytes(wire.pack({"seq": 1, "frame_id": "a", "stamp": 2.0}, {"image": small_jpeg},
                                magic=wire.FRAME_MAGIC))
        header, _ = wire.decode_result(ws.receive()["bytes"])
    assert set(header) <= set(wire.ResultDocument.model_fields), set(header) - set(wire.ResultDocument.model_fields)
    assert set(STREAM_ONLY) <= set(header) and "request_id" not in header
    assert wire.ResultDocument.parse(header).frame.frame_id == "a"


def test_every_field_of_the_document_is_in_the_contract():
    """docs/api.md's response section names each field the schema holds (and each of maps')."""
    text = DOCS.read_text()
    section = text[text.index("Response document"):text.index("### Errors")]
    schema = http_json_schema()
    maps = schema["properties"]["maps"]["anyOf"][0]["properties"]
    for name in [*schema["properties"], *maps]:
        assert re.search(rf'[`"]{name}[`"]', section), f"docs/api.md's response document does not name `{name}`"
