"""A corpus of hostile, broken and valid-but-unusual inputs for ``POST /v1/predict`` and ``WS /v1/stream``,
and raw-socket cases for the connection layer (:func:`raw_cases`: half-closes, timeouts, head size,
malformed framing, WebSocket handshakes on other paths).

Each :class:`Case` says how to send itself and what the contract (docs/api.md) says must come back:
the HTTP status and the stable error ``code`` (errors), or 200 with the output size (valid-but-unusual
inputs: 16-bit, CMYK, palette, EXIF-rotated, ...). Builders are deterministic and cached; the bench
scripts reuse them (``bench/soak.py`` mixes hostile requests into its load).

Usable with any httpx-compatible client (``fastapi.testclient.TestClient`` or ``httpx.Client``):
``send_case(client, case)`` returns the ``httpx.Response``.
"""

from __future__ import annotations

import functools
import io
import pickle
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Optional

import numpy as np
import orjson
from PIL import Image

from silica_protocol import wire

from . import bombs

# the size of the regular test image: small so the tiny model stays cheap on CPU
H, W = 48, 64
#: the service limit the corpus is built for (tests start the app with this SILICA_MAX_UPLOAD_BYTES)
CORPUS_MAX_UPLOAD = 2 * 1024 * 1024
#: the one browser origin the corpus's server allows (CORS and the stream's Origin check)
ALLOWED_ORIGIN = "https://robot-console.example"
#: the settings some cases need (:attr:`Case.settings`); the corpus's own servers are started with them all
CORPUS_SETTINGS = {"cors_origins": [ALLOWED_ORIGIN]}


# ----------------------------------------------------------------------------------------------
# image and depth builders


def _rgb(h: int = H, w: int = W, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx * 255 // max(w, 1), yy * 255 // max(h, 1), np.full_like(xx, 100)], -1)
    return np.clip(base + rng.integers(0, 20, (h, w, 3)), 0, 255).astype(np.uint8)


def _save(img: Image.Image, fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format=fmt, **kw)
    return buf.getvalue()


@functools.lru_cache(None)
def png(h: int = H, w: int = W) -> bytes:
    return _save(Image.fromarray(_rgb(h, w)), "PNG")


@functools.lru_cache(None)
def jpeg(h: int = H, w: int = W, **kw) -> bytes:
    return _save(Image.fromarray(_rgb(h, w)), "JPEG", quality=90, **kw)


@functools.lru_cache(None)
def depth_png16(h: int = H, w: int = W, metres: float = 1.5) -> bytes:
    yy = np.mgrid[0:h, 0:w][0]
    mm = (metres * 1000 + yy * 10).astype(np.uint16)
    return _save(Image.fromarray(mm), "PNG")


def npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_raw(width: int, height: int, idat: bytes, bit_depth: int = 8, colour: int = 0) -> bytes:
    """A hand-made PNG: signature, IHDR with any dimensions, one IDAT, IEND."""
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")


@functools.lru_cache(None)
def decompression_bomb(side: int = 8000) -> bytes:
    """A real bomb: a valid greyscale PNG of side x side zeros (64 Mpx for 8000, above the 40 Mpx
    limit) that compresses to ~60 KB."""
    comp = zlib.compressobj(9)
    row = b"\x00" * (side + 1)  # filter byte + pixels
    parts = [comp.compress(row * 500) for _ in range(side // 500)]
    parts.append(comp.compress(row * (side % 500)))
    parts.append(comp.flush())
    return png_raw(side, side, b"".join(parts))


@functools.lru_cache(None)
def zstd_bomb(size: int = 512 * 1024 * 1024, shape: tuple | None = None, descr: str = "<f4") -> bytes:
    """zstd frame that inflates to ``size`` bytes (an npy header then zeros), a few KB on the wire.

    ``shape``: what the header declares (default: as many float32 as the zeros hold)."""
    import zstandard

    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": descr, "fortran_order": False,
                                                  "shape": shape or (size // 4 // 4096, 4096)})
    cctx = zstandard.ZstdCompressor(level=3)
    out = io.BytesIO()
    with cctx.stream_writer(out, closefd=False) as w:
        w.write(header.getvalue())
        chunk = b"\x00" * (8 * 1024 * 1024)
        for _ in range(size // len(chunk)):
            w.write(chunk)
    return out.getvalue()


@functools.lru_cache(None)
def exif_rotated_jpeg(h: int = H, w: int = W, orientation: int = 6) -> bytes:
    """Stored as h x w with EXIF orientation 6 (rotate 90 degrees): displayed as w x h."""
    img = Image.fromarray(_rgb(h, w))
    exif = Image.Exif()
    exif[0x0112] = orientation
    return _save(img, "JPEG", exif=exif.tobytes())


def pickled_npy(obj_array) -> bytes:
    """A hostile ``.npy`` payload: an object array whose body is a pickle (what ``np.save`` writes for
    object arrays), built by hand so no test code enables pickling. Decoders must refuse it."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "|O", "fortran_order": False, "shape": obj_array.shape})
    pickle.dump(obj_array, buf, protocol=3)
    return buf.getvalue()


def _pickled_npy() -> bytes:
    return pickled_npy(np.array([{"evil": "payload"}, None], dtype=object))


def _lying_npy() -> bytes:
    """A header that promises 10^12 floats followed by 16 bytes."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": (1_000_000, 1_000_000)})
    return buf.getvalue() + b"\x00" * 16


def _raw_pickle_as_depth() -> bytes:
    return pickle.dumps({"not": "an array"})


# ----------------------------------------------------------------------------------------------
# cases


@dataclass
class Case:
    """One request and its contract answer.

    kind: ``multipart`` (files + data), ``raw`` (``body`` with ``content_type``), ``get``, ``head``, ``options``.
    expect: the status; codes: acceptable error codes (None = any JSON error doc; unused for 200).
    size: for 200, the expected ``(height, width)`` of the outputs.
    expect_headers: header -> a value the answer's header must hold (case-insensitive, as one of its comma
    items for ``vary``); forbid: text the answer's body must not contain.
    max_s: the answer must come within this many seconds (a CPU bound: generous for a loaded 2-core
    machine, far below what the attack cost before it was refused); max_rss_mb: what the answer may add to
    the server's RSS at its peak (``tests/reliability/test_memory.py`` checks it on a real replica).
    settings: what the server must be started with for this case (:data:`CORPUS_SETTINGS` holds them all;
    a server without them skips the case).
    """

    name: str
    expect: Any  # int, or a tuple of acceptable statuses
    codes: Optional[tuple[str, ...]] = None
    kind: str = "multipart"
    files: Optional[Callable[[], dict]] = None
    data: dict = field(default_factory=dict)
    body: Optional[Callable[[], Any]] = None
    content_type: Optional[str] = None
    headers: dict = field(default_factory=dict)
    path: str = "/v1/predict"
    size: Optional[tuple[int, int]] = None
    note: str = ""
    expect_headers: dict = field(default_factory=dict)
    forbid: tuple[str, ...] = ()
    max_s: Optional[float] = None
    max_rss_mb: Optional[float] = None
    settings: dict = field(default_factory=dict)

    @property
    def valid(self) -> bool:
        """A valid-but-unusual input: 200 with its outputs."""
        return self.expect == 200 and self.kind in ("multipart", "raw")

    @property
    def statuses(self) -> tuple[int, ...]:
        return self.expect if isinstance(self.expect, tuple) else (self.expect,)


def _img(data: Callable[[], bytes], name: str = "image.png", media: str = "image/png"):
    return lambda: {"image": (name, data(), media)}


def _img_depth(depth: Callable[[], bytes], image: Callable[[], bytes] = png, dname: str = "depth.png"):
    return lambda: {"image": ("image.png", image(), "image/png"),
                    "depth": (dname, depth(), "application/octet-stream")}


def _pil(mode_fn: Callable[[], Image.Image], fmt: str, **kw) -> Callable[[], bytes]:
    return functools.lru_cache(None)(lambda: _save(mode_fn(), fmt, **kw))


_grey16 = _pil(lambda: Image.fromarray((np.mgrid[0:H, 0:W][1] * 1000).astype(np.uint16)), "PNG")
_cmyk = _pil(lambda: Image.fromarray(_rgb()).convert("CMYK"), "JPEG", quality=90)
_palette = _pil(lambda: Image.fromarray(_rgb()).convert("P", palette=Image.Palette.ADAPTIVE, colors=16), "PNG",
                transparency=0)
_rgba = _pil(lambda: Image.fromarray(np.dstack([_rgb(), np.full((H, W), 128, np.uint8)]), "RGBA"), "PNG")
_grey_jpeg = _pil(lambda: Image.fromarray(_rgb()[..., 0]), "JPEG")
_webp = _pil(lambda: Image.fromarray(_rgb()), "WEBP", quality=80)
_progressive = _pil(lambda: Image.fromarray(_rgb()), "JPEG", progressive=True)
_gif = _pil(lambda: Image.fromarray(_rgb()).convert("P"), "GIF")
_bmp = _pil(lambda: Image.fromarray(_rgb()), "BMP")
_tiff = _pil(lambda: Image.fromarray(_rgb()), "TIFF")
_tiny = _pil(lambda: Image.fromarray(_rgb(1, 1)), "PNG")
_thin = _pil(lambda: Image.fromarray(_rgb(2, 3000)), "PNG")
_depth_rgb = _pil(lambda: Image.fromarray(_rgb()), "PNG")
_BOUNDARY = "silicaboundary1234"


def _multipart_bytes(parts: Iterable[tuple[str, Optional[str], bytes]], boundary: str = _BOUNDARY,
                     close: bool = True) -> bytes:
    out = []
    for name, filename, data in parts:
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        out.append(f"--{boundary}\r\nContent-Disposition: {disp}\r\n"
                   f"Content-Type: application/octet-stream\r\n\r\n".encode() + data + b"\r\n")
    if close:
        out.append(f"--{boundary}--\r\n".encode())
    return b"".join(out)


def _chunks(total: int, chunk: int = 256 * 1024):
    def gen():
        sent = 0
        while sent < total:
            n = min(chunk, total - sent)
            sent += n
            yield b"\x00" * n
    return gen


def http_cases() -> list[Case]:
    """Every HTTP case: hostile inputs first (each must get its 4xx), then valid-but-unusual ones (200)."""
    mp = f"multipart/form-data; boundary={_BOUNDARY}"
    big = CORPUS_MAX_UPLOAD + 1024
    cases = [
        # --- broken images
        Case("image_zero_bytes", 400, ("empty_payload",), files=_img(lambda: b"")),
        Case("image_truncated_png", 400, ("decode_error",), files=_img(lambda: png()[: len(png()) // 2])),
        Case("image_truncated_jpeg", 400, ("decode_error",), files=_img(lambda: jpeg()[: len(jpeg()) // 2], "a.jpg",
                                                                        "image/jpeg")),
        Case("image_wrong_magic_text", 415, ("unsupported_format",), files=_img(lambda: b"hello, this is not an image")),
        Case("image_png_signature_then_garbage", 415, ("unsupported_format",),
             files=_img(lambda: b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)),
        Case("image_jpeg_soi_then_zeros", 415, ("unsupported_format",), files=_img(lambda: b"\xff\xd8\xff" + b"\x00" * 2048)),
        Case("image_gif_not_accepted", 415, ("unsupported_format",), files=_img(_gif, "a.gif", "image/gif")),
        Case("image_bmp_not_accepted", 415, ("unsupported_format",), files=_img(_bmp, "a.bmp", "image/bmp")),
        Case("image_tiff_not_accepted", 415, ("unsupported_format",), files=_img(_tiff, "a.tif", "image/tiff")),
        Case("image_decompression_bomb_64mpx", 413, ("too_large",), files=_img(decompression_bomb),
             note="valid PNG, 8000x8000 zeros in ~60 KB; refused from the header"),
        Case("image_huge_dimensions_header", 413, ("too_large",),
             files=_img(lambda: png_raw(100_000, 100_000, zlib.compress(b"\x00" * 1024)))),
        Case("image_zero_width_header", 415, ("unsupported_format",), files=_img(lambda: png_raw(0, 10, zlib.compress(b"")))),
        # --- broken depth
        Case("depth_wrong_size", 422, ("shape_mismatch", "bad_depth"), files=_img_depth(lambda: depth_png16(24, 32))),
        Case("depth_rgb_png", 422, ("bad_depth",), files=_img_depth(_depth_rgb)),
        Case("depth_complex_dtype_npy", 422, ("bad_depth",),
             files=_img_depth(lambda: npy(np.ones((H, W), np.complex64)), dname="d.npy")),
        Case("depth_3d_npy", 422, ("bad_depth",), files=_img_depth(lambda: npy(np.ones((H, W, 3), np.float32)),
                                                                 dname="d.npy")),
        Case("depth_pickled_npy", 400, ("pickle_refused",), files=_img_depth(_pickled_npy, dname="d.npy")),
        Case("depth_npy_header_lies", (400, 422), ("bad_depth", "decode_error"), files=_img_depth(_lying_npy, dname="d.npy")),
        Case("depth_raw_pickle", 415, ("unsupported_format",), files=_img_depth(_raw_pickle_as_depth, dname="d.pkl")),
        Case("depth_garbage_bytes", 415, ("unsupported_format",), files=_img_depth(lambda: b"\x01\x02garbage" * 10)),
        Case("depth_zero_bytes", 400, ("empty_payload",), files=_img_depth(lambda: b"")),
        Case("depth_absurd_metres_npy", 422, ("bad_depth",),
             files=_img_depth(lambda: npy(np.full((H, W), 1e7, np.float32)), dname="d.npy")),
        Case("depth_zstd_bomb", 422, ("shape_mismatch",), files=_img_depth(zstd_bomb, dname="d.npy.zst"),
             note="a few KB of zstd inflating to 512 MB: refused from its .npy header, before inflating"),
        Case("depth_zstd_bomb_right_shape", 413, ("too_large",),
             files=_img_depth(lambda: zstd_bomb(shape=(H, W), descr="<f16"), dname="d.npy.zst"),
             note="a header of the image's size but 16-byte floats, then 512 MB of zeros"),
        Case("depth_scale_zero", 422, ("bad_depth_scale",), files=_img_depth(depth_png16), data={"depth_scale": "0"}),
        Case("depth_scale_nan", 422, ("bad_depth_scale",), files=_img_depth(depth_png16), data={"depth_scale": "nan"}),
        Case("depth_scale_text", 422, ("bad_depth_scale",), files=_img_depth(depth_png16), data={"depth_scale": "abc"}),
        Case("depth_scale_overflows", 422, ("bad_depth",), files=_img_depth(depth_png16), data={"depth_scale": "1e-300"},
             note="readings / 1e-300 are infinite metres: used to be 200 with an all-invalid fused depth"),
        Case("depth_scale_micrometres", 422, ("bad_depth",), files=_img_depth(depth_png16), data={"depth_scale": "1e9"},
             note="every reading under 1 cm: used to be a fit marked ok and 0 m fused depth everywhere"),
        Case("fusion_unknown", 422, ("bad_parameter",), files=_img_depth(depth_png16), data={"fusion": "average"}),
        # --- what is echoed must be echoable: checked before any compute
        Case("seq_outside_int64", 422, ("bad_parameter",), files=_img(png), data={"seq": str(2 ** 64)},
             note="used to be computed, then answered 500 (orjson cannot write it)"),
        Case("seq_not_an_integer", 422, ("bad_parameter",), files=_img(png), data={"seq": "1.5"}),
        Case("stamp_nan", 422, ("bad_parameter",), files=_img(png), data={"stamp": "nan"},
             note="NaN was null in JSON but NaN in msgpack"),
        Case("frame_id_too_long", 422, ("bad_parameter",), files=_img(png), data={"frame_id": "x" * 1000}),
        # --- intrinsics
        Case("intrinsics_three_numbers", 422, ("bad_intrinsics",), files=_img(png), data={"intrinsics": "1,2,3"}),
        Case("intrinsics_not_numbers", 422, ("bad_intrinsics",), files=_img(png), data={"intrinsics": "a,b,c,d"}),
        Case("intrinsics_nan", 422, ("bad_intrinsics",), files=_img(png), data={"intrinsics": "nan,nan,nan,nan"}),
        Case("intrinsics_zero_focal", 422, ("bad_intrinsics",), files=_img_depth(depth_png16),
             data={"intrinsics": "0,0,32,24", "outputs": "points"}),
        Case("intrinsics_negative_focal", 422, ("bad_intrinsics",), files=_img_depth(depth_png16),
             data={"intrinsics": "-500,500,32,24", "outputs": "points"}),
        Case("intrinsics_principal_point_outside", 422, ("bad_intrinsics",), files=_img_depth(depth_png16),
             data={"intrinsics": "500,500,6400,2400", "outputs": "points"}),
        # --- parameters
        Case("outputs_unknown", 422, ("bad_outputs",), files=_img(png), data={"outputs": "mask,xray"}),
        Case("formats_unknown_encoding", 422, ("bad_format",), files=_img(png), data={"formats": "mask:jpeg"}),
        Case("formats_no_colon", 422, ("bad_format",), files=_img(png), data={"formats": "mask"}),
        Case("timeout_negative", 422, ("bad_timeout",), files=_img(png), data={"timeout_ms": "-1"}),
        Case("timeout_absurd", 422, ("bad_timeout",), files=_img(png), data={"timeout_ms": "1e15"}),
        Case("seq_not_integer", 422, ("bad_parameter",), files=_img(png), data={"seq": "seven"}),
        Case("timeout_over_max", 422, ("bad_timeout",), files=_img(png), data={"timeout_ms": "300001"},
             note="one past SILICA_MAX_TIMEOUT_MS, the schema's maximum"),
        Case("form_field_twice", 400, ("bad_request",), kind="raw", content_type=mp,
             body=lambda: _multipart_bytes([("image", "a.png", png()), ("seq", None, b"1"), ("seq", None, b"2")]),
             note="the last value used to win silently"),
        Case("query_param_twice", 400, ("bad_request",), kind="raw", content_type="image/png", body=png,
             path="/v1/predict?seq=1&seq=2"),
        Case("unknown_field", 400, ("unknown_field",), files=_img(png), data={"colour": "red"}),
        Case("points_without_intrinsics", 422, ("intrinsics_required",), files=_img_depth(depth_png16),
             data={"outputs": "points"}),
        Case("metric_output_without_depth", 422, ("depth_required",), files=_img(png), data={"outputs": "fused_depth"}),
        # --- the request itself
        Case("multipart_no_image", 400, ("missing_image",), files=lambda: {"depth": ("d.png", depth_png16(), "image/png")}),
        Case("multipart_image_as_text", 400, ("missing_image",), kind="raw", content_type=mp,
             body=lambda: _multipart_bytes([("image", None, png())])),
        Case("multipart_image_twice", 400, ("bad_request",), kind="raw", content_type=mp,
             body=lambda: _multipart_bytes([("image", "a.png", png()), ("image", "b.png", png())])),
        Case("multipart_no_boundary", 400, ("bad_multipart", "bad_request"), kind="raw",
             content_type="multipart/form-data", body=lambda: _multipart_bytes([("image", "a.png", png())])),
        Case("multipart_garbage_body", 400, ("bad_multipart", "bad_request", "missing_image"), kind="raw",
             content_type=mp, body=lambda: b"this is not multipart at all\r\n\r\n" * 20),
        Case("multipart_unterminated", 400, ("bad_multipart", "bad_request", "missing_image"), kind="raw",
             content_type=mp, body=lambda: _multipart_bytes([("image", "a.png", png())], close=False)[:-40]),
        Case("multipart_huge_text_field", (400, 413), ("too_large", "bad_multipart", "bad_request"), kind="raw",
             content_type=mp,
             body=lambda: _multipart_bytes([("image", "a.png", png()), ("frame_id", None, b"x" * 200_000)])),
        Case("content_type_text_plain", 415, ("unsupported_media_type",), kind="raw", content_type="text/plain",
             body=lambda: b"hello"),
        Case("content_type_missing", 415, ("unsupported_media_type",), kind="raw", content_type=None, body=lambda: b""),
        Case("raw_body_empty", 400, ("empty_payload",), kind="raw", content_type="image/png", body=lambda: b""),
        Case("raw_body_garbage", 415, ("unsupported_format",), kind="raw", content_type="image/jpeg",
             body=lambda: b"\x00" * 500),
        Case("body_oversize_content_length", 413, ("too_large",), kind="raw", content_type="image/png",
             body=lambda: b"\x00" * big),
        Case("body_oversize_chunked", 413, ("too_large",), kind="raw", content_type="image/png",
             body=lambda: _chunks(big)(), note="no Content-Length: counted while streaming"),
        Case("accept_unsupported", 406, ("not_acceptable",), files=_img(png), headers={"Accept": "text/html"}),
        Case("method_get_on_predict", 405, ("method_not_allowed",), kind="get"),
        Case("unknown_route", 404, ("not_found",), kind="get", path="/v1/nothing-here"),
        # --- issue 26: bombs that pass the size checks, refused from their headers before the work
        Case("depth_jxl_many_frames", 422, ("bad_depth",), files=_img_depth(bombs.jxl_frames, dname="d.jxl"),
             max_s=0.5, max_rss_mb=60, note="16 flat 2000x2000 frames in 4 KB: every frame used to be decoded "
             "(128 MB) before the 422; now libjxl's frame headers are counted first"),
        Case("depth_jxl_jxlp_split_49mpx", 413, ("too_large",),
             files=_img_depth(bombs.jxl_split_container, dname="d.jxl"), max_s=0.5, max_rss_mb=60,
             note="7000x7000 in 5 KB, its codestream split into jxlp boxes after the signature: the size was "
                  "read as 267x1 and 49 Mpx decoded; now libjxl reads the size from any container layout"),
        Case("image_progressive_scan_bomb", 413, ("too_large",),
             files=_img(lambda: bombs.progressive_scan_bomb(4000, 600), "a.jpg", "image/jpeg"), max_s=1.0,
             note="a flat 4000x4000 progressive JPEG with 600 scans in 60 KB: about 12 ms a scan, all decoded; "
                  "now the scans are counted from the markers"),
        Case("image_jpeg_cut_eoi_appended", 400, ("decode_error",),
             files=_img(bombs.jpeg_cut_with_eoi, "a.jpg", "image/jpeg"),
             note="used to be 200, the missing 95 % filled grey"),
        Case("image_jpeg_header_says_3000x3000", 400, ("decode_error",),
             files=_img(bombs.jpeg_header_lies, "a.jpg", "image/jpeg"),
             note="a 64x48 JPEG whose frame header says 3000x3000: used to be 200 at 3000x3000, nearly all grey"),
        Case("intrinsics_tiny_focal", 422, ("bad_intrinsics",), files=_img_depth(depth_png16),
             data={"intrinsics": "1e-308,1e-308,32,24", "outputs": "points"},
             note="used to be 200 with non-finite points"),
        Case("intrinsics_subnormal_focal", 422, ("bad_intrinsics",), files=_img_depth(depth_png16),
             data={"intrinsics": "5e-324,5e-324,32,24", "outputs": "points"}),
        # --- numbers are plain ASCII numbers
        Case("seq_arabic_indic_digits", 422, ("bad_parameter",), files=_img(png), data={"seq": "\u0661\u0660\u0660\u0660"},
             note="Python's int() reads Arabic-Indic digits as 1000"),
        Case("depth_scale_fullwidth_digits", 422, ("bad_depth_scale",), files=_img_depth(depth_png16),
             data={"depth_scale": "\uff11\uff10\uff10\uff10"}),
        Case("timeout_fullwidth_digits", 422, ("bad_timeout",), files=_img(png), data={"timeout_ms": "\uff15\uff10\uff10"}),
        Case("intrinsics_fullwidth_digits", 422, ("bad_intrinsics",), files=_img_depth(depth_png16),
             data={"intrinsics": "\uff15\uff10\uff10,500,32,24"}),
        # --- the contract's smaller promises
        Case("file_part_named_Image", 400, ("unknown_field",), files=lambda: {
            "image": ("a.png", png(), "image/png"), "Image": ("b.png", png(), "image/png")},
             note="used to be bad_request (a file where a text field was expected)"),
        Case("depth_u16zst_truncated", 400, ("decode_error",), files=_img_depth(bombs.u16zst_truncated,
                                                                             dname="d.u16.zst"),
             note="used to be 415 unsupported_format: a zstd stream cut short is corrupt data, not another format"),
        Case("depth_npy_header_holds_a_call", 400, ("decode_error",),
             files=_img_depth(bombs.npy_header_with_call, dname="d.npy"), forbid=("object at 0x", "ast."),
             note="the message used to echo the parser's node and its address"),
        Case("accept_json_q0_uppercase", 406, ("not_acceptable",), files=_img(png),
             headers={"Accept": "application/json;Q=0"}, note="q=0 means not acceptable, in any case"),
        Case("accept_only_json_q0_and_html", 406, ("not_acceptable",), files=_img(png),
             headers={"Accept": "text/html, application/json; q=0"}),
        Case("cors_preflight_other_origin", 400, ("cors_refused",), kind="options", settings=CORPUS_SETTINGS,
             headers={"Origin": "http://evil.example", "Access-Control-Request-Method": "POST"},
             note="Starlette's refusal was plain text"),
        Case("redirect_location_ignores_host", 307, kind="get", path="/v1/info/", headers={"Host": "evil.example"},
             expect_headers={"location": "/v1/info"}, note="the Host header used to go verbatim into Location"),
        Case("head_healthz", 200, kind="head", path="/healthz", note="RFC 9110: HEAD wherever GET is; was 405"),
        Case("head_readyz", 200, kind="head", path="/readyz"),
        Case("head_web_demo", 200, kind="head", path="/"),
        Case("head_metrics", 200, kind="head", path="/metrics"),
        Case("head_docs", 200, kind="head", path="/docs"),
        Case("head_info", 200, kind="head", path="/v1/info"),
        Case("head_predict", 405, ("method_not_allowed",), kind="head", path="/v1/predict"),
        Case("valid_answer_varies_by_accept", 200, files=_img(png), size=(H, W), expect_headers={"vary": "accept"},
             note="the answer's type depends on Accept: caches must know (used to carry no Vary)"),
        # --- valid but unusual: 200 with outputs at the (displayed) input size
        Case("valid_grey16_png", 200, files=_img(_grey16), size=(H, W), note="16-bit greyscale, rescaled to 8-bit"),
        Case("valid_cmyk_jpeg", 200, files=_img(_cmyk, "a.jpg", "image/jpeg"), size=(H, W)),
        Case("valid_palette_png_transparency", 200, files=_img(_palette), size=(H, W)),
        Case("valid_rgba_png", 200, files=_img(_rgba), size=(H, W)),
        Case("valid_grey_jpeg", 200, files=_img(_grey_jpeg, "a.jpg", "image/jpeg"), size=(H, W)),
        Case("valid_webp", 200, files=_img(_webp, "a.webp", "image/webp"), size=(H, W)),
        Case("valid_progressive_jpeg", 200, files=_img(_progressive, "a.jpg", "image/jpeg"), size=(H, W)),
        Case("valid_exif_rotated_jpeg", 200, files=_img(exif_rotated_jpeg, "a.jpg", "image/jpeg"), size=(W, H),
             note="stored 64x48 landscape, EXIF orientation 6: answered at 48x64 portrait"),
        Case("valid_1x1_image", 200, files=_img(_tiny), size=(1, 1)),
        Case("valid_thin_3000x2", 200, files=_img(_thin), size=(2, 3000), note="extreme aspect ratio"),
        Case("valid_depth_all_nan_npy", 200, files=_img_depth(lambda: npy(np.full((H, W), np.nan, np.float32)),
                                                              dname="d.npy"),
             size=(H, W), note="all pixels invalid: 200 with alignment.ok = false and a reason"),
        Case("valid_depth_negative_npy", 200, files=_img_depth(lambda: npy(-np.ones((H, W), np.float32)),
                                                               dname="d.npy"),
             size=(H, W), note="negative .npy metres count as invalid pixels (codecs.decode_depth_npy)"),
        Case("valid_raw_body_png", 200, kind="raw", content_type="image/png", body=png, size=(H, W)),
        Case("valid_timeout_at_max", 200, files=_img(png), data={"timeout_ms": "300000"}, size=(H, W)),
        Case("valid_form_and_query_field", 200, files=_img(png), data={"seq": "5"}, path="/v1/predict?seq=4",
             size=(H, W), note="the same field as a form field and a query parameter: the form field wins"),
    ]
    names = [c.name for c in cases]
    assert len(names) == len(set(names)), "case names must be unique"
    return cases


def send_case(client, case: Case, timeout: Optional[float] = None):
    """Send one case with an httpx-compatible client; returns the response."""
    headers = dict(case.headers)
    kw = {} if timeout is None else {"timeout": timeout}
    if case.kind in ("get", "head", "options"):
        return client.request(case.kind.upper(), case.path, headers=headers, follow_redirects=False, **kw)
    if case.kind == "multipart":
        return client.post(case.path, files=case.files(), data=case.data, headers=headers, **kw)
    if case.content_type is not None:
        headers["Content-Type"] = case.content_type
    return client.post(case.path, content=case.body(), headers=headers, **kw)


def check_response(case: Case, resp) -> list[str]:
    """What is wrong with ``resp`` for ``case`` (empty = as the contract says)."""
    problems = []
    if resp.status_code not in case.statuses:
        problems.append(f"status {resp.status_code}, expected {case.expect}: {resp.text[:200]}")
    for name, want in case.expect_headers.items():
        got = resp.headers.get(name, "")
        items = [v.strip().lower() for v in got.split(",")] if name.lower() == "vary" else [got.lower()]
        if want.lower() not in items:
            problems.append(f"header {name}: {got!r}, expected {want!r}")
    for text in case.forbid:
        if text in resp.text:
            problems.append(f"the answer holds {text!r}: {resp.text[:200]}")
    if case.kind == "head":
        if resp.content:
            problems.append(f"a HEAD answer with a body: {resp.content[:100]!r}")
        return problems
    if 300 <= resp.status_code < 400:
        return problems
    if case.expect == 200:
        if resp.status_code == 200:
            doc = resp.json()
            got = (doc["image"]["height"], doc["image"]["width"])
            if got != case.size:
                problems.append(f"image size {got}, expected {case.size}")
            for name, out in doc["outputs"].items():
                if name != "points" and tuple(out["shape"]) != case.size:
                    problems.append(f"output {name} shape {out['shape']}, expected {case.size}")
        return problems
    if not resp.headers.get("content-type", "").startswith("application/json"):
        problems.append(f"content-type {resp.headers.get('content-type')!r} is not JSON")
        return problems
    try:
        err = resp.json()["error"]
    except Exception:
        problems.append(f"not an error document: {resp.text[:200]}")
        return problems
    if case.codes and err.get("code") not in case.codes:
        problems.append(f"code {err.get('code')!r}, expected one of {case.codes}")
    if not err.get("message") or not err.get("request_id"):
        problems.append("error document lacks message or request_id")
    if err.get("retryable") is not (resp.status_code == 503):
        problems.append(f"retryable is {err.get('retryable')!r} on a {resp.status_code}")
    return problems


# ----------------------------------------------------------------------------------------------
# WebSocket cases


def frame(image: Optional[bytes] = None, depth: Optional[bytes] = None, seq: int = 0) -> bytes:
    blobs = {"image": png() if image is None else image}
    if depth is not None:
        blobs["depth"] = depth
    return wire.pack({"seq": seq, "frame_id": f"f{seq}", "stamp": 1.0 + seq}, blobs, magic=wire.FRAME_MAGIC)


@dataclass
class WsCase:
    """``config`` is the first message (text str or bytes); ``then`` are messages after ``ready``
    (None when the config itself must be refused). ``codes``: the acceptable error code."""

    name: str
    config: Any
    codes: tuple[str, ...]
    then: Optional[Callable[[], Any]] = None
    headers: dict = field(default_factory=dict)  # of the handshake
    own_origin: bool = False  # the handshake carries the server's own origin (``Origin`` = its ``Host``)
    denied: Optional[int] = None  # the handshake itself is refused with this HTTP status (and ``codes``)
    max_s: Optional[float] = None  # the reply to ``then`` comes within this (as :attr:`Case.max_s`)
    max_rss_mb: Optional[float] = None
    settings: dict = field(default_factory=dict)
    note: str = ""


_OK_CONFIG = orjson.dumps({"outputs": ["mask"], "deadline_ms": 30000}).decode()


def ws_cases() -> list[WsCase]:
    return [
        # refused at the config: error message, then the socket is closed
        WsCase("ws_config_binary", b"\x00\x01binary", ("bad_config",)),
        WsCase("ws_config_not_json", "{not json", ("bad_config",)),
        WsCase("ws_config_json_array", "[1, 2, 3]", ("bad_config",)),
        WsCase("ws_config_unknown_key", orjson.dumps({"outputs": ["mask"], "evil": 1}).decode(), ("bad_config",)),
        WsCase("ws_config_unknown_output", orjson.dumps({"outputs": ["xray"]}).decode(), ("bad_outputs",)),
        WsCase("ws_config_points_no_intrinsics", orjson.dumps({"outputs": ["points"]}).decode(),
               ("intrinsics_required",)),
        WsCase("ws_config_negative_deadline", orjson.dumps({"deadline_ms": -5}).decode(), ("bad_timeout",)),
        WsCase("ws_config_bad_intrinsics", orjson.dumps({"intrinsics": [1, 2]}).decode(), ("bad_intrinsics",)),
        # accepted session, then a bad message: an error reply, the session stays usable
        WsCase("ws_frame_wrong_magic", _OK_CONFIG, ("bad_frame",), then=lambda: b"JUNK" + b"\x00" * 64),
        WsCase("ws_frame_too_short", _OK_CONFIG, ("bad_frame",), then=lambda: b"SLF1"),
        WsCase("ws_frame_header_length_lies", _OK_CONFIG, ("bad_frame",),
               then=lambda: b"SLF1" + struct.pack("<I", 1 << 30) + b"{}"),
        WsCase("ws_frame_header_not_json", _OK_CONFIG, ("bad_frame",),
               then=lambda: b"SLF1" + struct.pack("<I", 5) + b"{{{{{"),
        WsCase("ws_frame_blob_outside_body", _OK_CONFIG, ("bad_frame",),
               then=lambda: (lambda h: b"SLF1" + struct.pack("<I", len(h)) + h)(
                   orjson.dumps({"seq": 1, "blobs": {"image": {"offset": 0, "length": 10_000}}}))),
        WsCase("ws_frame_seq_outside_int64", _OK_CONFIG, ("bad_frame",),
               then=lambda: (lambda h: b"SLF1" + struct.pack("<I", len(h)) + h)(
                   b'{"seq": 18446744073709551616, "blobs": {}}')),
        WsCase("ws_frame_seq_an_object", _OK_CONFIG, ("bad_frame",),
               then=lambda: wire.pack({"seq": {"a": 1}}, {"image": png()}, magic=wire.FRAME_MAGIC)),
        WsCase("ws_config_bad_fusion", orjson.dumps({"fusion": "average"}).decode(), ("bad_parameter",)),
        WsCase("ws_frame_no_image", _OK_CONFIG, ("bad_frame",),
               then=lambda: wire.pack({"seq": 3}, {"depth": b"x"}, magic=wire.FRAME_MAGIC)),
        WsCase("ws_frame_garbage_image", _OK_CONFIG, ("unsupported_format",),
               then=lambda: frame(image=b"not an image at all")),
        WsCase("ws_frame_depth_wrong_size", orjson.dumps({"deadline_ms": 30000}).decode(),
               ("shape_mismatch", "bad_depth"), then=lambda: frame(depth=depth_png16(24, 32))),
        WsCase("ws_text_not_json", _OK_CONFIG, ("bad_frame",), then=lambda: "{{ nope"),
        WsCase("ws_text_unknown_type", _OK_CONFIG, ("bad_frame",), then=lambda: '{"type": "reboot"}'),
        WsCase("ws_text_json_array", _OK_CONFIG, ("bad_frame",), then=lambda: "[1, 2]"),
        WsCase("ws_text_huge_type", _OK_CONFIG, ("bad_frame",), then=lambda: orjson.dumps({"type": "x" * 100_000}).decode()),
        # --- issue 26
        WsCase("ws_frame_blob_table_overlapping", _OK_CONFIG, ("bad_frame",),
               then=lambda: bombs.overlapping_blob_frame(png(), copies=300), max_s=1.0, max_rss_mb=60,
               note="one 1 MB range named 300 times: used to be copied 300 times on the event loop (+300 MB)"),
        WsCase("ws_frame_blobs_overlap_partly", _OK_CONFIG, ("bad_frame",),
               then=lambda: (lambda h: b"SLF1" + struct.pack("<I", len(h)) + h + png())(orjson.dumps(
                   {"seq": 1, "blobs": {"image": {"offset": 0, "length": len(png())},
                                        "depth": {"offset": 10, "length": 20}}}))),
        WsCase("ws_config_deadline_true", orjson.dumps({"deadline_ms": True}).decode(), ("bad_timeout",),
               note="JSON true used to be taken as 1 ms"),
        WsCase("ws_config_deadline_a_string", orjson.dumps({"deadline_ms": "7000"}).decode(), ("bad_timeout",)),
        WsCase("ws_config_depth_scale_true", orjson.dumps({"depth_scale": True}).decode(), ("bad_depth_scale",)),
        WsCase("ws_config_intrinsics_booleans", orjson.dumps({"intrinsics": [True, True, 1, 1]}).decode(),
               ("bad_intrinsics",)),
        WsCase("ws_config_intrinsics_strings", orjson.dumps({"intrinsics": ["500", "500", "32", "24"]}).decode(),
               ("bad_intrinsics",)),
        WsCase("ws_config_tiny_focal", orjson.dumps({"outputs": ["points"],
                                                     "intrinsics": [1e-308, 1e-308, 32, 24]}).decode(),
               ("bad_intrinsics",)),
        WsCase("ws_frame_seq_true", _OK_CONFIG, ("bad_frame",),
               then=lambda: wire.pack({"seq": True}, {"image": png()}, magic=wire.FRAME_MAGIC)),
        WsCase("ws_frame_seq_a_string", _OK_CONFIG, ("bad_frame",),
               then=lambda: wire.pack({"seq": "7"}, {"image": png()}, magic=wire.FRAME_MAGIC)),
        WsCase("ws_frame_stamp_a_string", _OK_CONFIG, ("bad_frame",),
               then=lambda: wire.pack({"seq": 1, "stamp": "1.5"}, {"image": png()}, magic=wire.FRAME_MAGIC)),
        WsCase("ws_origin_cross_site", _OK_CONFIG, ("origin_not_allowed",), headers={"Origin": "http://evil.example"},
               denied=403, note="cross-site WebSocket hijacking: any page could open sessions"),
        WsCase("ws_origin_lookalike", _OK_CONFIG, ("origin_not_allowed",),
               headers={"Origin": ALLOWED_ORIGIN + ".evil.example"}, denied=403),
        WsCase("ws_origin_allowed_by_cors", _OK_CONFIG, ("bad_frame",), headers={"Origin": ALLOWED_ORIGIN},
               then=lambda: "{{ nope", settings=CORPUS_SETTINGS, note="an origin SILICA_CORS_ORIGINS names: a session"),
        WsCase("ws_origin_same_site", _OK_CONFIG, ("bad_frame",), own_origin=True, then=lambda: "{{ nope",
               note="the service's own page (Origin = Host): a session"),
    ]


# ----------------------------------------------------------------------------------------------
# raw-socket cases: what the connection layer (app/http/connection.py) answers, sent with
# silica_harness.rawhttp.exchange (no HTTP library would send them)

#: the connection settings the raw cases are written for (tests start the app with them)
RAW_SETTINGS = dict(header_timeout_s=1.5, body_timeout_s=2.0, keepalive_timeout_s=1.0, max_header_bytes=8192)


def http_head(method: str, path: str, headers: Optional[dict] = None, version: str = "HTTP/1.1") -> bytes:
    lines = [f"{method} {path} {version}", "Host: corpus"] + [f"{k}: {v}" for k, v in (headers or {}).items()]
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1")


def _multipart_request(extra_headers: Optional[dict] = None) -> bytes:
    body = _multipart_bytes([("image", "a.png", png())])
    return http_head("POST", "/v1/predict", {"Content-Type": f"multipart/form-data; boundary={_BOUNDARY}",
                                             "Content-Length": len(body), **(extra_headers or {})}) + body


def _png_request(body: Optional[bytes] = None, length: Optional[int] = None) -> bytes:
    body = png() if body is None else body
    return http_head("POST", "/v1/predict", {"Content-Type": "image/png",
                                             "Content-Length": len(body) if length is None else length}) + body


def _huge_header_line(total: int = 32 * 1024 * 1024, chunk: int = 256 * 1024):
    """A 32 MB header line, sent in chunks (the server answers long before the end)."""
    def gen():
        yield b"GET /healthz HTTP/1.1\r\nHost: corpus\r\nX-Huge: "
        sent = 0
        while sent < total:
            yield b"a" * chunk
            sent += chunk
        yield b"\r\n\r\n"
    return gen


_WS_HEADERS = {"Upgrade": "websocket", "Connection": "Upgrade", "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
               "Sec-WebSocket-Version": "13"}


@dataclass
class RawCase:
    """One raw-socket request and its contract answer. ``expect`` None: the connection is closed without an
    answer. ``waits_for``: the setting (of :data:`RAW_SETTINGS`) whose time passes before the answer; without
    it the answer must come at once."""

    name: str
    request: Callable[[], Any]  # bytes, or an iterable of chunks
    expect: Any  # a status, a tuple of acceptable ones, or None
    codes: tuple[str, ...] = ()
    half_close: bool = False
    pace_s: float = 0.0
    waits_for: Optional[str] = None
    note: str = ""
    #: pipelined requests: the status of every answer, in order (``expect`` is the last one's)
    expect_all: tuple[int, ...] = ()
    no_body: bool = False  # a HEAD: headers only

    @property
    def statuses(self) -> tuple:
        return self.expect if isinstance(self.expect, tuple) else (self.expect,)


def raw_cases() -> list[RawCase]:
    H_ = http_head
    cases = [
        # --- a half-close is not a disconnect: a complete request is answered
        RawCase("half_closed_after_multipart_predict", _multipart_request, 200, half_close=True,
                note="shutdown(SHUT_WR) after a complete request, as nc -N does: used to be dropped as 499"),
        RawCase("half_closed_after_raw_png_predict", _png_request, 200, half_close=True),
        RawCase("half_closed_after_get_healthz", lambda: H_("GET", "/healthz"), 200, half_close=True),
        RawCase("half_closed_http10_get", lambda: H_("GET", "/healthz", version="HTTP/1.0"), 200, half_close=True),
        # ... an incomplete one can never be completed
        RawCase("half_closed_mid_body", lambda: _png_request(length=len(png()) * 2), 400, ("bad_request",),
                half_close=True),
        RawCase("half_closed_mid_head", lambda: b"GET /healthz HTTP/1.1\r\nHost: corp", 400, ("bad_request",),
                half_close=True),
        # --- timeouts: bodies and heads that never finish, silent connections
        RawCase("content_length_longer_than_body", lambda: _png_request(length=len(png()) + 1000), 408,
                ("request_timeout",), waits_for="body_timeout_s", note="used to wait forever"),
        RawCase("body_trickled", lambda: (_png_request(b"", length=1000), *[b"\x00"] * 200), 408,
                ("request_timeout",), pace_s=0.05, waits_for="body_timeout_s"),
        RawCase("head_never_finished", lambda: b"GET /healthz HTTP/1.1\r\nHost: corpus\r\n", 408,
                ("request_timeout",), waits_for="header_timeout_s"),
        RawCase("head_trickled", lambda: iter([bytes([c]) for c in b"GET /healthz HTTP/1.1\r\nX-Slow: " + b"a" * 500]),
                408, ("request_timeout",), pace_s=0.02, waits_for="header_timeout_s",
                note="one byte every 20 ms: activity does not extend the head's deadline"),
        RawCase("silent_connection", lambda: b"", None, waits_for="header_timeout_s",
                note="connects and sends nothing: closed, no answer"),
        # --- head size
        RawCase("header_line_32mb", _huge_header_line(), 431, ("headers_too_large",),
                note="used to be answered 200"),
        RawCase("many_headers_over_limit", lambda: H_("GET", "/healthz", {f"X-H{i}": "v" * 16 for i in range(400)}),
                431, ("headers_too_large",)),
        RawCase("head_just_under_limit", lambda: H_("GET", "/healthz", {"X-Pad": "p" * 7000, "Connection": "close"}),
                200),
        # --- malformed framing: the parser's 400, as the JSON error document
        RawCase("malformed_request_line", lambda: b"THIS IS NOT HTTP\r\n\r\n", 400, ("bad_request",)),
        RawCase("malformed_header_line", lambda: b"GET /healthz HTTP/1.1\r\nHost corpus\r\n\r\n", 400,
                ("bad_request",)),
        RawCase("nul_in_header_value", lambda: b"GET /healthz HTTP/1.1\r\nHost: co\x00rpus\r\n\r\n", 400,
                ("bad_request",)),
        RawCase("bad_chunk_size", lambda: H_("POST", "/v1/predict", {"Content-Type": "image/png",
                                                                     "Transfer-Encoding": "chunked"}) + b"zz\r\n",
                400, ("bad_request",)),
        RawCase("content_length_not_a_number", lambda: H_("POST", "/v1/predict", {"Content-Type": "image/png",
                                                                                  "Content-Length": "12abc"}),
                400, ("bad_request",)),
        RawCase("content_length_and_chunked", lambda: H_("POST", "/v1/predict", {
            "Content-Type": "image/png", "Content-Length": "5", "Transfer-Encoding": "chunked"}) + b"0\r\n\r\n",
                400, ("bad_request", "empty_payload"),
                note="request smuggling: httptools refuses it; h11 reads it chunked (RFC 9112), an empty body"),
        RawCase("two_content_lengths", lambda: H_("POST", "/v1/predict", {"Content-Type": "image/png"})[:-2]
                + b"Content-Length: 3\r\nContent-Length: 4\r\n\r\nabcd", 400, ("bad_request",)),
        # --- WebSocket handshakes the app does not take: a 404 JSON error, not an empty 403
        RawCase("ws_unknown_path", lambda: H_("GET", "/v1/nothing-here", _WS_HEADERS), 404, ("not_found",)),
        RawCase("ws_upgrade_on_predict", lambda: H_("GET", "/v1/predict", _WS_HEADERS), 404, ("not_found",)),
        # --- issue 26
        RawCase("pipelined_get_then_malformed_line", lambda: H_("GET", "/healthz") + b"THIS IS NOT HTTP\r\n\r\n",
                400, ("bad_request",), expect_all=(200, 400),
                note="httptools: only the 400 came back (the first answer lost, a traceback logged)"),
        RawCase("pipelined_get_then_bad_chunked_body", lambda: H_("GET", "/healthz") + H_(
            "POST", "/v1/predict", {"Content-Type": "image/png", "Transfer-Encoding": "chunked"}) + b"zz\r\n",
                400, ("bad_request",), expect_all=(200, 400)),
        RawCase("pipelined_two_gets_then_malformed_header", lambda: H_("GET", "/healthz") + H_("GET", "/readyz")
                + b"GET /healthz HTTP/1.1\r\nHost corpus\r\n\r\n", 400, ("bad_request",), expect_all=(200, 200, 400)),
        RawCase("method_unknown_token", lambda: H_("FROBNICATE", "/healthz", {"Connection": "close"}), (400, 405),
                ("bad_request", "method_not_allowed"),
                note="h11 takes any token as a method (405), httptools only the registered ones (400)"),
        RawCase("head_healthz", lambda: H_("HEAD", "/healthz", {"Connection": "close"}), 200, no_body=True),
        RawCase("ws_handshake_cross_site_origin", lambda: H_("GET", "/v1/stream", {
            **_WS_HEADERS, "Origin": "http://evil.example", "Connection": "Upgrade"}), 403, ("origin_not_allowed",),
                note="cross-site WebSocket hijacking: refused at the handshake"),
    ]
    names = [c.name for c in cases]
    assert len(names) == len(set(names)), "case names must be unique"
    return cases


def check_raw(case: RawCase, reply, *, slack_s: float = 5.0, settings: Optional[dict] = None) -> list[str]:
    """What is wrong with ``reply`` (:class:`silica_harness.rawhttp.RawReply`) for ``case`` (empty = as the
    contract says); ``settings``: the server's connection settings (default :data:`RAW_SETTINGS`)."""
    settings = settings or RAW_SETTINGS
    problems = []
    if reply.timed_out:
        problems.append(f"no answer and not closed after {reply.elapsed_s} s")
    if case.expect_all:  # pipelined: every answer in order; the last one is checked below
        from .rawhttp import RawReply, parse_responses

        answers = parse_responses(reply.raw)
        if tuple(a[0] for a in answers) != case.expect_all:
            problems.append(f"answers {[a[0] for a in answers]}, expected {list(case.expect_all)}: "
                            f"{reply.raw[:400]!r}")
        if answers:
            reply = RawReply(*answers[-1], elapsed_s=reply.elapsed_s, closed=reply.closed, raw=reply.raw)
    if case.expect is None:
        if reply.status is not None:
            problems.append(f"answered {reply.status}, expected a close without an answer")
    elif reply.status not in case.statuses:
        problems.append(f"status {reply.status}, expected {case.expect}: {reply.body[:200]!r}")
    if case.no_body and reply.body:
        problems.append(f"a body where none may be: {reply.body[:100]!r}")
    wait = settings[case.waits_for] if case.waits_for else 0.0
    if reply.elapsed_s > wait + slack_s:
        problems.append(f"took {reply.elapsed_s} s, more than {wait} s + {slack_s} s")
    if case.waits_for and reply.elapsed_s < wait * 0.9:
        problems.append(f"answered after {reply.elapsed_s} s, before its {case.waits_for} ({wait} s)")
    if case.expect is None or reply.status is None:
        return problems
    if reply.status >= 400 and not case.no_body:
        if not reply.headers.get("content-type", "").startswith("application/json"):
            problems.append(f"content-type {reply.headers.get('content-type')!r} is not JSON: {reply.body[:200]!r}")
            return problems
        try:
            err = reply.json()["error"]
        except Exception:
            problems.append(f"not an error document: {reply.body[:200]!r}")
            return problems
        if case.codes and err.get("code") not in case.codes:
            problems.append(f"code {err.get('code')!r}, expected one of {case.codes}")
        if not err.get("message") or not err.get("request_id"):
            problems.append("error document lacks message or request_id")
        if err.get("retryable") is not (reply.status == 503):
            problems.append(f"retryable is {err.get('retryable')!r} on a {reply.status}")
    return problems
