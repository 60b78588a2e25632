"""The wire contract word for word (protocol/silica_protocol/wire/__init__.py): each output's metadata in each encoding,
the default encodings, what a model can give, the JSON / msgpack / binary result documents, the PLY and
container parsers on malformed input, and the exact error each refusal carries. The round trips of every
(output, encoding) pair are tests/protocol/wire/test_wire.py."""

from __future__ import annotations

import base64
import io
import struct

import msgpack
import numpy as np
import orjson
import pytest

from silica_protocol import wire
from silica_protocol.errors import CodecError, InputError
from silica_protocol.maths.geometry import ply_bytes
from silica_protocol.wire import codecs

#: the metadata each encoding adds (besides encoding and shape), per the table in docs/api.md
EXTRA = {"png1": {"dtype": "bool"}, "rle": {"dtype": "bool"}, "u8.zst": {"dtype": "uint8"},
         "png8": {"dtype": "uint8", "scale": 255}, "f16.zst": {"dtype": "float16"}, "f32.zst": {"dtype": "float32"},
         "ply": {"dtype": "float32"}}
UNITS = {"mask": None, "glass_prob": "probability", "disparity": "relative", "depth_map": "relative",
         "aligned_depth": "m", "fused_depth": "m", "points": "m"}


def sample(output: str, rng) -> np.ndarray:
    if output == "mask":
        return rng.random((6, 8)) > 0.5
    if output == "points":
        return rng.normal(size=(5, 3)).astype(np.float32)
    if output in wire.METRIC_OUTPUTS:
        return rng.uniform(0.5, 5.0, (6, 8)).astype(np.float32)
    return rng.random((6, 8)).astype(np.float32)


def expected_meta(output: str, fmt: str, shape) -> dict:
    meta = {"encoding": fmt, "shape": list(shape), "units": UNITS[output]}
    if fmt in ("png16", "u16.zst", "jxl16") and output in wire.METRIC_OUTPUTS:
        meta.update(dtype="uint16", scale=1000, units="mm")  # integer millimetres
    elif fmt in ("u16.zst", "jxl16", "jxl12"):
        meta.update(dtype="uint16", scale=4095 if fmt == "jxl12" else 65535)  # a [0, 1] map as integers
    else:
        meta.update(EXTRA[fmt])
    if fmt == "rle":
        meta["size"] = list(shape)
    return meta


@pytest.mark.parametrize("output,fmt", [(o, f) for o, fs in wire.OUTPUTS.items() for f in fs])
def test_the_metadata_of_every_output_in_every_encoding(rng, output, fmt):
    a = sample(output, rng)
    meta, blob = wire.encode_output(output, a, fmt)
    assert meta == expected_meta(output, fmt, a.shape)
    back = wire.decode_output(output, meta, blob)
    assert back.shape == a.shape and back.dtype == (bool if output == "mask" else np.float32)
    if fmt in ("u8.zst", "f16.zst", "f32.zst", "u16.zst"):
        assert codecs.decode_npy(blob).dtype == np.dtype(meta["dtype"])  # the blob holds what the metadata says


def test_default_encodings_are_the_first_listed():
    for output, formats in wire.OUTPUTS.items():
        assert wire.default_format(output) == formats[0]
        assert wire.encode_output(output, sample(output, np.random.default_rng(0)))[0]["encoding"] == formats[0]
    assert len(wire.OUTPUTS["mask"]) > 1 and wire.default_format("mask") == "png1"


def test_integer_maps_are_clipped_to_their_range():
    m = np.array([[-0.5, 0.0, 0.25, 1.0, 1.5, np.nan]], np.float32)
    meta, blob = wire.encode_output("disparity", m, "u16.zst")
    q = codecs.decode_npy(blob)
    assert q.dtype == np.uint16 and q.tolist() == [[0, 0, 16384, 65535, 65535, 0]]
    np.testing.assert_allclose(wire.decode_output("disparity", meta, blob), [[0, 0, 16384 / 65535, 1, 1, 0]])
    # the scale travels with the blob: a sender's other scale is honoured, a missing one is the encoding's
    assert wire.decode_output("disparity", {**meta, "scale": 4}, blob)[0, 3] == 65535 / 4
    no_scale = {k: v for k, v in meta.items() if k != "scale"}
    assert wire.decode_output("disparity", no_scale, blob)[0, 3] == 1.0


def test_depth_units_honour_the_scale_sent():
    d = np.array([[1.0, 2.5]], np.float32)
    for fmt in ("png16", "u16.zst"):
        meta, blob = wire.encode_output("fused_depth", d, fmt)
        np.testing.assert_allclose(wire.decode_output("fused_depth", meta, blob), d)
        np.testing.assert_allclose(wire.decode_output("fused_depth", {**meta, "scale": 5000}, blob), d / 5, rtol=1e-6)
        np.testing.assert_allclose(wire.decode_output("fused_depth", {"encoding": fmt, "shape": [1, 2]}, blob), d)


def test_what_a_model_can_give():
    everything = tuple(wire.OUTPUTS)
    assert wire.model_outputs(True, "disparity") == everything
    assert wire.model_outputs(False, "disparity") == tuple(o for o in everything if o not in ("mask", "glass_prob"))
    assert wire.model_outputs(True, "depth") == tuple(o for o in everything if o != "disparity")
    assert wire.model_outputs(False, "depth") == tuple(o for o in everything
                                                       if o not in ("mask", "glass_prob", "disparity"))
    assert wire.base_outputs(True, "disparity") == ("mask", "disparity")
    assert wire.base_outputs(False, "disparity") == ("disparity",)
    assert wire.base_outputs(True, "depth") == ("mask", "depth_map")
    assert wire.base_outputs(False, "depth") == ("depth_map",)


def test_format_refusals_list_the_choices():
    with pytest.raises(InputError) as ei:
        wire.check_format("normals", None)
    assert (ei.value.code, str(ei.value)) == ("bad_outputs", "unknown output 'normals'; choose from "
                                              + ", ".join(wire.OUTPUTS))
    with pytest.raises(InputError) as ei:
        wire.check_format("points", "png16")
    assert (ei.value.code, str(ei.value)) == ("bad_format", "output 'points' cannot be encoded as 'png16'; choose "
                                              "from f32.zst, ply")
    with pytest.raises(InputError) as ei:  # decoding checks the encoding against the output too
        wire.decode_output("mask", {"encoding": "f32.zst"}, codecs.encode_npy(np.zeros((2, 2))))
    assert ei.value.code == "bad_format"
    with pytest.raises(CodecError) as ei:
        wire.decode_output("mask", {"shape": [2, 2]}, b"")
    assert (ei.value.code, str(ei.value)) == ("bad_frame", "output 'mask' has no encoding")


# ----------------------------------------------------------------------------------------------
# PLY


def test_ply_points_with_and_without_colours(rng):
    pts = rng.normal(size=(4, 3)).astype(np.float32)
    cols = rng.integers(0, 255, (4, 3), dtype=np.uint8)
    np.testing.assert_array_equal(wire.decode_output("points", {"encoding": "ply"}, ply_bytes(pts, cols)), pts)
    np.testing.assert_array_equal(wire.decode_output("points", {"encoding": "ply"}, ply_bytes(pts)), pts)
    trailing = ply_bytes(pts) + b"\x00" * 24  # bytes after the last vertex are not points
    assert wire.decode_output("points", {"encoding": "ply"}, trailing).shape == (4, 3)


def test_ply_header_parsing():
    pts = np.array([[1.0, 2.0, 3.0]], np.float32)
    comment = ply_bytes(pts).replace(b"element vertex", "comment caf\u00e9\nelement vertex".encode("latin-1"), 1)
    np.testing.assert_array_equal(wire.decode_output("points", {"encoding": "ply"}, comment), pts)  # non-ASCII
    # vertex data that happens to spell the end of the header: the header ends at its first end_header
    tricky = struct.pack("<3f", *np.frombuffer(b"end_header\n\x00", np.float32))
    blob = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n" \
           b"property float z\nend_header\n" + tricky + struct.pack("<3f", 4.0, 5.0, 6.0)
    got = wire.decode_output("points", {"encoding": "ply"}, blob)
    np.testing.assert_array_equal(got[1], [4.0, 5.0, 6.0])
    with pytest.raises(CodecError, match=r"^PLY has no end_header$"):
        wire.decode_output("points", {"encoding": "ply"}, b"ply\nelement vertex 1\n")
    with pytest.raises(CodecError, match=r"^PLY has no vertex count$"):
        wire.decode_output("points", {"encoding": "ply"}, b"end_header\n" + b"\x00" * 12)  # header ends at once
    with pytest.raises(CodecError, match=r"^PLY has no vertex count$"):
        wire.decode_output("points", {"encoding": "ply"}, b"ply\nproperty float x\nend_header\n")


# ----------------------------------------------------------------------------------------------
# JSON form


def test_json_form_of_one_output():
    assert wire.output_to_json({"encoding": "rle", "size": [1, 1]}, b"0") == {"encoding": "rle", "size": [1, 1],
                                                                               "data": "0"}
    assert wire.output_to_json({"encoding": "f32.zst"}, b"\x00\xff") == {"encoding": "f32.zst", "data": "AP8="}
    assert wire.output_from_json({"encoding": "f32.zst", "data": "AP8="}) == ({"encoding": "f32.zst"}, b"\x00\xff")
    assert wire.output_from_json({"encoding": "f32.zst"}) == ({"encoding": "f32.zst"}, b"")  # no data: empty
    assert wire.output_from_json({"encoding": "rle", "data": "PQ4"}) == ({"encoding": "rle"}, b"PQ4")
    with pytest.raises(CodecError) as ei:
        wire.output_from_json({"encoding": "png1", "data": "AP8=!!"})  # stray characters are not skipped
    assert ei.value.code == "decode_error" and str(ei.value).startswith("output data is not valid base64: ")


# ----------------------------------------------------------------------------------------------
# result documents


def doc_and_outputs(rng):
    metas, blobs = {}, {}
    for name in ("mask", "fused_depth"):
        metas[name], blobs[name] = wire.encode_output(name, sample(name, rng))
    # numpy values (the service's counts and fractions) are plain numbers in the document, in every kind
    doc = wire.ResultDocument(request_id="r1", model="m", image={"height": np.int64(24), "width": 32},
                              outputs=metas, batch_size=np.int64(3), glass_fraction=np.float32(0.25),
                              fusion={"mode": "fill", "kept": np.int64(5), "replaced": 0, "filled": 1,
                                      "invalidated": 0})
    return doc, metas, blobs


@pytest.mark.parametrize("kind", ["binary", "json", "msgpack"])
def test_result_documents_round_trip(rng, kind):
    doc, metas, blobs = doc_and_outputs(rng)
    body = wire.encode_result(doc, blobs, kind)
    head, got = wire.decode_result(body, kind)
    assert head["request_id"] == "r1" and head["batch_size"] == 3 and head["glass_fraction"] == 0.25
    assert head["image"] == {"height": 24, "width": 32} and head["fusion"]["kept"] == 5
    assert head["outputs"] == metas and got == blobs


def test_the_default_kind_is_binary_and_frames_are_not_results(rng):
    doc, metas, blobs = doc_and_outputs(rng)
    body = wire.encode_result(doc, blobs)
    assert body[:4] == wire.RESULT_MAGIC and wire.decode_result(body)[1] == blobs
    frame = wire.pack({"seq": 1}, {"image": b"x"}, magic=wire.FRAME_MAGIC)
    with pytest.raises(CodecError, match="^message does not start with SLC1$"):
        wire.decode_result(frame)


def test_result_document_refusals():
    doc = wire.ResultDocument(model="m", image={"height": 1, "width": 1}, outputs={})
    for call in (lambda: wire.encode_result(doc, {}, "xml"), lambda: wire.decode_result(b"{}", "xml")):
        with pytest.raises(InputError) as ei:
            call()
        assert str(ei.value) == "response kind must be one of json, binary, msgpack, got 'xml'"
    with pytest.raises(CodecError, match="^a result document must be an object$"):
        wire.decode_result(b"[1, 2]", "json")
    doc = msgpack.packb({"outputs": {"mask": {"encoding": "png1"}}})  # an output without data: empty
    assert wire.decode_result(doc, "msgpack")[1] == {"mask": b""}
    assert wire.decode_result(orjson.dumps({"request_id": "x"}), "json") == ({"request_id": "x", "outputs": {}}, {})


# ----------------------------------------------------------------------------------------------
# the binary container


def message(n_field: int, rest: bytes, magic: bytes = wire.RESULT_MAGIC) -> bytes:
    return magic + struct.pack("<I", n_field) + rest


def refusal(data: bytes, **kw) -> CodecError:
    with pytest.raises(CodecError) as ei:
        wire.unpack(data, **kw)
    assert ei.value.code == "bad_frame"
    return ei.value


def test_container_refusals_say_what_is_wrong():
    assert str(refusal(b"SLC1\x02\x00\x00")) == "message does not start with SLC1 or SLF1"  # 7 bytes: too short
    assert str(refusal(b"XXXX" + b"\x00" * 8)) == "message does not start with SLC1 or SLF1"
    assert str(refusal(message(0, b""))).startswith("header is not JSON: ")  # 8 bytes: an empty header
    assert str(refusal(message(0xFFFFFFFF, b"{}"))) == "header length 4294967295 does not fit in a 10-byte message"
    assert str(refusal(message(3, b"{}"))) == "header length 3 does not fit in a 10-byte message"
    assert str(refusal(message(2, b"[]"))) == "header must be a JSON object"
    assert str(refusal(message(14, b'{"blobs": [1]}'))) == "header 'blobs' must be an object"
    head = b'{"blobs": {"a": {"offset": 0, "length": 3}}}'
    assert str(refusal(message(len(head), head + b"xy"))) == "blob 'a' (0+3) lies outside the 2-byte body"
    head = b'{"blobs": {"a": {"offset": 2, "length": 1}}}'
    assert str(refusal(message(len(head), head + b"xy"))) == "blob 'a' (2+1) lies outside the 2-byte body"
    head = b'{"blobs": {"a": {"offset": -1, "length": 1}}}'
    assert str(refusal(message(len(head), head + b"xy"))) == "blob 'a' (-1+1) lies outside the 2-byte body"
    head = b'{"blobs": {"a": {"offset": 0, "length": -1}}}'
    assert str(refusal(message(len(head), head + b"xy"))) == "blob 'a' (0+-1) lies outside the 2-byte body"
    head = b'{"blobs": {"a": {"offset": "x", "length": 1}}}'
    assert str(refusal(message(len(head), head))) == "blob 'a' needs integer offset and length"


def test_container_edges():
    assert wire.unpack(message(2, b"{}")) == ({}, {})  # a header filling the message exactly
    assert wire.unpack(message(7, b'{"a":1}')) == ({"a": 1}, {})  # no blobs table at all
    head = b'{"blobs": {"a": {"offset": 0, "length": 2}, "b": {"offset": 2, "length": 0}}}'
    assert wire.unpack(message(len(head), head + b"xy")) == ({}, {"a": b"xy", "b": b""})
    big = b'{"a":"' + b"x" * (wire.MAX_HEADER_BYTES - 8) + b'"}'  # the largest header allowed
    assert len(big) == wire.MAX_HEADER_BYTES and wire.unpack(message(len(big), big))[0]["a"][:3] == "xxx"
    over = b'{"a":"' + b"x" * (wire.MAX_HEADER_BYTES - 7) + b'"}'
    assert str(refusal(message(len(over), over))).startswith(f"header length {wire.MAX_HEADER_BYTES + 1} does not fit")
    assert wire.unpack(wire.pack({"n": np.int32(4)}, {}))[0] == {"n": 4}  # numpy values in a header
    assert str(refusal(wire.pack({}, {}), magic=wire.FRAME_MAGIC)) == "message does not start with SLF1"


def test_a_json_body_is_no_container():
    assert str(refusal(io.BytesIO(b'{"request_id": 1}').getvalue())) == "message does not start with SLC1 or SLF1"
    assert base64.b64encode(b"SLC1")  # (the container is binary: base64 is only the JSON form's)
