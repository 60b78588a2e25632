"""Request options are declared once (silica_protocol.wire.options): parsing, stable error codes, the form
fields the SDK sends, the OpenAPI schema the service publishes and the docs all come from it."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from silica_protocol.errors import InputError
from silica_protocol.wire.options import FrameFields, PredictFields, StreamConfig, text_field_schema

DOCS = Path(__file__).resolve().parents[3] / "docs" / "api.md"


def test_text_fields_parse_to_typed_values_and_back():
    f = PredictFields.parse({"outputs": "mask, fused_depth,mask", "formats": "mask:rle", "intrinsics": "921,921,642,359",
                             "depth_scale": "5000", "timeout_ms": "2500", "frame_id": "f7", "seq": "7", "stamp": "1.5"})
    assert f.outputs == ("mask", "fused_depth")  # duplicates dropped, order kept
    assert f.formats == {"mask": "rle"} and f.intrinsics == (921.0, 921.0, 642.0, 359.0)
    assert (f.depth_scale, f.timeout_ms, f.frame_id, f.seq, f.stamp) == (5000.0, 2500.0, "f7", 7, 1.5)
    assert PredictFields.parse(f.to_fields()) == f
    assert PredictFields.parse({}).to_fields() == {}
    assert f.with_deadline(30000, 60000).timeout_s == 2.5
    assert PredictFields.parse({}).with_deadline(30000, 60000).timeout_s == 30.0


@pytest.mark.parametrize("fields,code", [
    ({"outputs": "normals"}, "bad_outputs"),
    ({"formats": "mask:jpeg"}, "bad_format"),
    ({"formats": "mask"}, "bad_format"),
    ({"intrinsics": "1,2,3"}, "bad_intrinsics"),
    ({"depth_scale": "0"}, "bad_depth_scale"),
    ({"depth_scale": "nan"}, "bad_depth_scale"),
    ({"timeout_ms": "-5"}, "bad_timeout"),
    ({"timeout_ms": "inf"}, "bad_timeout"),
    ({"seq": "x"}, "bad_parameter"),
    ({"seq": str(2 ** 63)}, "bad_parameter"),  # outside int64: refused before any compute
    ({"stamp": "nan"}, "bad_parameter"),
    ({"frame_id": "x" * 257}, "bad_parameter"),
    ({"surprise": "1"}, "unknown_field"),
])
def test_a_bad_field_gets_its_stable_code(fields, code):
    with pytest.raises(InputError) as ei:
        PredictFields.parse(fields)
    assert ei.value.code == code


def test_the_deadline_bound_comes_from_the_settings():
    with pytest.raises(InputError, match=r"timeout_ms must lie in \(0, 60000\]") as ei:
        PredictFields.parse({"timeout_ms": "60001"}).with_deadline(30000, 60000).timeout_s
    assert ei.value.code == "bad_timeout"


def test_the_stream_config_shares_the_frame_fields():
    shared = set(FrameFields.model_fields)
    assert shared <= set(PredictFields.model_fields) and shared <= set(StreamConfig.model_fields)
    c = StreamConfig.parse({"type": "config", "outputs": ["mask"], "intrinsics": [1, 2, 3, 4], "deadline_ms": 500})
    assert c.to_message() == {"type": "config", "outputs": ["mask"], "intrinsics": [1.0, 2.0, 3.0, 4.0],
                              "deadline_ms": 500.0}
    for bad, code in (([1], "bad_config"), ({"type": "frame"}, "bad_config"), ({"timeout_ms": 5}, "bad_config"),
                      ({"deadline_ms": 0}, "bad_timeout")):
        with pytest.raises(InputError) as ei:
            StreamConfig.parse(bad)
        assert ei.value.code == code


def test_the_schema_is_what_the_parser_accepts():
    schema = text_field_schema(PredictFields)
    assert list(schema) == list(PredictFields.model_fields)
    assert schema["seq"] == {"type": "integer", "minimum": -(2 ** 63), "maximum": 2 ** 63 - 1,
                             "description": schema["seq"]["description"]}
    assert schema["timeout_ms"]["exclusiveMinimum"] == 0 and schema["depth_scale"]["default"] == 1000.0
    assert all(s["description"] for s in schema.values())


def test_every_option_is_documented():
    text = DOCS.read_text()
    for name in set(PredictFields.model_fields) | set(StreamConfig.model_fields) - {"type"}:
        assert re.search(rf"`{name}`", text), f"docs/api.md does not document `{name}`"


def test_the_route_publishes_the_declared_schema(small_pipeline):
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import Settings

    with TestClient(create_app(Settings(warmup=False), pipeline=small_pipeline)) as c:
        op = c.get("/openapi.json").json()["paths"]["/v1/predict"]["post"]
    form = op["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert form["additionalProperties"] is False and form["required"] == ["image"]
    published = {k: v for k, v in form["properties"].items() if k not in ("image", "depth")}
    declared = text_field_schema(PredictFields)
    assert set(published) == set(declared)
    for name, schema in declared.items():  # the declaration, plus what app/http/openapi.py adds (choices, patterns;
        # examples that make a request valid together)
        assert {k: published[name].get(k) for k in schema if k != "example"} == \
            {k: v for k, v in schema.items() if k != "example"}, name
    assert published["fusion"]["enum"] == ["replace", "fill"] and published["resolution"]["enum"] == ["input", "model"]
    assert {p["name"] for p in op["parameters"]} == set(PredictFields.model_fields)


@pytest.mark.parametrize("fields,code", [
    ({"intrinsics": "1_0,2,3,4"}, "bad_intrinsics"),  # float() reads "1_0" as 10
    ({"seq": "1_0"}, "bad_parameter"),
    ({"depth_scale": "1_000"}, "bad_depth_scale"),
    ({"timeout_ms": "1_000"}, "bad_timeout"),
    ({"outputs": "mask", "formats": "fused_depth:f32.zst"}, "bad_format"),  # a format for an output not asked for
    ({"formats": "mask:rle,mask:png1"}, "bad_format"),  # the same output twice: no silent last-wins
])
def test_what_used_to_pass_silently_is_refused(fields, code):
    with pytest.raises(InputError) as ei:
        PredictFields.parse(fields)
    assert ei.value.code == code


def test_names_with_underscores_are_still_names():
    f = PredictFields.parse({"outputs": "fused_depth", "formats": "fused_depth:f32.zst", "frame_id": "cam_0"})
    assert f.outputs == ("fused_depth",) and f.frame_id == "cam_0"


# ----------------------------------------------------------------------------------------------
# the rules between fields and what the options resolve to (one object for app, the stream and the SDK)


def test_the_rules_between_fields_and_against_the_model():
    from silica_protocol.wire import ModelOutputs

    depth_only = ModelOutputs.of(has_mask=False, depth_kind="depth")
    with pytest.raises(InputError, match="no glass head") as ei:
        PredictFields.parse({"outputs": "mask"}).check(depth_only)
    assert ei.value.code == "output_unavailable"
    for fields, code in (({"outputs": "points"}, "intrinsics_required"),
                         ({"resolution": "model"}, "bad_parameter"),
                         ({"outputs": "mask,fused_depth", "resolution": "model"}, "bad_parameter")):
        with pytest.raises(InputError) as ei:
            PredictFields.parse(fields).check()
        assert ei.value.code == code, fields
    with pytest.raises(InputError) as ei:
        PredictFields.parse({"outputs": "fused_depth"}).outputs_for(has_depth=False)
    assert ei.value.code == "depth_required"
    k = {"intrinsics": "1,1,0.5,0.5"}
    assert PredictFields.parse(k).outputs_for(True) == ("mask", "disparity", "fused_depth", "points")
    assert PredictFields.parse(k).outputs_for(True, depth_only) == ("depth_map", "fused_depth", "points")
    assert PredictFields.parse({}).outputs_for(False, depth_only) == ("depth_map",)


def test_the_stream_echo_is_every_frame_field_with_the_deadline_resolved():
    cfg = StreamConfig.parse({"outputs": ["mask"], "intrinsics": [1, 2, 0.5, 0.5]}).with_deadline(1000, 60000)
    echo = cfg.echo()
    assert set(echo) == set(FrameFields.model_fields) | {"deadline_ms"}
    assert echo["outputs"] == ["mask"] and echo["intrinsics"] == [1.0, 2.0, 0.5, 0.5] and echo["deadline_ms"] == 1000
    assert cfg.timeout_s == 1.0 and StreamConfig.parse({"deadline_ms": 250.0}).with_deadline(1, 1e6).timeout_s == 0.25
    with pytest.raises(ValueError, match="no deadline yet"):
        StreamConfig.parse({}).timeout_s


def test_numeric_fields_are_read_off_their_types():
    assert PredictFields.numeric() == {"seq", "stamp", "intrinsics", "depth_scale", "timeout_ms", "mask_threshold"}
    assert StreamConfig.numeric() == {"intrinsics", "depth_scale", "deadline_ms", "mask_threshold"}
