"""Small RGB-D recordings made from the real shared frames with rosbags' writers, and an independent reader
of the MCAP that ``silica bag`` writes (``mcap`` + ``mcap-ros2-support``, not rosbags).

The compressedDepth payloads are built here as compressed_depth_image_transport builds them (12-byte
ConfigHeader, then a 16-bit PNG from Pillow), not with the code under test.
"""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

COLOR = "/camera/color/image_raw"
DEPTH = "/camera/aligned_depth_to_color/image_raw"
INFO = "/camera/color/camera_info"
OPTICAL = "camera_color_optical_frame"
#: long edge the model sees in these tests: at 80 px the toy model finds part of the TUM frame glass with
#: an accepted fit, none of ClearGrasp 080 and all of 130 (at 64 px every frame is all glass or none)
PROCESSING = 80
#: compressed_depth_image_transport's defaults
DEPTH_MAX, DEPTH_QUANT = 10.0, 100.0


@dataclass
class Shot:
    """One RGB-D frame: ``rgb`` uint8, ``depth_mm`` uint16 (0 invalid), pinhole fx fy cx cy."""

    rgb: np.ndarray
    depth_mm: np.ndarray
    k: tuple

    @property
    def depth_m(self) -> np.ndarray:
        d = self.depth_mm.astype(np.float32) / np.float32(1000.0)
        d[self.depth_mm == 0] = np.nan
        return d


def cleargrasp(shared: Path, frame: str) -> Shot:
    """A ClearGrasp D435 frame at 160x90 (every 8th pixel of depth; colour box-filtered)."""
    rgb = np.asarray(Image.open(shared / f"glass_gt/cleargrasp_{frame}_rgb.jpg").convert("RGB").reduce(8))
    depth = np.asarray(Image.open(shared / f"glass_gt/cleargrasp_{frame}_depth_sensor_mm.png"), dtype=np.uint16)
    return Shot(np.ascontiguousarray(rgb), np.ascontiguousarray(depth[::8, ::8]), (921 / 8, 921 / 8, 642 / 8, 359 / 8))


def tum(shared: Path) -> Shot:
    """The TUM Kinect frame at 160x120 (depth units 1/5000 m -> mm)."""
    rgb = np.asarray(Image.open(shared / "rgbd/tum_color.png").convert("RGB").reduce(4))
    raw = np.asarray(Image.open(shared / "rgbd/tum_depth_x5000.png"), dtype=np.float64)[::4, ::4]
    return Shot(np.ascontiguousarray(rgb), np.rint(raw / 5.0).astype(np.uint16), (525 / 4, 525 / 4, 319.5 / 4, 239.5 / 4))


def nyu(shared: Path) -> Shot:
    """The NYUv2 bookstore frame, 160x120, depth in mm."""
    rgb = np.asarray(Image.open(shared / "nyu/nyu_bookstore_160x120_rgb.jpg").convert("RGB"))
    depth = np.asarray(Image.open(shared / "nyu/nyu_bookstore_160x120_depth_mm.png"), dtype=np.uint16)
    return Shot(np.ascontiguousarray(rgb), depth, (129.7, 129.7, 81.4, 63.4))


def png16(values: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(values.astype(np.uint16)).save(buf, format="PNG")
    return buf.getvalue()


def compressed_depth(depth_mm: np.ndarray, encoding: str) -> tuple[bytes, np.ndarray]:
    """compressed_depth_image_transport's PNG payload for ``16UC1`` or ``32FC1`` depth, and the depth in metres
    a receiver decodes from it (32FC1 is quantised inverse depth)."""
    if encoding == "16UC1":
        mm = depth_mm.copy()
        mm[mm > DEPTH_MAX * 1000] = 0
        header = struct.pack("<iff", 0, 0.0, 0.0)
        back = mm.astype(np.float32) / np.float32(1000.0)
        back[mm == 0] = np.nan
        return header + png16(mm), back
    z = depth_mm.astype(np.float32) / np.float32(1000.0)
    a = np.float32(DEPTH_QUANT * (DEPTH_QUANT + 1.0))
    b = np.float32(1.0 - a / DEPTH_MAX)
    inv = np.zeros(z.shape, np.uint16)
    ok = (depth_mm > 0) & (z < DEPTH_MAX)
    inv[ok] = (a / z[ok] + b).astype(np.uint16)  # the C++ assigns float to unsigned short: truncation
    back = np.full(z.shape, np.nan, np.float32)
    back[inv > 0] = a / (inv[inv > 0].astype(np.float32) - b)
    return struct.pack("<iff", 0, float(a), float(b)) + png16(inv), back


@dataclass
class Recording:
    """What a test bag holds, for checking the output against."""

    path: Path
    shots: list
    color_stamps: list  # header stamps ns, one per shot (and any unpaired extras)
    depth_stamps: list
    bag_times: list  # bag time of each colour message
    sensor_m: list  # the depth a receiver decodes, metres, per shot
    color_kind: str = "rgb8"
    depth_kind: str = "16UC1"
    extra_topics: dict = field(default_factory=dict)


def _typestore(ros1: bool):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _header(ts, ns: int, frame_id: str, ros1: bool):
    t = ts.types
    stamp = t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
    if ros1:
        return t["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)
    return t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def _tf(ts, ns: int, parent: str, child: str, ros1: bool):
    t = ts.types
    tr = t["geometry_msgs/msg/Transform"](translation=t["geometry_msgs/msg/Vector3"](x=0.1, y=0.0, z=0.0),
                                          rotation=t["geometry_msgs/msg/Quaternion"](x=-0.5, y=0.5, z=-0.5, w=0.5))
    stamped = t["geometry_msgs/msg/TransformStamped"](header=_header(ts, ns, parent, ros1), child_frame_id=child,
                                                      transform=tr)
    return t["tf2_msgs/msg/TFMessage"](transforms=[stamped])


def _image(ts, hdr, arr: np.ndarray, encoding: str, *, pad: int = 0, bigendian: bool = False):
    h, w = arr.shape[:2]
    a = np.ascontiguousarray(arr.astype(arr.dtype.newbyteorder(">" if bigendian else "<")))
    rows = a.view(np.uint8).reshape(h, -1)
    if pad:
        rows = np.concatenate([rows, np.full((h, pad), 7, np.uint8)], axis=1)
    return ts.types["sensor_msgs/msg/Image"](header=hdr, height=h, width=w, encoding=encoding,
                                             is_bigendian=int(bigendian), step=rows.shape[1],
                                             data=np.ascontiguousarray(rows).reshape(-1))


def color_message(ts, hdr, rgb: np.ndarray, kind: str):
    """``rgb8`` / ``bgr8`` / ``rgba8`` / ``bgra8`` / ``mono8`` Images, or ``jpeg`` / ``png`` CompressedImages."""
    if kind in ("jpeg", "png"):
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format=kind.upper(), **({"quality": 95} if kind == "jpeg" else {}))
        fmt = f"rgb8; {kind} compressed bgr8"
        return ts.types["sensor_msgs/msg/CompressedImage"](header=hdr, format=fmt,
                                                           data=np.frombuffer(buf.getvalue(), np.uint8))
    order = {"rgb8": [0, 1, 2], "bgr8": [2, 1, 0], "rgba8": [0, 1, 2, 0], "bgra8": [2, 1, 0, 0]}
    arr = rgb[..., 0] if kind == "mono8" else rgb[..., order[kind]]
    return _image(ts, hdr, arr, kind, pad=4 if kind == "bgr8" else 0)


def depth_message(ts, hdr, depth_mm: np.ndarray, kind: str):
    """``16UC1`` / ``32FC1`` Images or ``cd16`` / ``cd32`` compressedDepth; returns (message, metres decoded)."""
    if kind == "16UC1":
        back = depth_mm.astype(np.float32) / np.float32(1000.0)
        back[depth_mm == 0] = np.nan
        return _image(ts, hdr, depth_mm, "16UC1", pad=2), back
    if kind == "32FC1":
        m = depth_mm.astype(np.float32) / np.float32(1000.0)
        m[depth_mm == 0] = np.nan
        return _image(ts, hdr, m, "32FC1"), m
    enc = {"cd16": "16UC1", "cd32": "32FC1"}[kind]
    data, back = compressed_depth(depth_mm, enc)
    msg = ts.types["sensor_msgs/msg/CompressedImage"](header=hdr, format=f"{enc}; compressedDepth png",
                                                      data=np.frombuffer(data, np.uint8))
    return msg, back


def camera_info(ts, hdr, k: tuple, hw: tuple, *, ros1: bool = False, d=(0.0, 0.0, 0.0, 0.0, 0.0),
                model: str = "plumb_bob"):
    fx, fy, cx, cy = k
    kk = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], np.float64)
    pp = np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], np.float64)
    rr = np.eye(3).reshape(-1)
    t = ts.types
    roi = t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    names = ("D", "K", "R", "P") if ros1 else ("d", "k", "r", "p")
    values = dict(zip(names, (np.array(d, np.float64), kk, rr, pp)))
    return t["sensor_msgs/msg/CameraInfo"](header=hdr, height=hw[0], width=hw[1], distortion_model=model,
                                           binning_x=0, binning_y=0, roi=roi, **values)


def write_recording(path: Path, shots: list, *, storage: str = "mcap", color: str = "rgb8", depth: str = "16UC1",
                    ros1: bool = False, t0: int = 1_700_000_000 * 10**9, period: int = 100_000_000,
                    depth_lag: int = 3_000_000, unpaired: bool = False, chatter: bool = False,
                    info_messages: bool = True, info_kwargs: dict | None = None, corrupt: bool = False,
                    tf: bool = False) -> Recording:
    """Write ``shots`` as a recording: colour, registered depth (``depth_lag`` ns later) and camera info.

    ``unpaired`` adds a colour frame with no depth near it and a depth frame with no colour near it;
    ``chatter`` adds a ``/chatter`` std_msgs/String topic (for ``--copy all``); ``corrupt`` a truncated
    colour message; ``tf`` a ``/tf_static`` (camera_link -> optical frame) and a ``/tf`` message per frame.
    """
    ts = _typestore(ros1)
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    rec = Recording(path, shots, [], [], [], [], color, depth)
    plan = [(i, t0 + i * period) for i in range(len(shots))]
    if ros1:
        from rosbags.rosbag1 import Writer as Writer1

        writer = Writer1(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3)
    ctype = "sensor_msgs/msg/CompressedImage" if color in ("jpeg", "png") else "sensor_msgs/msg/Image"
    dtype = "sensor_msgs/msg/CompressedImage" if depth.startswith("cd") else "sensor_msgs/msg/Image"
    with writer:
        cc = writer.add_connection(COLOR, ctype, typestore=ts)
        dc = writer.add_connection(DEPTH, dtype, typestore=ts)
        ic = writer.add_connection(INFO, "sensor_msgs/msg/CameraInfo", typestore=ts)
        if chatter:
            sc = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        if tf:
            tfs = writer.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=ts)
            tfc = writer.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ts)
            writer.write(tfs, t0, serialize(_tf(ts, t0, "camera_link", OPTICAL, ros1), "tf2_msgs/msg/TFMessage"))
        for i, stamp in plan:
            s = shots[i]
            hdr = _header(ts, stamp, OPTICAL, ros1)
            writer.write(cc, stamp + 1_000_000, serialize(color_message(ts, hdr, s.rgb, color), ctype))
            dmsg, back = depth_message(ts, _header(ts, stamp + depth_lag, OPTICAL, ros1), s.depth_mm, depth)
            writer.write(dc, stamp + depth_lag + 1_000_000, serialize(dmsg, dtype))
            if info_messages:
                info = camera_info(ts, hdr, s.k, s.depth_mm.shape, ros1=ros1, **(info_kwargs or {}))
                writer.write(ic, stamp + 1_000_000, serialize(info, "sensor_msgs/msg/CameraInfo"))
            if tf:
                writer.write(tfc, stamp, serialize(_tf(ts, stamp, "odom", "camera_link", ros1), "tf2_msgs/msg/TFMessage"))
            if chatter:
                writer.write(sc, stamp + 2_000_000, serialize(ts.types["std_msgs/msg/String"](data=f"frame {i}"),
                                                              "std_msgs/msg/String"))
            rec.color_stamps.append(stamp)
            rec.depth_stamps.append(stamp + depth_lag)
            rec.bag_times.append(stamp + 1_000_000)
            rec.sensor_m.append(back)
        if corrupt:
            raw = serialize(color_message(ts, _header(ts, t0 - period, OPTICAL, ros1), shots[0].rgb, color), ctype)
            writer.write(cc, t0 - period, bytes(raw)[:40])
        if unpaired:
            end = t0 + len(shots) * period
            s = shots[0]
            writer.write(cc, end + 1_000_000, serialize(color_message(ts, _header(ts, end, OPTICAL, ros1), s.rgb, color),
                                                        ctype))
            dmsg, _ = depth_message(ts, _header(ts, end + period * 8 // 10, OPTICAL, ros1), s.depth_mm, depth)
            writer.write(dc, end + period * 8 // 10 + 1_000_000, serialize(dmsg, dtype))
    return rec


# ---------------------------------------------------------------------------------------------- the reader


def read_mcap(bag_dir: Path) -> dict:
    """``topic -> [(log_time, schema name, decoded message)]`` from the MCAP in a rosbag2 directory."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    files = sorted(Path(bag_dir).glob("*.mcap"))
    assert len(files) == 1, files
    out: dict = {}
    with open(files[0], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            assert channel.message_encoding == "cdr" and schema.encoding == "ros2msg"
            out.setdefault(channel.topic, []).append((message.log_time, schema.name, decoded))
    return out


def image_array(msg) -> np.ndarray:
    """A decoded ``Image`` as a numpy array, read here from its fields (row step honoured)."""
    dt = {"mono8": np.dtype("u1"), "16UC1": np.dtype("<u2"), "32FC1": np.dtype("<f4")}[msg.encoding]
    if msg.is_bigendian:
        dt = dt.newbyteorder(">")
    raw = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)
    return np.ascontiguousarray(raw[:, : msg.width * dt.itemsize]).view(dt).reshape(msg.height, msg.width)


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


# ------------------------------------------------------------------------- distortion, restated here

#: plumb_bob coefficients of the size a RealSense D435 colour camera publishes (k1 k2 p1 p2 k3)
D435_PLUMB_BOB = (-0.0556, 0.0652, -0.0006, 0.0009, -0.0211)
#: rational_polynomial (k1 k2 p1 p2 k3 k4 k5 k6) of a wider lens
RATIONAL = (0.12, -0.08, 0.0015, -0.001, 0.01, 0.05, -0.03, 0.006)


def distorted_source(hw: tuple, k: tuple, d: tuple) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel of the undistorted image (camera matrix ``k`` kept), the raw image's pixel it shows:
    the plumb_bob / rational_polynomial forward model, written out here from its definition."""
    fx, fy, cx, cy = k
    d = list(d) + [0.0] * (8 - len(d))
    k1, k2, p1, p2, k3, k4, k5, k6 = d
    v, u = np.mgrid[0:hw[0], 0:hw[1]].astype(np.float64)
    x, y = (u - cx) / fx, (v - cy) / fy
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return fx * xd + cx, fy * yd + cy


def undistorted_depth(depth_m: np.ndarray, k: tuple, d: tuple) -> tuple[np.ndarray, np.ndarray]:
    """The sensor depth seen through the undistortion with nearest-neighbour, and the pixels where the
    nearest source pixel is too close to call (within 0.001 px of half-way) to hold the result to it."""
    sx, sy = distorted_source(depth_m.shape, k, d)
    rx, ry = np.rint(sx), np.rint(sy)
    inside = (rx >= 0) & (ry >= 0) & (rx < depth_m.shape[1]) & (ry < depth_m.shape[0])
    out = np.full(depth_m.shape, np.nan, np.float32)
    out[inside] = depth_m[ry[inside].astype(int), rx[inside].astype(int)]
    close = (np.abs(np.abs(sx - np.floor(sx)) - 0.5) < 1e-3) | (np.abs(np.abs(sy - np.floor(sy)) - 0.5) < 1e-3)
    return out, close


def tinted(rgb: np.ndarray, glass: np.ndarray) -> np.ndarray:
    """The overlay's rule, restated: glass at 0.6 * colour + 0.4 * red (truncated), a green ring from a 9x9
    dilation (``cv2.dilate``), the rest untouched."""
    import cv2

    out = rgb.copy()
    out[glass] = (0.6 * rgb[glass].astype(np.float64) + 0.4 * np.array([255.0, 0.0, 0.0])).astype(np.uint8)
    ring = (cv2.dilate(glass.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0) & ~glass
    out[ring] = (0, 255, 0)
    return out


def unpack_rgb(values: np.ndarray) -> np.ndarray:
    """PCL's packed rgb float32 -> [N, 3] uint8."""
    bits = np.asarray(values, "<f4").view("<u4")
    return np.stack([(bits >> 16) & 255, (bits >> 8) & 255, bits & 255], axis=1).astype(np.uint8)
