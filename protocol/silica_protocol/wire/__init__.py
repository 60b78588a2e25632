"""The SILICA wire format, shared by the service and the client SDK (numpy, Pillow, zstandard, pydantic).

Its modules, each one job (this package only gathers their public names):

- :mod:`.outputs`: the output encodings below, and what a model can give (:class:`ModelOutputs`);
- :mod:`.container`: the binary container below;
- :mod:`.options`: a request's options, their rules and what they resolve to;
- :mod:`.result`: the result document, its media types and its bytes;
- :mod:`.codecs` (array <-> bytes), :mod:`.png_grey` (16-bit PNG rows), :mod:`.io` (files).

1. **Output encodings.** Each output array travels as one blob in one encoding, described by a small
   metadata dict ``{"encoding", "dtype", "shape", "units", ...}``:

   ============== ============================ =====================================================
   output         encodings (first = default)  decoded as
   ============== ============================ =====================================================
   mask           png1, rle, u8.zst            bool [H, W]
   glass_prob     png8, f16.zst, f32.zst,      float32 [H, W] in [0, 1]
                  u16.zst, jxl16, jxl12
   disparity      f16.zst, f32.zst, png8,      float32 [H, W] in [0, 1] (affine-invariant)
                  u16.zst, jxl16, jxl12
   depth_map      (as disparity)               float32 [H, W] in [0, 1]: the depth head's map as predicted
                                               (``depth_kind`` in the document says disparity or depth)
   aligned_depth  u16.zst, png16, jxl16,       float32 [H, W] metres, NaN invalid
                  f32.zst, f16.zst
   fused_depth    (as aligned_depth)           float32 [H, W] metres, NaN invalid
   points         f32.zst, ply                 float32 [N, 3] metres, camera optical frame
   ============== ============================ =====================================================

   ``u16.zst``, ``png16`` and ``jxl16`` (lossless JPEG XL) of depth are millimetres (``"scale": 1000`` units
   per metre), 0 = invalid; of a [0, 1] map they are ``round(v * 65535)`` (``"scale": 65535``; ``jxl12``:
   ``round(v * 4095)``, a third of the bytes, for edge fusion's depth map); ``*.zst``
   is a zstd-compressed little-endian ``.npy`` (never pickled); ``rle`` is COCO RLE, whose blob is the
   pycocotools ``counts`` string in ASCII and whose metadata carries ``"size": [H, W]``.

2. **The binary container** (``application/x-silica``): what binary HTTP responses, WebSocket replies
   and WebSocket frames are made of::

       bytes 0..3   magic: b"SLC1" (results) or b"SLF1" (frames sent to the service)
       bytes 4..7   uint32 little-endian N: length of the JSON header
       bytes 8..8+N UTF-8 JSON header; header["blobs"][name] = {"offset": o, "length": n}
       then         the blobs, concatenated; blob `name` is payload[8+N+o : 8+N+o+n]

   A C++ robot parses it with two reads and a JSON parser; nothing is base64-encoded.
"""

from silica_protocol.wire import codecs
from silica_protocol.wire.container import FRAME_MAGIC, MAX_HEADER_BYTES, RESULT_MAGIC, pack, unpack
from silica_protocol.wire.outputs import (
    ANY_MODEL,
    MASK_OUTPUTS,
    METRIC_OUTPUTS,
    OUTPUTS,
    ModelOutputs,
    base_outputs,
    check_format,
    decode_output,
    default_format,
    encode_output,
    model_outputs,
    output_from_json,
    output_to_json,
)
from silica_protocol.wire.result import (
    MEDIA_TYPE_ALIASES,
    MEDIA_TYPES,
    EdgeResult,
    ResultDocument,
    decode_outputs,
    decode_result,
    encode_result,
)

__all__ = [
    "codecs", "FRAME_MAGIC", "MAX_HEADER_BYTES", "RESULT_MAGIC", "pack", "unpack",
    "ANY_MODEL", "MASK_OUTPUTS", "METRIC_OUTPUTS", "OUTPUTS", "ModelOutputs", "base_outputs", "model_outputs",
    "check_format", "decode_output", "default_format", "encode_output", "output_from_json", "output_to_json",
    "MEDIA_TYPE_ALIASES", "MEDIA_TYPES", "EdgeResult", "ResultDocument", "decode_outputs", "decode_result",
    "encode_result",
]
