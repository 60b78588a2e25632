import struct

import numpy as np
import pytest

from silica_protocol import wire
from silica_protocol.errors import CodecError, InputError


def _sample(output, rng):
    if output == "mask":
        return rng.random((24, 32)) > 0.5
    if output in ("glass_prob", "disparity", "depth_map"):
        return rng.random((24, 32)).astype(np.float32)
    if output == "points":
        return rng.normal(size=(50, 3)).astype(np.float32)
    d = rng.uniform(0.4, 6.0, (24, 32)).astype(np.float32)
    d[0, :5] = np.nan
    return d


TOL = {"png8": 0.5 / 255 + 1e-6, "f16.zst": 2e-3, "png16": 5e-4 + 1e-6, "u16.zst": 5e-4 + 1e-6, "jxl16": 5e-4 + 1e-6,
       "jxl12": 0.5 / 4095 + 1e-6, "f32.zst": 0.0, "ply": 0.0}


@pytest.mark.parametrize("output,fmt", [(o, f) for o, fs in wire.OUTPUTS.items() for f in fs])
def test_every_output_roundtrips_in_every_format(rng, output, fmt):
    a = _sample(output, rng)
    meta, blob = wire.encode_output(output, a, fmt)
    assert meta["encoding"] == fmt and meta["shape"] == list(a.shape)
    # JSON form and binary form decode alike
    j = wire.output_to_json(meta, blob)
    meta2, blob2 = wire.output_from_json(j)
    assert blob2 == blob
    b = wire.decode_output(output, meta2, blob2)
    if output == "mask":
        assert b.dtype == bool
        np.testing.assert_array_equal(a, b)
        return
    assert b.dtype == np.float32 and b.shape == a.shape
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    ok = np.isfinite(a)
    rel = np.abs(b[ok] - a[ok]) / np.maximum(np.abs(a[ok]), 1.0)
    assert rel.max() <= TOL[fmt]


def test_unknown_output_and_format_are_input_errors():
    with pytest.raises(InputError) as e:
        wire.encode_output("normals", np.zeros((2, 2)))
    assert e.value.code == "bad_outputs"
    with pytest.raises(InputError) as e:
        wire.encode_output("mask", np.zeros((2, 2), bool), "png16")
    assert e.value.code == "bad_format"


def test_pack_unpack_layout_is_as_documented():
    msg = wire.pack({"request_id": "r1"}, {"a": b"xyz", "b": b"", "c": b"12"})
    assert msg[:4] == b"SLC1"
    (n,) = struct.unpack("<I", msg[4:8])
    import json

    head = json.loads(msg[8:8 + n])
    assert head["blobs"] == {"a": {"offset": 0, "length": 3}, "b": {"offset": 3, "length": 0},
                             "c": {"offset": 3, "length": 2}}
    assert msg[8 + n:] == b"xyz12"
    header, blobs = wire.unpack(msg)
    assert header == {"request_id": "r1"} and blobs == {"a": b"xyz", "b": b"", "c": b"12"}


def test_frame_magic_and_full_result_roundtrip(rng):
    mask = rng.random((8, 8)) > 0.5
    meta, blob = wire.encode_output("mask", mask)
    msg = wire.pack({"outputs": {"mask": meta}}, {"mask": blob})
    out = wire.decode_outputs(*wire.unpack(msg, magic=wire.RESULT_MAGIC))
    np.testing.assert_array_equal(out["mask"], mask)
    frame = wire.pack({"seq": 1}, {"image": b"\xff\xd8"}, magic=wire.FRAME_MAGIC)
    with pytest.raises(CodecError):
        wire.unpack(frame, magic=wire.RESULT_MAGIC)
    assert wire.unpack(frame, magic=wire.FRAME_MAGIC)[1] == {"image": b"\xff\xd8"}


@pytest.mark.parametrize("bad", [
    b"",
    b"SLC1",
    b"XXXX\x00\x00\x00\x00",
    b"SLC1\xff\xff\xff\x7f{}",
    b"SLC1\x02\x00\x00\x00[]",
    b"SLC1\x05\x00\x00\x00{bad}",
    b'SLC1\x2a\x00\x00\x00{"blobs": {"a": {"offset": 0, "length": 9}}}abc',
    b'SLC1\x2b\x00\x00\x00{"blobs": {"a": {"offset": -1, "length": 1}}}abc',
    b'SLC1\x1b\x00\x00\x00{"blobs": {"a": {"x": 1}}}   abc',
])
def test_malformed_containers_raise_codec_errors(bad):
    with pytest.raises(CodecError):
        wire.unpack(bad)


@pytest.mark.parametrize("kind", ["json", "msgpack", "binary"])
def test_result_document_round_trips_in_every_kind(rng, kind):
    mask = rng.random((24, 32)) > 0.5
    fused = rng.uniform(0.5, 4.0, (24, 32)).astype(np.float32)
    metas, blobs = {}, {}
    for name, arr, fmt in (("mask", mask, "rle"), ("fused_depth", fused, "f32.zst")):
        metas[name], blobs[name] = wire.encode_output(name, arr, fmt)
    doc = wire.ResultDocument(request_id="r1", frame={"frame_id": "f", "seq": 7, "stamp": 1.5}, model="m",
                              image={"height": 24, "width": 32}, outputs=metas, alignment=None, glass_fraction=0.5)
    body = wire.encode_result(doc, blobs, kind)
    if kind == "binary":
        assert body[:4] == wire.RESULT_MAGIC
    head, got = wire.decode_result(body, kind)
    assert head == doc.to_header() and head["outputs"] == metas and got == blobs
    assert wire.ResultDocument.parse(head) == doc
    arrays = wire.decode_outputs(head, got)
    np.testing.assert_array_equal(arrays["mask"], mask)
    np.testing.assert_array_equal(arrays["fused_depth"], fused)
    with pytest.raises(InputError):
        wire.encode_result(doc, blobs, "xml")
