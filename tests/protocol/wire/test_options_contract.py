"""What a client reads when an option is refused, and the exact text fields the SDK sends
(silica_protocol.wire.options): the messages name the field, say what was expected and echo the value; the
form fields round-trip whatever the number."""

from __future__ import annotations

import pytest

from silica_protocol.errors import InputError
from silica_protocol.maths.geometry import Intrinsics
from silica_protocol.wire.options import FrameMeta, PredictFields, StreamConfig, text_field_schema


def refused(model, fields) -> InputError:
    with pytest.raises(InputError) as ei:
        model.parse(fields)
    return ei.value


@pytest.mark.parametrize("fields,code,message", [
    ({"depth_scale": "abc"}, "bad_depth_scale", "depth_scale must be a number (units per metre), got 'abc'"),
    ({"depth_scale": "0"}, "bad_depth_scale", "depth_scale must be a positive number (units per metre), got '0'"),
    ({"depth_scale": "-inf"}, "bad_depth_scale",
     "depth_scale must be a positive number (units per metre), got '-inf'"),
    ({"depth_scale": [1]}, "bad_depth_scale", "depth_scale must be a number (units per metre), got [1]"),
    ({"timeout_ms": "soon"}, "bad_timeout", "timeout_ms must be a number (milliseconds), got 'soon'"),
    ({"timeout_ms": "0"}, "bad_timeout", "timeout_ms must be a positive number (milliseconds), got '0'"),
    ({"outputs": 5}, "bad_outputs", "outputs must be a comma list or a list"),
    ({"formats": 5}, "bad_format", "formats must be 'output:encoding,...' or an object"),
    ({"seq": "1_0"}, "bad_parameter", "seq: '1_0' is not a plain number (no '_' separators)"),
    ({"depth_scale": "1_000"}, "bad_depth_scale", "depth_scale: '1_000' is not a plain number (no '_' separators)"),
])
def test_refusals_say_what_was_wrong(fields, code, message):
    e = refused(PredictFields, fields)
    assert (e.code, str(e)) == (code, message)


def test_a_validation_error_names_the_field_and_echoes_the_value():
    e = refused(PredictFields, {"seq": "seven"})
    assert e.code == "bad_parameter" and str(e).startswith("seq: ") and str(e).endswith(" (got 'seven')")
    assert "integer" in str(e)
    e = refused(PredictFields, {"fusion": "blend"})
    assert e.code == "bad_parameter" and str(e).startswith("fusion: ") and str(e).endswith(" (got 'blend')")
    e = refused(FrameMeta, {"frame_id": "x" * 300})
    assert str(e).startswith("frame_id: ") and "256" in str(e)


def test_unknown_fields_are_listed_with_the_accepted_ones():
    e = refused(StreamConfig, {"outputs": "mask", "zoom": 2, "colour": 1})
    assert e.code == "bad_config"
    assert str(e) == "unknown fields ['colour', 'zoom']; accepted: " + ", ".join(StreamConfig.model_fields)
    assert "outputs, formats, intrinsics" in str(e)
    assert refused(PredictFields, {"zoom": 2}).code == "unknown_field"


def test_empty_values_mean_the_default():
    f = PredictFields.parse({"outputs": "", "formats": "", "intrinsics": "", "depth_scale": "", "timeout_ms": "",
                             "frame_id": None})
    assert (f.outputs, f.formats, f.intrinsics, f.depth_scale, f.timeout_ms, f.frame_id) == (None, {}, None, 1000.0,
                                                                                              None, None)
    assert f.intrinsics_obj() is None and f.with_deadline(1500, 60000).timeout_s == 1.5


def test_stream_config_refusals():
    for bad in ([], "config", 3):
        e = refused(StreamConfig, bad)
        assert (e.code, str(e)) == ("bad_config", "the first message must be a JSON object (the session config)")
    e = refused(StreamConfig, {"type": "frame"})
    assert (e.code, str(e)) == ("bad_config", "the first message must be the session config")
    e = refused(StreamConfig, {"deadline_ms": "x"})
    assert (e.code, str(e)) == ("bad_timeout", "deadline_ms must be a number (milliseconds), got 'x'")


def test_the_deadline_must_lie_in_range():
    f = PredictFields.parse({"timeout_ms": "0.5"})
    assert f.with_deadline(30000, 60000).timeout_s == 0.0005  # half a millisecond is a deadline too
    assert PredictFields.parse({"timeout_ms": "60000"}).with_deadline(30000, 60000).timeout_s == 60.0  # the maximum itself
    with pytest.raises(InputError) as ei:
        PredictFields.parse({"timeout_ms": "60000.5"}).with_deadline(30000, 60000).timeout_s
    assert (ei.value.code, str(ei.value)) == ("bad_timeout", "timeout_ms must lie in (0, 60000], got 60000.5")
    with pytest.raises(InputError, match=r"^deadline_ms must lie in \(0, 100\], got 101$"):
        StreamConfig.parse({"deadline_ms": 101}).with_deadline(50, 100).timeout_s


def test_intrinsics_as_an_object():
    f = PredictFields.parse({"intrinsics": "500,501,300.5,200"})
    assert f.intrinsics_obj() == Intrinsics(500.0, 501.0, 300.5, 200.0)
    assert PredictFields.parse({"intrinsics": Intrinsics(1, 2, 3, 4)}).intrinsics == (1.0, 2.0, 3.0, 4.0)


def test_form_fields_are_exact_text():
    f = PredictFields(outputs=("mask", "fused_depth"), formats={"mask": "rle", "fused_depth": "f32.zst"},
                      depth_scale=5000.0, timeout_ms=0.5, stamp=1e15, seq=-3, frame_id="a,b", fusion="fill",
                      intrinsics=(921.0, 921.5, 642.0, 359.0))
    assert f.to_fields() == {"outputs": "mask,fused_depth", "formats": "mask:rle,fused_depth:f32.zst",
                             "depth_scale": "5000", "timeout_ms": "0.5", "stamp": "1000000000000000.0", "seq": "-3",
                             "frame_id": "a,b", "fusion": "fill", "intrinsics": "921.0,921.5,642.0,359.0"}
    assert PredictFields(stamp=999999999999999.0).to_fields() == {"stamp": "999999999999999"}
    assert PredictFields(stamp=-2.0).to_fields() == {"stamp": "-2"}
    # a field set to None, or the stream's type, is not a form field; the others still are
    g = PredictFields(frame_id=None, seq=1, stamp=2.5, depth_scale=10.0, timeout_ms=7.0, fusion="fill",
                      outputs=("mask",), formats={}, intrinsics=None)
    assert g.to_fields() == {"seq": "1", "stamp": "2.5", "depth_scale": "10", "timeout_ms": "7", "fusion": "fill",
                             "outputs": "mask"}
    c = StreamConfig.parse({"type": "config", "outputs": ["mask"], "deadline_ms": 250, "fusion": "fill",
                            "depth_scale": 1000, "formats": {"mask": "rle"}})
    assert c.to_fields() == {"outputs": "mask", "deadline_ms": "250", "fusion": "fill", "depth_scale": "1000",
                             "formats": "mask:rle"}
    assert c.to_message() == {"type": "config", "outputs": ["mask"], "deadline_ms": 250.0, "fusion": "fill",
                              "depth_scale": 1000.0, "formats": {"mask": "rle"}}


def test_the_text_schema_of_every_field():
    stream = text_field_schema(StreamConfig)
    assert list(StreamConfig.model_fields).index("type") < len(StreamConfig.model_fields) - 1  # fields follow it
    assert list(stream) == [n for n in StreamConfig.model_fields if n != "type"]  # the fields after `type` too
    assert stream["deadline_ms"] == {"type": "number", "exclusiveMinimum": 0, "description": stream["deadline_ms"][
        "description"]} and stream["deadline_ms"]["description"]
    predict = text_field_schema(PredictFields)
    assert predict["frame_id"]["maxLength"] == 256 and predict["frame_id"]["type"] == "string"
    assert predict["seq"] == {"type": "integer", "minimum": -(2 ** 63), "maximum": 2 ** 63 - 1,
                              "description": predict["seq"]["description"]}
    assert predict["outputs"]["example"] == "mask,fused_depth" and "example" not in predict["seq"]
    assert predict["depth_scale"]["default"] == 1000.0 and predict["fusion"]["default"] == "replace"
