"""What a client tags a frame with (seq, frame_id, stamp) is validated before any compute, over HTTP
and WebSocket alike, so what is echoed can always be echoed (a seq outside int64 used to be computed
and then answered 500; over the WebSocket any JSON value came back as sent)."""

from __future__ import annotations

import struct

import orjson
import pytest

from silica_protocol import wire


def _model_calls(client) -> float:
    line = next(x for x in client.get("/metrics").text.splitlines() if x.startswith("silica_batch_size_count"))
    return float(line.split()[-1])


def _raw_frame(header_json: bytes, image: bytes) -> bytes:
    """A frame container built by hand, so that the header may hold what orjson would not write."""
    head = header_json[:-1] + b', "blobs": {"image": {"offset": 0, "length": %d}}}' % len(image)
    return wire.FRAME_MAGIC + struct.pack("<I", len(head)) + head + image


@pytest.mark.parametrize("field,value", [("seq", "18446744073709551616"), ("seq", "1.5"), ("stamp", "nan"),
                                         ("stamp", "-inf"), ("frame_id", "x" * 300)])
def test_http_refuses_what_cannot_be_echoed_before_computing(client, small_jpeg, field, value):
    before = _model_calls(client)
    r = client.post("/v1/predict", files={"image": ("a.jpg", small_jpeg, "image/jpeg")}, data={field: value})
    assert r.status_code == 422, r.text
    assert r.json()["error"]["code"] == "bad_parameter" and field in r.json()["error"]["message"]
    r = client.post(f"/v1/predict?{field}={value}", content=small_jpeg, headers={"content-type": "image/jpeg"})
    assert r.status_code == 422 and r.json()["error"]["code"] == "bad_parameter"
    assert _model_calls(client) == before  # refused before any compute


def test_http_echoes_int64_and_finite_values(client, small_jpeg):
    r = client.post("/v1/predict", files={"image": ("a.jpg", small_jpeg, "image/jpeg")},
                    data={"seq": str(2 ** 63 - 1), "stamp": "1765620000.125", "frame_id": "cam0/42"})
    assert r.status_code == 200, r.text
    assert _model_calls(client) >= 1
    assert r.json()["frame"] == {"frame_id": "cam0/42", "seq": 2 ** 63 - 1, "stamp": 1765620000.125}


@pytest.mark.parametrize("header", [b'{"seq": 18446744073709551616}', b'{"seq": {"a": 1}}', b'{"seq": [1]}',
                                    b'{"stamp": "soon"}', b'{"frame_id": 12}', b'{"seq": 1e30}'])
def test_stream_refuses_a_frame_whose_tags_cannot_be_echoed_and_keeps_the_session(client, small_jpeg, header):
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_text(orjson.dumps({"outputs": ["mask"]}).decode())
        assert orjson.loads(ws.receive_text())["type"] == "ready"
        ws.send_bytes(_raw_frame(header, small_jpeg))
        err = orjson.loads(ws.receive_text())
        assert err["type"] == "error" and err["error"]["code"] == "bad_frame" and err["seq"] is None
        ws.send_bytes(_raw_frame(b'{"seq": 5, "frame_id": "ok", "stamp": 2.5}', small_jpeg))  # the session goes on
        msg = ws.receive()
        head, _ = wire.unpack(msg["bytes"], magic=wire.RESULT_MAGIC)
        assert head["type"] == "result" and (head["seq"], head["frame_id"], head["stamp"]) == (5, "ok", 2.5)


def test_stream_messages_carry_the_frame_as_http_does(client, small_jpeg):
    r = client.post("/v1/predict", files={"image": ("a.jpg", small_jpeg, "image/jpeg")},
                    data={"seq": "3", "frame_id": "f3", "stamp": "3.5"})
    http_frame = r.json()["frame"]
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_text(orjson.dumps({"outputs": ["fused_depth"]}).decode())  # no depth sent: an error status
        assert orjson.loads(ws.receive_text())["type"] == "ready"
        ws.send_bytes(_raw_frame(b'{"seq": 3, "frame_id": "f3", "stamp": 3.5}', small_jpeg))
        status = orjson.loads(ws.receive_text())
        assert status["type"] == "error" and status["frame"] == http_frame
        assert (status["seq"], status["frame_id"], status["stamp"]) == (3, "f3", 3.5)  # v1 flat tags, deprecated
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_text(orjson.dumps({"outputs": ["mask"]}).decode())
        orjson.loads(ws.receive_text())
        ws.send_bytes(_raw_frame(b'{"seq": 3, "frame_id": "f3", "stamp": 3.5}', small_jpeg))
        head, _ = wire.decode_result(ws.receive()["bytes"])
        assert head["type"] == "result" and head["frame"] == http_frame
        assert set(head) - {"type", "seq", "frame_id", "stamp"} == set(r.json()) - {"request_id"}
