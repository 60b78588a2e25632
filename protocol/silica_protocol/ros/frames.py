"""One RGB-D frame in (colour, depth and camera info messages -> arrays) and its results out (arrays ->
the fields of the ``/silica/*`` messages). Shared by ``silica bag`` and the ROS 2 node."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Optional

import numpy as np

from silica_protocol.errors import InputError
from silica_protocol.maths.frame import check_sensor_depth
from silica_protocol.maths.geometry import Alignment, Intrinsics, backproject
from silica_protocol.ros import messages as m

#: output name -> message type; topics are ``<prefix>/<name>``
OUTPUT_TYPES = {
    "glass_mask": "sensor_msgs/msg/Image",
    "fused_depth": "sensor_msgs/msg/Image",
    "aligned_depth": "sensor_msgs/msg/Image",
    "points": "sensor_msgs/msg/PointCloud2",
    "camera_info": "sensor_msgs/msg/CameraInfo",
}
OUTPUTS = tuple(OUTPUT_TYPES)
#: what each output needs from the model / service
_NEEDS = {"glass_mask": "mask", "fused_depth": "fused_depth", "aligned_depth": "aligned_depth", "points": "fused_depth"}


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
        raise InputError(f"unknown outputs {bad or items}; choose from {', '.join(OUTPUTS)}", code="bad_parameter")
    return tuple(dict.fromkeys(items))


def service_outputs(outputs: Iterable[str]) -> list[str]:
    """The model outputs to ask the service for, to publish ``outputs``."""
    return sorted({_NEEDS[o] for o in outputs if o in _NEEDS})


def read_frame(color, depth, info, *, rectified: bool = False) -> Frame:
    """Convert and check a colour / depth / camera info triple (depth must be registered to the colour)."""
    header = m.Header.of(color.header)
    rgb = m.color_to_rgb(color)
    depth_m, encoding = m.depth_to_metres(depth)
    if depth_m.shape != rgb.shape[:2]:
        raise InputError(f"depth is {depth_m.shape[1]}x{depth_m.shape[0]} but the colour image is "
                         f"{rgb.shape[1]}x{rgb.shape[0]}: depth must be registered to the colour camera "
                         "(e.g. aligned_depth_to_color)", code="shape_mismatch")
    intrinsics = m.camera_info_to_intrinsics(info, rgb.shape[:2], rectified=rectified)
    info_frame = str(info.header.frame_id)
    if info_frame and header.frame_id and info_frame != header.frame_id:
        raise InputError(f"camera info is for frame {info_frame!r} but the colour image is in {header.frame_id!r}: "
                         "give the colour camera's info", code="frame_mismatch")
    return Frame(header, rgb, check_sensor_depth(depth_m, rgb.shape[:2]), encoding, intrinsics, info)


def outputs_from_result(result) -> FrameOutputs:
    """An SDK ``PredictResult`` -> :class:`FrameOutputs`."""
    return FrameOutputs(result.mask, result.aligned_depth, result.fused_depth, result.alignment)


def output_messages(frame: Frame, out: FrameOutputs, *, outputs: Iterable[str] = OUTPUTS,
                    depth_encoding: Optional[str] = None, point_stride: int = 1) -> dict[str, dict]:
    """``{output name: message fields}`` for a frame, under the colour image's header.

    Depth is written in ``depth_encoding`` (default: the input's); points are the fused depth image as
    published (so a ``16UC1`` cloud is in whole millimetres), in the camera's optical frame. Outputs the
    model did not give (a depth-only model's mask) are left out.
    """
    enc = depth_encoding or frame.depth_encoding
    h = frame.header
    msgs: dict[str, dict] = {}
    for name in outputs:
        if name == "glass_mask" and out.mask is not None:
            msgs[name] = m.mask_fields(h, out.mask)
        elif name in ("fused_depth", "aligned_depth") and getattr(out, name) is not None:
            msgs[name] = m.depth_fields(h, getattr(out, name), enc)
        elif name == "points" and out.fused_depth is not None:  # the cloud of the depth image as published
            z = m.published_metres(out.fused_depth, enc)
            msgs[name] = m.pointcloud_fields(h, backproject(z, frame.intrinsics, stride=point_stride))
        elif name == "camera_info":
            msgs[name] = m.camera_info_fields(h, frame.info)
    return msgs
