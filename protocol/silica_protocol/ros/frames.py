"""One RGB-D frame in (colour, depth and camera info messages -> arrays) and its results out (arrays ->
the fields of the ``/silica/*`` messages). Shared by ``silica bag`` and the ROS 2 node."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Optional

import numpy as np

from silica_protocol.errors import InputError
from silica_protocol.maths.frame import check_sensor_depth
from silica_protocol.maths.geometry import Alignment, Intrinsics, backproject, valid_depth
from silica_protocol.ros import messages as m
from silica_protocol.ros.overlay import overlay
from silica_protocol.ros.undistort import undistortion

#: output name -> message type; topics are ``<prefix>/<name>``
OUTPUT_TYPES = {
    "glass_mask": "sensor_msgs/msg/Image",
    "fused_depth": "sensor_msgs/msg/Image",
    "aligned_depth": "sensor_msgs/msg/Image",
    "points": "sensor_msgs/msg/PointCloud2",
    "camera_info": "sensor_msgs/msg/CameraInfo",
    "overlay": "sensor_msgs/msg/Image",
}
#: the outputs made unless others are asked for (``overlay``, for people watching, only when asked)
OUTPUTS = ("glass_mask", "fused_depth", "aligned_depth", "points", "camera_info")
#: what each output needs from the model / service
_NEEDS = {"glass_mask": "mask", "fused_depth": "fused_depth", "aligned_depth": "aligned_depth", "points": "fused_depth",
          "overlay": "mask"}
#: how points are coloured: not at all (x y z), from the overlay (the paper's node) or from the colour image
POINT_COLORS = ("none", "overlay", "image")


@dataclass
class Frame:
    """A paired frame, converted: ``rgb`` [H, W, 3] uint8, ``depth_m`` float32 metres (NaN invalid),
    the depth's input ``depth_encoding`` (``16UC1`` / ``32FC1``), the colour ``header`` and camera."""

    header: m.Header
    rgb: np.ndarray
    depth_m: np.ndarray
    depth_encoding: str
    intrinsics: Intrinsics
    info: object


@dataclass
class FrameOutputs:
    """What the model and the fusion gave for a frame (mask None for a depth-only model)."""

    mask: Optional[np.ndarray]
    aligned_depth: Optional[np.ndarray]
    fused_depth: Optional[np.ndarray]
    alignment: Optional[Alignment]


def check_outputs(names: Iterable[str]) -> tuple[str, ...]:
    """Validate output names (a comma string or a list)."""
    items = [s.strip() for s in names.split(",")] if isinstance(names, str) else [str(s).strip() for s in names]
    items = [s for s in items if s]
    bad = [s for s in items if s not in OUTPUT_TYPES]
    if bad or not items:
        raise InputError(f"unknown outputs {bad or items}; choose from {', '.join(OUTPUT_TYPES)}",
                         code="bad_parameter")
    return tuple(dict.fromkeys(items))


def check_point_color(value: str) -> str:
    if value not in POINT_COLORS:
        raise InputError(f"point colour must be one of {', '.join(POINT_COLORS)}, not {value!r}", code="bad_parameter")
    return value


def service_outputs(outputs: Iterable[str]) -> list[str]:
    """The model outputs to ask the service for, to publish ``outputs``."""
    return sorted({_NEEDS[o] for o in outputs if o in _NEEDS})


def read_frame(color, depth, info, *, rectified: bool = False) -> Frame:
    """Convert and check a colour / depth / camera info triple (depth must be registered to the colour).

    Non-zero ``plumb_bob`` / ``rational_polynomial`` distortion is undone on both images (not when
    ``rectified``): the frame's ``info`` is then the undistorted image's (``D`` zero), and every output
    is in that geometry."""
    header = m.Header.of(color.header)
    rgb = m.color_to_rgb(color)
    depth_m, encoding = m.depth_to_metres(depth)
    if depth_m.shape != rgb.shape[:2]:
        raise InputError(f"depth is {depth_m.shape[1]}x{depth_m.shape[0]} but the colour image is "
                         f"{rgb.shape[1]}x{rgb.shape[0]}: depth must be registered to the colour camera "
                         "(e.g. aligned_depth_to_color)", code="shape_mismatch")
    if info is None:
        raise InputError("no camera info for this frame", code="missing_camera_info")
    info_frame = str(info.header.frame_id)
    if info_frame and header.frame_id and info_frame != header.frame_id:
        raise InputError(f"camera info is for frame {info_frame!r} but the colour image is in {header.frame_id!r}: "
                         "give the colour camera's info", code="frame_mismatch")
    und = None if rectified else undistortion(info, rgb.shape[:2])
    if und is not None:
        rgb, depth_m, info = und.color(rgb), und.depth(depth_m), und.info
    intrinsics = m.camera_info_to_intrinsics(info, rgb.shape[:2], rectified=rectified)
    return Frame(header, rgb, check_sensor_depth(depth_m, rgb.shape[:2]), encoding, intrinsics, info)


def outputs_from_result(result) -> FrameOutputs:
    """An SDK ``PredictResult`` -> :class:`FrameOutputs`."""
    return FrameOutputs(result.mask, result.aligned_depth, result.fused_depth, result.alignment)


def output_messages(frame: Frame, out: FrameOutputs, *, outputs: Iterable[str] = OUTPUTS,
                    depth_encoding: Optional[str] = None, point_stride: int = 1,
                    point_color: str = "none") -> dict[str, dict]:
    """``{output name: message fields}`` for a frame, under the colour image's header.

    Depth is written in ``depth_encoding`` (default: the input's); points are the fused depth image as
    published (so a ``16UC1`` cloud is in whole millimetres), in the camera's optical frame, every
    ``point_stride``-th row and column, coloured by ``point_color``. Outputs the model did not give (a
    depth-only model's mask, and so its overlay) are left out.
    """
    enc = depth_encoding or frame.depth_encoding
    h = frame.header
    shown = overlay(frame.rgb, out.mask) if out.mask is not None and (
        "overlay" in outputs or (point_color == "overlay" and "points" in outputs)) else None
    msgs: dict[str, dict] = {}
    for name in outputs:
        if name == "glass_mask" and out.mask is not None:
            msgs[name] = m.mask_fields(h, out.mask)
        elif name in ("fused_depth", "aligned_depth") and getattr(out, name) is not None:
            msgs[name] = m.depth_fields(h, getattr(out, name), enc)
        elif name == "points" and out.fused_depth is not None:  # the cloud of the depth image as published
            z = m.published_metres(out.fused_depth, enc)
            points = backproject(z, frame.intrinsics, stride=point_stride)
            source = {"none": None, "image": frame.rgb, "overlay": shown if shown is not None else frame.rgb}[
                check_point_color(point_color)]
            colors = None
            if source is not None:  # the pixels backproject kept, in its order
                s = point_stride
                colors = source[::s, ::s][valid_depth(z[::s, ::s])]
            msgs[name] = m.pointcloud_fields(h, points, colors)
        elif name == "overlay" and shown is not None:
            msgs[name] = m.image_fields(h, shown, "rgb8")
        elif name == "camera_info":
            msgs[name] = m.camera_info_fields(h, frame.info)
    return msgs
