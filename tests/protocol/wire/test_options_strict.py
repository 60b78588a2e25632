"""How numbers are read (issue 26): plain ASCII numbers from text, JSON numbers from JSON, never a boolean,
for every numeric field, with the field's own error code."""

from __future__ import annotations

import numpy as np
import pytest

from silica_protocol.errors import InputError
from silica_protocol.wire.options import ERROR_CODES, FrameMeta, PredictFields, StreamConfig

NUMBERS = {"depth_scale": 1000, "timeout_ms": 500, "seq": 7, "stamp": 1.5, "mask_threshold": 0.5}
CONFIG_NUMBERS = {"depth_scale": 1000, "deadline_ms": 500, "mask_threshold": 0.5}


def code(model, data, **kw) -> str:
    with pytest.raises(InputError) as e:
        model.parse(data, **kw)
    return e.value.code


@pytest.mark.parametrize("name", sorted(NUMBERS))
@pytest.mark.parametrize("text", ["\u0661\u0660", "\uff11\uff10", "\u0967\u0966", "1\u00a0"])
def test_text_numbers_are_ascii(name, text):
    assert code(PredictFields, {name: text}) == ERROR_CODES.get(name, "bad_parameter")


@pytest.mark.parametrize("name", sorted(NUMBERS))
@pytest.mark.parametrize("json", [False, True])
def test_a_boolean_is_never_a_number(name, json):
    model = PredictFields if not json else (FrameMeta if name in ("seq", "stamp") else StreamConfig)
    if model is StreamConfig and name not in CONFIG_NUMBERS:
        return
    assert code(model, {name: True}, json=json) == ERROR_CODES.get(name, "bad_parameter")


@pytest.mark.parametrize("name", sorted(CONFIG_NUMBERS))
def test_json_numbers_are_json_numbers(name):
    assert code(StreamConfig, {name: str(CONFIG_NUMBERS[name])}, json=True) == ERROR_CODES.get(name, "bad_parameter")
    assert getattr(StreamConfig.parse({name: CONFIG_NUMBERS[name]}, json=True), name) == CONFIG_NUMBERS[name]


@pytest.mark.parametrize("tags", [{"seq": "7"}, {"stamp": "1.5"}, {"seq": 1.0}, {"frame_id": 5}])
def test_frame_tags_from_json_are_their_json_types(tags):
    assert code(FrameMeta, tags, json=True) == "bad_parameter"
    if "frame_id" not in tags and tags != {"seq": 1.0}:
        FrameMeta.parse(tags)  # as text (a form field), the same value is fine


def test_intrinsics_are_four_numbers_as_json_or_text_or_numpy():
    for bad in ([True, 1, 1, 1], ["500", "500", "32", "24"], [None, 1, 1, 1]):
        assert code(StreamConfig, {"intrinsics": bad}, json=True) == "bad_intrinsics"
    assert StreamConfig.parse({"intrinsics": "500,500,32,24"}, json=True).intrinsics == (500.0, 500.0, 32.0, 24.0)
    k = np.array([500, 500, 32, 24], np.float32)
    assert PredictFields.parse({"intrinsics": tuple(k)}).intrinsics == (500.0, 500.0, 32.0, 24.0)
    assert StreamConfig.parse({"intrinsics": list(k.astype(np.int64))}).intrinsics == (500.0, 500.0, 32.0, 24.0)
    assert code(PredictFields, {"intrinsics": "\uff15\uff10\uff10,500,32,24"}) == "bad_intrinsics"
    assert code(PredictFields, {"intrinsics": "1e-308,1e-308,32,24"}) == "bad_intrinsics"


def test_plain_ascii_text_still_reads():
    f = PredictFields.parse({"depth_scale": " 1000 ", "timeout_ms": "1e3", "seq": "-3", "stamp": ".5",
                             "intrinsics": "921, 921.5 ,642,359"})
    assert (f.depth_scale, f.timeout_ms, f.seq, f.stamp, f.intrinsics) == (1000.0, 1000.0, -3, 0.5,
                                                                          (921.0, 921.5, 642.0, 359.0))
