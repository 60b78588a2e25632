"""Per-frame post-processing shared by the CLI and the service: a model :class:`Prediction` plus
optional sensor depth and intrinsics -> alignment, aligned and fused metric depth, point cloud."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from silica_protocol.errors import InputError, depth_size_mismatch
from silica_protocol.maths.geometry import (
    DEFAULT_MIN_POINTS,
    Alignment,
    GlassDepth,
    Intrinsics,
    SensorDepth,
    backproject,
    recover_glass_depth,
)
from silica_protocol.maths.units import FusedDepth, UnitDepth

#: Sensor depths beyond this many metres are refused as absurd (no RGB-D camera reaches it).
MAX_SENSOR_DEPTH_M = 100.0
#: A frame whose every reading is closer than this is refused too (no RGB-D camera reads that close):
#: a depth_scale off by orders of magnitude, e.g. 1e9, gives micrometres that encode as 0 mm.
MIN_SENSOR_DEPTH_M = 0.01


@dataclass
class FrameResult:
    """Everything computed for one frame. Depths are float32 metres ``[H, W]``, NaN invalid, made when
    first asked for (``fused`` is the fused frame as it is kept: its ``to_units(scale)`` gives integer
    units without making metres first); ``points`` is ``[N, 3]`` float32 in the camera optical frame (from
    the fused depth)."""

    alignment: Optional[Alignment]
    depth: Optional[GlassDepth]
    points: Optional[np.ndarray]
    #: ``{"mode": "replace" | "fill", "kept", "replaced", "filled", "invalidated"}`` pixel counts, or None
    fusion: Optional[dict] = None

    @property
    def aligned_depth(self) -> Optional[np.ndarray]:
        return None if self.depth is None else self.depth.aligned_depth

    @property
    def fused(self) -> Optional[FusedDepth]:
        return None if self.depth is None else self.depth.fused

    @property
    def fused_depth(self) -> Optional[np.ndarray]:
        return None if self.depth is None else self.depth.fused_depth


def check_sensor_depth(depth: SensorDepth, image_hw: tuple[int, int], *, copy: bool = True) -> SensorDepth:
    """Validate raw sensor depth for an image of ``image_hw``; returns float32 metres, NaN invalid, or the
    :class:`UnitDepth` itself (its readings are checked, not converted).

    ``copy=False`` (for an array the caller owns, e.g. one just decoded): a float32 array is returned
    itself, its 0 readings made NaN in place.
    """
    if isinstance(depth, UnitDepth):
        if tuple(depth.shape) != tuple(image_hw):
            raise depth_size_mismatch(depth.shape, image_hw)
        # the metres' maximum, as float32 makes it (or the exact value, where float32 makes it 0)
        with np.errstate(over="ignore"):
            hi = float(np.divide(depth.top, depth.scale, dtype=np.float32)) or depth.top / depth.scale
        _check_range(0.0, hi)
        return depth
    d = np.asarray(depth)
    if d.ndim != 2:
        raise InputError(f"depth must be 2-D [H, W], got shape {d.shape}", code="bad_depth")
    if tuple(d.shape) != tuple(image_hw):
        raise depth_size_mismatch(d.shape, image_hw)
    d = d.astype(np.float32, copy=copy)
    if d.size == 0:
        return d
    lo, hi = float(np.fmin.reduce(d, axis=None)), float(np.fmax.reduce(d, axis=None))  # NaN ignored
    if not (np.isfinite(lo) and np.isfinite(hi)) and not np.isnan(lo):
        finite = np.isfinite(d)  # infinities are invalid readings: the bounds over the finite ones
        lo = float(d[finite].min(initial=0.0))
        hi = float(d[finite].max(initial=0.0))
        d = np.where(finite, d, np.nan).astype(np.float32)
    _check_range(lo, hi)
    if lo == 0:
        d[d == 0] = np.nan
    return d


def _check_range(lo: float, hi: float) -> None:
    """The bounds of a frame's readings (NaN when it has none) against what a sensor can read."""
    if lo < 0:
        raise InputError("depth has negative values (use 0 or NaN for invalid pixels)", code="bad_depth")
    if hi > MAX_SENSOR_DEPTH_M:
        raise InputError(f"depth has values above {MAX_SENSOR_DEPTH_M} m: wrong depth_scale?", code="bad_depth")
    if 0 < hi < MIN_SENSOR_DEPTH_M:
        raise InputError(f"every depth reading is closer than {MIN_SENSOR_DEPTH_M * 100:g} cm "
                         f"(the farthest is {hi:.3g} m): wrong depth_scale?", code="bad_depth")


def process_frame(
    disparity: np.ndarray,
    mask: Optional[np.ndarray],
    sensor_depth: Optional[SensorDepth] = None,
    intrinsics: Optional[Intrinsics] = None,
    *,
    use_mask_filter: bool = True,
    want_points: bool = True,
    point_stride: int = 1,
    min_points: int = DEFAULT_MIN_POINTS,
    space: str = "disparity",
    fusion: str = "replace",
    fit_select: str = "valid",
    alignment: str = "checked",
) -> FrameResult:
    """Align the prediction to the sensor (background only), fuse, and back-project.

    ``disparity`` is the model's map in ``space`` (``"disparity"`` or ``"depth"``); ``mask`` is None for
    a depth-only model. Without sensor depth there is no metric scale: all metric outputs are None.
    ``fit_select``: which pixels the fit may use (``silica_protocol.maths.geometry.FIT_SELECTIONS``; the
    checkpoint profile's ``fit_select``); ``alignment``: ``checked`` (this project's) or ``release`` (the paper
    authors' release's rule, ``silica_protocol.maths.geometry.ALIGNMENT_RULES``).
    """
    if sensor_depth is None:
        return FrameResult(None, None, None)
    if intrinsics is not None:
        intrinsics.check_image(*disparity.shape)
    gd = recover_glass_depth(disparity, mask, sensor_depth, use_mask_filter=use_mask_filter, min_points=min_points,
                             space=space, fusion=fusion, fit_select=fit_select, alignment=alignment)
    pts = backproject(gd.fused_depth, intrinsics, stride=point_stride) if (intrinsics and want_points) else None
    mode = gd.fusion if mask is not None else "fill"  # without a mask only holes are filled, whatever was asked
    return FrameResult(gd.alignment, gd, pts, {"mode": mode, **gd.counts})
