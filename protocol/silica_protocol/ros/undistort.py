"""Undistorting a colour image and the depth registered to it with the camera info's coefficients.

RealSense colour cameras (and most calibrated cameras) publish ``plumb_bob`` or ``rational_polynomial``
camera info with non-zero coefficients on their raw ``image_raw``. The model, the fit and the point
cloud want a pinhole image, so the colour image is undistorted (bilinear, as ``cv2.undistort`` does it,
keeping ``K`` as the camera matrix: the paper authors' node feeds the model exactly that) and the depth
registered to it goes through the same map with nearest-neighbour (a depth reading is never blended
with its neighbours, so every output depth is one of the sensor's). The outputs are then in the
undistorted image's geometry, which :attr:`Undistortion.info` describes: the same ``K``, ``D`` all zero,
``R`` identity and ``P = [K | 0]``.

OpenCV (``opencv-python-headless``) computes the maps: the same ``initUndistortRectifyMap`` + ``remap``
that ``image_proc`` and ``cv2.undistort`` use. Maps are cached per camera.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from silica_protocol.errors import InputError

#: distortion models undistorted here (``equidistant`` and others are refused by the camera-model check)
DISTORTION_MODELS = ("plumb_bob", "rational_polynomial")


@dataclass(frozen=True)
class RegionOfInterest:
    x_offset: int = 0
    y_offset: int = 0
    height: int = 0
    width: int = 0
    do_rectify: bool = False


@dataclass(frozen=True)
class CameraInfo:
    """The camera info of the undistorted image (read by field name, like a message)."""

    header: object
    height: int
    width: int
    distortion_model: str
    d: np.ndarray
    k: np.ndarray
    r: np.ndarray
    p: np.ndarray
    binning_x: int = 0
    binning_y: int = 0
    roi: RegionOfInterest = field(default_factory=RegionOfInterest)


def _cv2():
    try:
        import cv2
    except ImportError as exc:
        raise InputError("undistorting needs OpenCV: pip install opencv-python-headless (in silica[ros])",
                         code="missing_dependency") from exc
    return cv2


def _get(info, *names):
    for n in names:
        if hasattr(info, n):
            return getattr(info, n)
    raise InputError(f"camera info has no field {names[0]!r}", code="bad_camera_info")


@functools.lru_cache(maxsize=8)
def _maps(k: tuple, d: tuple, hw: tuple) -> tuple:
    cv2 = _cv2()
    K = np.array(k, np.float64).reshape(3, 3)
    D = np.array(d, np.float64)
    size = (hw[1], hw[0])
    color = cv2.initUndistortRectifyMap(K, D, None, K, size, cv2.CV_16SC2)  # what cv2.undistort uses
    depth = cv2.initUndistortRectifyMap(K, D, None, K, size, cv2.CV_32FC1)
    return color, depth


@dataclass(frozen=True)
class Undistortion:
    """How one camera's images are undistorted; :meth:`color` and :meth:`depth` apply it."""

    k: tuple
    d: tuple
    hw: tuple
    info: CameraInfo

    def color(self, rgb: np.ndarray) -> np.ndarray:
        cv2 = _cv2()
        (m1, m2), _ = _maps(self.k, self.d, self.hw)
        return cv2.remap(np.ascontiguousarray(rgb), m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def depth(self, metres: np.ndarray) -> np.ndarray:
        """Depth in metres (NaN invalid) through the same map, nearest-neighbour; outside the sensor: NaN."""
        cv2 = _cv2()
        _, (mx, my) = _maps(self.k, self.d, self.hw)
        out = cv2.remap(np.ascontiguousarray(metres, dtype=np.float32), mx, my, cv2.INTER_NEAREST,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
        return out.astype(np.float32, copy=False)


def undistortion(info, hw: tuple[int, int]) -> Optional[Undistortion]:
    """The undistortion a camera info asks for, for an image of ``hw``; None when there is nothing to undo
    (no coefficients, all zero, or a model handled elsewhere: ``equidistant`` and unknown ones are refused
    by :func:`silica_protocol.ros.messages.camera_info_to_intrinsics`)."""
    if info is None:
        return None
    model = str(_get(info, "distortion_model"))
    d = np.asarray(_get(info, "d", "D"), dtype=np.float64).reshape(-1)
    if model not in DISTORTION_MODELS or not np.any(d != 0):
        return None
    if not np.all(np.isfinite(d)):
        raise InputError(f"camera info has non-finite {model} coefficients {d.tolist()}", code="bad_camera_info")
    if d.size not in (4, 5, 8, 12, 14):  # what OpenCV's model takes (plumb_bob: 5, rational_polynomial: 8)
        raise InputError(f"camera info has {d.size} {model} coefficients; expected 5 (plumb_bob) or 8 "
                         "(rational_polynomial)", code="bad_camera_info")
    roi = info.roi
    if max(int(info.binning_x), 1) != 1 or max(int(info.binning_y), 1) != 1 or int(roi.width) or int(roi.height):
        raise InputError("undistorting a binned or ROI image is not supported: publish the full image, or "
                         "rectify upstream (image_proc) and pass the rectified topic as rectified",
                         code="unsupported_distortion")
    k = np.asarray(_get(info, "k", "K"), dtype=np.float64).reshape(-1)
    if k.size != 9:
        raise InputError(f"camera info K has {k.size} values, not 9", code="bad_camera_info")
    h, w = hw
    if (int(info.width), int(info.height)) not in ((w, h), (0, 0)):
        raise InputError(f"camera info describes a {int(info.width)}x{int(info.height)} image but the colour image "
                         f"is {w}x{h}: the info must be the colour camera's", code="shape_mismatch")
    p = np.zeros(12)
    p[[0, 1, 2, 4, 5, 6, 8, 9, 10]] = k
    undistorted = CameraInfo(header=info.header, height=h, width=w, distortion_model=model,
                             d=np.zeros(d.size), k=k.copy(), r=np.eye(3).reshape(-1), p=p)
    return Undistortion(tuple(k.tolist()), tuple(d.tolist()), (h, w), undistorted)
