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

# the size of the regular test image: small so the tiny model stays cheap on CPU
H, W = 48, 64
#: the service limit the corpus is built for (tests start the app with this SILICA_MAX_UPLOAD_BYTES)
CORPUS_MAX_UPLOAD = 2 * 1024 * 1024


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

    kind: ``multipart`` (files + data), ``raw`` (``body`` with ``content_type``), ``get``.
    expect: the status; codes: acceptable error codes (None = any JSON error doc; unused for 200).
    size: for 200, the expected ``(height, width)`` of the outputs.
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

    @property
    def valid(self) -> bool:
        return self.expect == 200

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
    if case.kind == "get":
        return client.get(case.path, headers=headers, **kw)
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
    expect: Optional[int]
    codes: tuple[str, ...] = ()
    half_close: bool = False
    pace_s: float = 0.0
    waits_for: Optional[str] = None
    note: str = ""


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
    if case.expect is None:
        if reply.status is not None:
            problems.append(f"answered {reply.status}, expected a close without an answer")
    elif reply.status != case.expect:
        problems.append(f"status {reply.status}, expected {case.expect}: {reply.body[:200]!r}")
    wait = settings[case.waits_for] if case.waits_for else 0.0
    if reply.elapsed_s > wait + slack_s:
        problems.append(f"took {reply.elapsed_s} s, more than {wait} s + {slack_s} s")
    if case.waits_for and reply.elapsed_s < wait * 0.9:
        problems.append(f"answered after {reply.elapsed_s} s, before its {case.waits_for} ({wait} s)")
    if case.expect is None or reply.status is None:
        return problems
    if case.expect >= 400:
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
