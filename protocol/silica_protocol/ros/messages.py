"""``sensor_msgs`` <-> numpy: ``Image``, ``CompressedImage`` (``compressedDepth`` too), ``CameraInfo`` and
``PointCloud2``.

Messages are read by field name, so rosbags' messages and rclpy's both work (a ROS 1 ``CameraInfo``'s
upper-case ``D K R P`` too). What is built comes back as plain dicts of field values (``header`` is a
:class:`Header`); :func:`build_message` turns them into rosbags' or rclpy's message classes.

Depth follows REP 118: ``16UC1`` millimetres with 0 invalid, ``32FC1`` metres with NaN invalid. Arrays in
metres are float32 with NaN invalid, as everywhere in ``silica_core``.

Camera models honoured here: a pinhole ``K`` with no distortion (``plumb_bob`` / ``rational_polynomial`` whose
coefficients are all zero, or an empty ``D``); non-zero ``plumb_bob`` / ``rational_polynomial`` images are
undistorted first (:mod:`.undistort`, called by :func:`silica_protocol.ros.frames.read_frame`). ``equidistant``
(fisheye even with zero coefficients) and any other model are refused unless the images are rectified
(``rectified=True``), in which case the projection matrix ``P`` is used and ``D`` does not apply.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Callable, Mapping, Optional

import numpy as np

from silica_protocol.errors import InputError
from silica_protocol.maths.geometry import Intrinsics, valid_depth
from silica_protocol.wire import codecs

#: colour ``Image`` encodings read: channels, and the order that makes them RGB
COLOR_ENCODINGS = {"rgb8": (3, (0, 1, 2)), "bgr8": (3, (2, 1, 0)), "rgba8": (4, (0, 1, 2)),
                   "bgra8": (4, (2, 1, 0)), "mono8": (1, (0, 0, 0))}
#: depth ``Image`` encodings (REP 118) and their dtypes
DEPTH_ENCODINGS = {"16UC1": np.dtype("uint16"), "32FC1": np.dtype("float32")}
#: encodings this module writes (and their channels)
OUTPUT_ENCODINGS = {"mono8": np.dtype("uint8"), "rgb8": np.dtype("uint8"), **DEPTH_ENCODINGS}
_CHANNELS = {"rgb8": 3}
#: distortion models that are a plain pinhole when every coefficient is zero
PINHOLE_MODELS = ("", "plumb_bob", "rational_polynomial")
#: ``sensor_msgs/PointField`` FLOAT32
FLOAT32 = 7
#: compressed_depth_image_transport's header before the PNG: int32 format, float32 depthParam[2]
_CONFIG_HEADER = struct.Struct("<iff")


@dataclass(frozen=True)
class Header:
    """A ``std_msgs/Header``: stamp and frame id."""

    sec: int
    nanosec: int
    frame_id: str

    @classmethod
    def of(cls, header) -> "Header":
        return cls(int(header.stamp.sec), int(header.stamp.nanosec), str(header.frame_id))

    @property
    def ns(self) -> int:
        return self.sec * 1_000_000_000 + self.nanosec

    @property
    def seconds(self) -> float:
        return self.sec + self.nanosec * 1e-9


def _u8(data) -> np.ndarray:
    """A message's ``uint8[]`` (numpy array, bytes, array.array or list) as a flat uint8 array."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8) if data.dtype.itemsize == 1 else data.astype(np.uint8).reshape(-1)
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except TypeError:
        return np.asarray(data, dtype=np.uint8).reshape(-1)


def _pixels(msg, dtype: np.dtype, channels: int, what: str) -> np.ndarray:
    """An ``Image``'s data as ``[H, W, C]`` of ``dtype`` (row padding and byte order handled)."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise InputError(f"{what} image has zero size ({w}x{h})", code="bad_image")
    row = w * channels * dtype.itemsize
    data = _u8(msg.data)
    if step < row:
        raise InputError(f"{what} image step {step} is less than width x bytes per pixel = {w} x "
                         f"{channels * dtype.itemsize} = {row} ({msg.encoding})", code="bad_image")
    if data.size != step * h:
        raise InputError(f"{what} image data has {data.size} bytes but step x height = {step} x {h} = {step * h}",
                         code="bad_image")
    rows = np.ascontiguousarray(data.reshape(h, step)[:, :row])
    order = ">" if msg.is_bigendian else "<"
    return rows.view(dtype.newbyteorder(order)).reshape(h, w, channels).astype(dtype)


def image_to_rgb(msg) -> np.ndarray:
    """A colour ``Image`` -> ``[H, W, 3]`` uint8 RGB."""
    enc = str(msg.encoding)
    if enc not in COLOR_ENCODINGS:
        raise InputError(f"colour image encoding {enc!r} is not supported; use one of "
                         f"{', '.join(COLOR_ENCODINGS)}", code="bad_encoding")
    channels, order = COLOR_ENCODINGS[enc]
    px = _pixels(msg, np.dtype("uint8"), channels, "colour")
    return np.ascontiguousarray(px[..., list(order)])


def compressed_to_rgb(msg) -> np.ndarray:
    """A colour ``CompressedImage`` (JPEG or PNG, e.g. ``"bgr8; jpeg compressed bgr8"``) -> ``[H, W, 3]`` RGB."""
    fmt = str(msg.format)
    if "compresseddepth" in fmt.lower():
        raise InputError(f"colour topic carries compressedDepth ({fmt!r}): that is a depth image",
                         code="bad_encoding")
    try:
        return codecs.decode_image(_u8(msg.data).tobytes(), formats=("JPEG", "PNG"))
    except InputError as exc:
        raise type(exc)(f"colour CompressedImage ({fmt!r}): {exc}", code=exc.code) from exc


def color_to_rgb(msg) -> np.ndarray:
    """``Image`` or ``CompressedImage`` -> ``[H, W, 3]`` uint8 RGB."""
    return image_to_rgb(msg) if hasattr(msg, "encoding") else compressed_to_rgb(msg)


def depth_image_to_metres(msg) -> tuple[np.ndarray, str]:
    """A depth ``Image`` (``16UC1`` mm or ``32FC1`` m) -> (float32 metres with NaN invalid, encoding)."""
    enc = str(msg.encoding)
    if enc not in DEPTH_ENCODINGS:
        raise InputError(f"depth image encoding {enc!r} is not supported; use 16UC1 (millimetres) or 32FC1 "
                         "(metres), REP 118", code="bad_encoding")
    px = _pixels(msg, DEPTH_ENCODINGS[enc], 1, "depth")[..., 0]
    return _metres(px, enc), enc


def _metres(values: np.ndarray, encoding: str) -> np.ndarray:
    m = values.astype(np.float32) / np.float32(1000.0) if encoding == "16UC1" else values.astype(np.float32)
    m[~valid_depth(m)] = np.nan
    return m


def compressed_depth_to_metres(msg) -> tuple[np.ndarray, str]:
    """A ``compressedDepth`` ``CompressedImage`` (compressed_depth_image_transport, PNG) -> (metres, encoding).

    The data is a 12-byte header (int32 format, float32 depthParam[2]) then a 16-bit PNG: the millimetres
    for ``16UC1``, or quantised inverse depth for ``32FC1`` (depth = a / (q - b), q = 0 invalid). RVL is refused.
    """
    fmt = str(msg.format)
    enc, _, method = (s.strip() for s in fmt.partition(";"))
    if not method.startswith("compressedDepth"):
        raise InputError(f"depth CompressedImage format {fmt!r} is not compressedDepth: compressed depth must come "
                         "from compressed_depth_image_transport ('16UC1; compressedDepth png')", code="bad_encoding")
    if method not in ("compressedDepth", "compressedDepth png"):
        raise InputError(f"compressedDepth method {method!r} is not supported: only PNG is decoded (set the "
                         "publisher's format parameter to png)", code="bad_encoding")
    if enc not in DEPTH_ENCODINGS:
        raise InputError(f"compressedDepth encoding {enc!r} is not supported; use 16UC1 or 32FC1", code="bad_encoding")
    data = _u8(msg.data).tobytes()
    if len(data) <= _CONFIG_HEADER.size:
        raise InputError(f"compressedDepth data is {len(data)} bytes: no room for its 12-byte header and a PNG",
                         code="bad_image")
    _, a, b = _CONFIG_HEADER.unpack_from(data)
    try:
        units = codecs.decode_depth_png16(data[_CONFIG_HEADER.size:], 1.0)  # raw PNG values, NaN where 0
    except InputError as exc:
        raise type(exc)(f"compressedDepth ({fmt!r}): {exc}", code=exc.code) from exc
    if enc == "16UC1":
        return _metres(np.nan_to_num(units), enc), enc
    if not (np.isfinite(a) and np.isfinite(b) and a != 0):
        raise InputError(f"compressedDepth 32FC1 header has unusable quantisation parameters ({a}, {b})",
                         code="bad_image")
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = (np.float32(a) / (units - np.float32(b))).astype(np.float32)
    return _metres(depth, enc), enc


def depth_to_metres(msg) -> tuple[np.ndarray, str]:
    """Depth ``Image`` or ``compressedDepth`` ``CompressedImage`` -> (float32 metres, NaN invalid; encoding)."""
    return depth_image_to_metres(msg) if hasattr(msg, "encoding") else compressed_depth_to_metres(msg)


def _field(msg, *names):
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise InputError(f"camera info has no field {names[0]!r}", code="bad_camera_info")


def camera_info_to_intrinsics(info, image_hw: tuple[int, int], *, rectified: bool = False) -> Intrinsics:
    """``CameraInfo`` -> pinhole :class:`Intrinsics` for an image of ``image_hw`` (binning and ROI applied).

    ``K`` is used, and only without distortion; ``rectified=True`` uses ``P`` (the images are rectified,
    ``D`` describes the raw camera). Anything else is refused with the reason.
    """
    if info is None:
        raise InputError("no camera info for this frame", code="missing_camera_info")
    model = str(_field(info, "distortion_model"))
    if rectified:
        p = np.asarray(_field(info, "p", "P"), dtype=np.float64).reshape(-1)
        if p.size != 12:
            raise InputError(f"camera info P has {p.size} values, not 12", code="bad_camera_info")
        fx, skew, cx, fy, cy = p[0], p[1], p[2], p[5], p[6]
        name = "P"
    else:
        k = np.asarray(_field(info, "k", "K"), dtype=np.float64).reshape(-1)
        if k.size != 9:
            raise InputError(f"camera info K has {k.size} values, not 9", code="bad_camera_info")
        fx, skew, cx, fy, cy = k[0], k[1], k[2], k[4], k[5]
        name = "K"
        d = np.asarray(_field(info, "d", "D"), dtype=np.float64).reshape(-1)
        if np.any(d != 0):
            raise InputError(f"camera info has {model or 'unnamed'} distortion with non-zero coefficients "
                             f"{[round(float(x), 6) for x in d]}: the image is not a pinhole image and only "
                             "plumb_bob and rational_polynomial are undistorted here. Use rectified images and their "
                             "P (--rectified)",
                             code="unsupported_distortion")
        if model not in PINHOLE_MODELS:
            raise InputError(f"camera info distortion model {model!r} is not a pinhole (only plumb_bob / "
                             "rational_polynomial with zero coefficients are): use rectified images and their P "
                             "(--rectified)", code="unsupported_distortion")
    if not (fx > 0 and fy > 0):
        raise InputError(f"camera info {name} has fx={fx:g}, fy={fy:g}: the camera is not calibrated",
                         code="bad_camera_info")
    if skew != 0:
        raise InputError(f"camera info {name} has skew {skew:g}: only zero skew is supported", code="bad_camera_info")
    bx, by = max(int(info.binning_x), 1), max(int(info.binning_y), 1)
    roi = info.roi
    x0, y0 = int(roi.x_offset), int(roi.y_offset)
    full_w = int(roi.width) or int(info.width)
    full_h = int(roi.height) or int(info.height)
    h, w = image_hw
    if full_w and full_h and (full_w // bx, full_h // by) != (w, h):
        raise InputError(f"camera info describes a {full_w // bx}x{full_h // by} image but the colour image is "
                         f"{w}x{h}: the info must be the colour camera's", code="shape_mismatch")
    intr = Intrinsics(float(fx / bx), float(fy / by), float((cx - x0) / bx), float((cy - y0) / by))
    intr.check_image(h, w)
    return intr


def image_fields(header: Header, array: np.ndarray, encoding: str) -> dict:
    """An array -> ``Image`` fields in ``encoding`` (``mono8``, ``16UC1``, ``32FC1``: [H, W]; ``rgb8``:
    [H, W, 3]), little-endian, no padding."""
    if encoding not in OUTPUT_ENCODINGS:
        raise InputError(f"cannot write encoding {encoding!r}; one of {', '.join(OUTPUT_ENCODINGS)}",
                         code="bad_encoding")
    a = np.asarray(array)
    channels = _CHANNELS.get(encoding, 1)
    if a.ndim != (3 if channels > 1 else 2) or (channels > 1 and a.shape[2] != channels):
        want = f"[H, W, {channels}]" if channels > 1 else "2-D [H, W]"
        raise InputError(f"{encoding} image array must be {want}, got shape {a.shape}", code="bad_image")
    dt = OUTPUT_ENCODINGS[encoding].newbyteorder("<")
    data = np.ascontiguousarray(a, dtype=dt).view(np.uint8).reshape(-1)
    h, w = a.shape[:2]
    return {"header": header, "height": h, "width": w, "encoding": encoding, "is_bigendian": 0,
            "step": w * channels * dt.itemsize, "data": data}


def mask_fields(header: Header, mask: np.ndarray) -> dict:
    """Boolean glass mask -> ``mono8`` fields, 255 = glass, 0 = not."""
    return image_fields(header, np.where(np.asarray(mask, dtype=bool), 255, 0).astype(np.uint8), "mono8")


def encode_depth(metres: np.ndarray, encoding: str) -> np.ndarray:
    """Metres (NaN / <= 0 invalid) -> REP 118 values: ``16UC1`` rounded mm with 0 invalid (beyond 65.535 m
    too), ``32FC1`` float32 m with NaN invalid."""
    m = np.asarray(metres, dtype=np.float64)
    ok = valid_depth(m)
    if encoding == "16UC1":
        mm = np.rint(np.where(ok, m, 0.0) * 1000.0)
        mm[mm > 65535] = 0
        return mm.astype(np.uint16)
    if encoding == "32FC1":
        return np.where(ok, m, np.nan).astype(np.float32)
    raise InputError(f"depth encoding must be 16UC1 or 32FC1, not {encoding!r}", code="bad_encoding")


def published_metres(metres: np.ndarray, encoding: str) -> np.ndarray:
    """The metres a reader gets back from :func:`encode_depth` (mm rounding and the 16-bit range applied)."""
    return _metres(encode_depth(metres, encoding), encoding)


def depth_fields(header: Header, metres: np.ndarray, encoding: str) -> dict:
    """Metric depth -> ``Image`` fields in ``16UC1`` (mm) or ``32FC1`` (m)."""
    return image_fields(header, encode_depth(metres, encoding), encoding)


def pack_rgb(colors: np.ndarray) -> np.ndarray:
    """``[N, 3]`` uint8 RGB -> PCL's packed ``rgb`` float32: the bits of ``0x00RRGGBB`` (what RViz and PCL read)."""
    c = np.asarray(colors, dtype=np.uint32)
    return ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype("<u4").view("<f4")


def pointcloud_fields(header: Header, points: np.ndarray, colors: Optional[np.ndarray] = None) -> dict:
    """``[N, 3]`` points -> an unorganised ``PointCloud2``: x y z float32 (point_step 12, dense), and with
    ``colors`` (``[N, 3]`` uint8 RGB) a packed ``rgb`` float32 field at offset 12 (point_step 16)."""
    p = np.asarray(points, dtype="<f4")
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"points must be [N, 3], got {p.shape}", code="bad_points")
    n = len(p)
    names = "xyz" if colors is None else ("x", "y", "z", "rgb")
    if colors is not None:
        if np.shape(colors) != (n, 3):
            raise InputError(f"colors must be [N, 3] for {n} points, got {np.shape(colors)}", code="bad_points")
        p = np.concatenate([p, pack_rgb(colors)[:, None]], axis=1)
    step = 4 * len(names)
    fields = [{"name": name, "offset": 4 * i, "datatype": FLOAT32, "count": 1} for i, name in enumerate(names)]
    return {"header": header, "height": 1, "width": n, "fields": fields, "is_bigendian": False, "point_step": step,
            "row_step": step * n, "data": np.ascontiguousarray(p).view(np.uint8).reshape(-1), "is_dense": True}


def camera_info_fields(header: Header, info) -> dict:
    """A ``CameraInfo``'s fields under a new header (ROS 1 and ROS 2 layouts read alike)."""
    roi = info.roi
    return {"header": header, "height": int(info.height), "width": int(info.width),
            "distortion_model": str(info.distortion_model),
            "d": np.asarray(_field(info, "d", "D"), dtype=np.float64).reshape(-1),
            "k": np.asarray(_field(info, "k", "K"), dtype=np.float64).reshape(9),
            "r": np.asarray(_field(info, "r", "R"), dtype=np.float64).reshape(9),
            "p": np.asarray(_field(info, "p", "P"), dtype=np.float64).reshape(12),
            "binning_x": int(info.binning_x), "binning_y": int(info.binning_y),
            "roi": {"x_offset": int(roi.x_offset), "y_offset": int(roi.y_offset), "height": int(roi.height),
                    "width": int(roi.width), "do_rectify": bool(roi.do_rectify)}}


#: numeric array fields in the dicts above (what :func:`build_message`'s ``convert`` is given)
ARRAY_FIELDS = ("data", "d", "k", "r", "p")


def build_message(types: Mapping[str, Callable], msgtype: str, fields: dict,
                  convert: Optional[Callable[[str, np.ndarray], object]] = None):
    """A ``msgtype`` message from the dicts above, with ``types`` mapping ROS type names to message classes
    (rosbags' ``typestore.types``, or rclpy's classes). ``convert(name, array)`` adapts the numeric arrays to
    what those classes take (rclpy wants ``array.array`` for sequences); by default they are passed as numpy."""
    f = dict(fields)
    h = f["header"]
    f["header"] = types["std_msgs/msg/Header"](stamp=types["builtin_interfaces/msg/Time"](sec=h.sec, nanosec=h.nanosec),
                                               frame_id=h.frame_id)
    if "fields" in f:
        f["fields"] = [types["sensor_msgs/msg/PointField"](**x) for x in f["fields"]]
    if "roi" in f:
        f["roi"] = types["sensor_msgs/msg/RegionOfInterest"](**f["roi"])
    if convert is not None:
        for name in ARRAY_FIELDS:
            if name in f:
                f[name] = convert(name, f[name])
    return types[msgtype](**f)
