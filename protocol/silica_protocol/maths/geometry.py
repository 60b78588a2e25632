"""Metric depth for glass (paper section III-C): alignment, fusion and back-projection.

Pure numpy functions. Conventions:

- depth maps are float32 metres ``[H, W]`` with NaN = invalid (REP 118); 0 and negatives are
  treated as invalid on input; sensor depth may also come as a :class:`~silica_protocol.maths.units.UnitDepth`
  (its integer frame), and fusion returns a :class:`~silica_protocol.maths.units.FusedDepth`, made into
  metres or units when asked;
- disparity is ``1 / depth`` in 1/m (sensor) or affine-invariant in [0, 1] (model);
- a model's map lives in its own ``space``: ``"disparity"`` (the fit targets ``1 / D``, as Lotus v2 and
  this project) or ``"depth"`` (the fit targets ``D``, as Marigold's protocol);
- masks are boolean ``[H, W]``; ``True`` = glass;
- the camera frame is the optical frame: +x right, +y down, +z forward.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from functools import cached_property
from typing import Callable, Optional, Union

import numpy as np

from silica_protocol import jit
from silica_protocol.errors import InputError
from silica_protocol.maths.units import FusedDepth, UnitDepth, unit_metres

#: sensor depth: float metres (NaN/0 = invalid) or the sensor's integer frame
SensorDepth = Union[np.ndarray, UnitDepth]

#: Fewer valid background pixels than this and the fit is refused.
DEFAULT_MIN_POINTS = 100

#: Which pixels the fit may use, besides being outside the glass mask: ``valid`` (every sensor reading, a
#: finite prediction) or ``release`` (the paper authors' release, ``rtarun1/Silica`` ``infer.py`` and ROS node:
#: sensor depth > 1e-3 m and prediction > 1e-3, both compared in float32).
FIT_SELECTIONS = ("valid", "release")
RELEASE_FIT_MIN = np.float32(1e-3)
#: What is done with the fit: ``checked`` (this project's: a non-positive scale is refused, and a pixel whose
#: aligned disparity is not positive has no depth) or ``release`` (the release's: its pixel selection, any fitted
#: scale used, the aligned disparity clipped at >= 1e-3 before inversion, so every glass pixel gets a depth, up
#: to 1000 m; disparity models only). docs/models.md says why this project checks.
ALIGNMENT_RULES = ("checked", "release")


#: the smallest focal length accepted, in pixels: with it, a point 100 m away at the far side of the widest image
#: accepted is still ~1e13 m, finite in float32 (a real camera's is hundreds to thousands of pixels)
MIN_FOCAL_PX = 1e-3


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels of the image as sent. The focal lengths are at least :data:`MIN_FOCAL_PX`:
    a point is ``(u - cx) * z / fx``, and a positive but tiny focal length (``1e-308``, ``5e-324``) makes it
    infinite."""

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in vals):
            raise InputError("intrinsics must be finite numbers", code="bad_intrinsics")
        if self.fx <= 0 or self.fy <= 0:
            raise InputError("intrinsics fx and fy must be positive", code="bad_intrinsics")
        if self.fx < MIN_FOCAL_PX or self.fy < MIN_FOCAL_PX:
            raise InputError(f"intrinsics fx and fy must be at least {MIN_FOCAL_PX:g} pixels (a camera's focal length "
                             f"in pixels; got {self.fx:g}, {self.fy:g})", code="bad_intrinsics")

    @classmethod
    def parse(cls, text: str) -> "Intrinsics":
        """Parse ``"fx,fy,cx,cy"``: plain ASCII numbers (``float()`` alone would read ``"1_0"`` as 10, and
        Arabic-Indic or full-width digits as numbers)."""
        parts = [p.strip() for p in str(text).split(",")]
        if len(parts) != 4 or any("_" in p for p in parts):
            raise InputError("intrinsics must be four numbers 'fx,fy,cx,cy'", code="bad_intrinsics")
        try:
            if not all(p.isascii() for p in parts):
                raise ValueError("not ASCII")
            return cls(*(float(p) for p in parts))
        except ValueError as exc:
            raise InputError(f"intrinsics are not numbers: {text!r}", code="bad_intrinsics") from exc

    def check_image(self, height: int, width: int) -> None:
        """Refuse a principal point outside the image (the usual sign of intrinsics for another size)."""
        if not (0 <= self.cx <= width and 0 <= self.cy <= height):
            raise InputError(
                f"principal point ({self.cx}, {self.cy}) lies outside the {width}x{height} image",
                code="bad_intrinsics")

    def scaled(self, sx: float, sy: float) -> "Intrinsics":
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy)


@dataclass(frozen=True)
class Alignment:
    """Result of fitting ``s * d_hat + t = 1 / D_raw`` (``space="disparity"``) or ``= D_raw``
    (``space="depth"``) over valid background pixels.

    ``ok`` is False when the fit was refused; ``reason`` then says why and ``scale``/``shift``
    are NaN. ``residual_rms`` is in the fit's units (1/m for disparity, m for depth) over the pixels used.
    """

    scale: float
    shift: float
    points_used: int
    residual_rms: float
    ok: bool
    reason: Optional[str] = None
    space: str = "disparity"

    def to_dict(self) -> dict:
        """The response document's ``alignment`` (NaN as null)."""
        d = asdict(self)
        for k in ("scale", "shift", "residual_rms"):
            if not np.isfinite(d[k]):
                d[k] = None
        return d

    @classmethod
    def from_dict(cls, d: Optional[dict]) -> Optional["Alignment"]:
        """Inverse of :meth:`to_dict` (null as NaN); None for a missing alignment."""
        if not d:
            return None

        def f(v) -> float:
            return float("nan") if v is None else float(v)

        return cls(f(d.get("scale")), f(d.get("shift")), int(d.get("points_used") or 0), f(d.get("residual_rms")),
                   bool(d.get("ok")), d.get("reason"), d.get("space") or "disparity")


def valid_depth(depth: SensorDepth) -> np.ndarray:
    """Boolean ``[H, W]``: finite and strictly positive (a reading, for a :class:`UnitDepth`)."""
    if isinstance(depth, UnitDepth):
        return depth.valid()
    d = np.asarray(depth)
    return np.isfinite(d) & (d > 0)


def depth_to_disparity(depth: np.ndarray) -> np.ndarray:
    """Metric depth ``[H, W]`` (m) -> disparity ``1/depth`` (1/m), NaN where depth is invalid.

    >>> depth_to_disparity(np.array([[2.0, 0.0]], np.float32)).tolist()
    [[0.5, nan]]
    """
    d = np.asarray(depth, dtype=np.float32)
    out = np.full(d.shape, np.nan, dtype=np.float32)
    v = valid_depth(d)
    out[v] = 1.0 / d[v]
    return out


def disparity_to_depth(disparity: np.ndarray) -> np.ndarray:
    """Disparity (1/m) -> depth (m); NaN where disparity <= 0 or not finite."""
    p = np.asarray(disparity, dtype=np.float32)
    out = np.full(p.shape, np.nan, dtype=np.float32)
    v = np.isfinite(p) & (p > 0)
    out[v] = 1.0 / p[v]
    return out


def _check_same_shape(**arrays: np.ndarray) -> tuple[int, int]:
    shapes = {k: np.shape(v) for k, v in arrays.items() if v is not None}
    first = next(iter(shapes.values()))
    if len(first) != 2 or any(s != first for s in shapes.values()):
        desc = ", ".join(f"{k}={s}" for k, s in shapes.items())
        raise InputError(f"arrays must share one 2-D shape [H, W]: {desc}", code="shape_mismatch")
    return first  # type: ignore[return-value]


_SPACES = ("disparity", "depth")


def _check_space(space: str) -> None:
    if space not in _SPACES:
        raise InputError(f"space must be 'disparity' or 'depth', got {space!r}")


def fit_scale_shift(
    pred_disparity: np.ndarray,
    sensor_depth: SensorDepth,
    exclude: Optional[np.ndarray] = None,
    *,
    min_points: int = DEFAULT_MIN_POINTS,
    space: str = "disparity",
    valid: Optional[np.ndarray] = None,
) -> Alignment:
    """Least-squares ``argmin_{s,t} sum (s * d_hat + t - target)^2`` over valid, non-excluded pixels,
    with ``target = 1 / D_raw`` (``space="disparity"``) or ``D_raw`` (``space="depth"``).

    Args:
        pred_disparity: ``[H, W]`` the model's affine-invariant map (disparity or depth, see ``space``).
        sensor_depth: ``[H, W]`` raw sensor depth in metres (NaN/0 = invalid), or a :class:`UnitDepth`.
        exclude: optional ``[H, W]`` bool; ``True`` pixels (predicted glass) are left out of the fit.
        min_points: refuse the fit with fewer usable pixels.
        space: what the model's map is: ``"disparity"`` or ``"depth"``.
        valid: ``valid_depth(sensor_depth)`` if the caller has it already.

    Returns:
        :class:`Alignment`; refused (``ok=False``) when too few points, when the prediction is
        constant over them, or when the fitted scale is not positive.

    With numba installed (the service) the sums come from one compiled pass over the frame (:func:`_compiled_sums`).
    numpy's path: one pass over the frame picks the pixels used; everything after works on those pixels only: the
    prediction and the target (``1 / D`` in float32, as ever; for a :class:`UnitDepth` looked up per unit) in
    float64, shifted by their first values, with sums of products (no BLAS: a BLAS library's threads would
    spin on the server's cores). The shift keeps the sums exact where the values sit far from 0 with a small
    spread, as centring does, without a pass for the means first; ``s`` and ``t`` are float64 least squares'
    (``tests/protocol/test_cpu_paths.py``).
    """
    _check_same_shape(pred_disparity=pred_disparity, sensor_depth=sensor_depth, exclude=exclude, valid=valid)
    _check_space(space)
    d_hat = np.asarray(pred_disparity)
    nan = float("nan")
    sums = _compiled_sums(d_hat, sensor_depth, exclude, space, valid)
    if sums is not None:  # one compiled pass over the frame
        n, kx, ky, sx, sy, sxx_s, sxy_s, syy_s = sums
        if n < max(int(min_points), 2):
            return Alignment(nan, nan, n, nan, False, f"too few valid background points ({n} < {min_points})", space)
        return _solve(n, kx, ky, sx / n, sy / n, sxx_s, sxy_s, syy_s, space)
    use = valid_depth(sensor_depth) if valid is None else valid
    if exclude is not None:
        use = np.greater(use, np.asarray(exclude, dtype=bool))  # use & ~exclude, in one pass
    x = d_hat[use].astype(np.float32, copy=False)
    if isinstance(sensor_depth, UnitDepth):
        y = sensor_depth.target_at(use, space)
    else:
        raw_used = np.asarray(sensor_depth)[use].astype(np.float32, copy=False)
        y = (np.float32(1.0) / raw_used if space == "disparity" else raw_used).astype(np.float64)  # 1 / D in float32
    finite = np.isfinite(x)
    if not finite.all():
        x, y = x[finite], y[finite]
    n = int(x.size)
    if n < max(int(min_points), 2):
        return Alignment(nan, nan, n, nan, False, f"too few valid background points ({n} < {min_points})", space)
    kx, ky = float(x[0]), float(y[0])
    xs = np.subtract(x, kx, dtype=np.float64)
    ys = y
    ys -= ky  # y is this function's own array
    return _solve(n, kx, ky, float(xs.sum()) / n, float(ys.sum()) / n, float(np.einsum("i,i->", xs, xs)),
                  float(np.einsum("i,i->", xs, ys)), float(np.einsum("i,i->", ys, ys)), space)


def _solve(n: int, kx: float, ky: float, mx: float, my: float, sxx_s: float, sxy_s: float, syy_s: float,
           space: str) -> Alignment:
    """The fit from the sums over ``n`` points of values shifted by ``(kx, ky)``: their means ``mx, my`` and
    the sums of their products ``sxx_s, sxy_s, syy_s``."""
    nan = float("nan")
    sxx = sxx_s - n * mx * mx  # sums of centred products, from the shifted ones
    if sxx <= 1e-12 * n:
        return Alignment(nan, nan, n, nan, False, "degenerate fit: prediction is constant over the valid points",
                         space)
    sxy = sxy_s - n * mx * my
    syy = syy_s - n * my * my
    s = sxy / sxx
    t = (ky + my) - s * (kx + mx)
    resid = float(np.sqrt(max(syy - s * sxy, 0.0) / n))
    if not s > 0:
        return Alignment(s, t, n, resid, False, f"degenerate fit: non-positive scale ({s:.4g})", space)
    return Alignment(s, t, n, resid, True, None, space)


_NO_PIXELS = np.zeros(0, dtype=bool)
_NO_VALUES = np.zeros(0, dtype=np.float32)


def _fit_sums_pass(d, readings, exclude, targets, kind):  # pragma: no cover - compiled by numba (tested through it)
    """:func:`fit_scale_shift`'s sums in one pass over the frame: over the pixels with a reading, not excluded
    (``exclude`` empty: none is) and with a finite prediction, the count, the first point ``(kx, ky)`` and the
    sums of ``x - kx``, ``y - ky`` and their products, in float64. ``kind`` 0: ``readings`` are 16-bit units
    (0 = none) and ``y = targets[unit]``; 1 / 2: float32 metres (a reading is finite and positive) and ``y`` is
    ``float32(1) / depth`` / the depth."""
    n = 0
    kx = ky = sx = sy = sxx = sxy = syy = 0.0
    masked = exclude.size > 0
    for i in range(d.size):
        r = readings[i]
        if (r == 0 if kind == 0 else not (r > 0 and r < np.inf)) or (masked and exclude[i]):
            continue
        x = np.float64(d[i])
        if not np.isfinite(x):
            continue
        if kind == 0:
            y = np.float64(targets[np.int64(r)])
        else:
            y = np.float64(np.float32(1.0) / np.float32(r)) if kind == 1 else np.float64(r)
        if n == 0:
            kx, ky = x, y
        xs = x - kx
        ys = y - ky
        sx += xs
        sy += ys
        sxx += xs * xs
        sxy += xs * ys
        syy += ys * ys
        n += 1
    return n, kx, ky, sx, sy, sxx, sxy, syy


_fit_sums = jit.compiled(_fit_sums_pass)


def _compiled_sums(d_hat: np.ndarray, sensor: SensorDepth, exclude: Optional[np.ndarray], space: str,
                   valid: Optional[np.ndarray]):
    """The fit's sums by a compiled pass (None without numba: numpy's path). Float metres are summed as their
    float32 copies, as numpy's path fits them. The sums run in pixel order rather than numpy's pairwise order:
    on a real frame the two fits agree to 1e-11 relative (``tests/protocol/test_cpu_paths.py``)."""
    if not jit.AVAILABLE:
        return None
    d = np.ascontiguousarray(d_hat, dtype=np.float32).reshape(-1)
    ex = _NO_PIXELS if exclude is None else np.ascontiguousarray(exclude, dtype=bool).reshape(-1)
    if valid is not None:  # a caller's own choice of readings: the others are left out too
        unread = ~np.asarray(valid, dtype=bool).reshape(-1)
        ex = unread if exclude is None else ex | unread
    if isinstance(sensor, UnitDepth):
        return _fit_sums(d, np.ascontiguousarray(sensor.raw).reshape(-1), ex, sensor.targets(space), 0)
    metres = np.ascontiguousarray(sensor, dtype=np.float32).reshape(-1)
    return _fit_sums(d, metres, ex, _NO_VALUES, 1 if space == "disparity" else 2)


def aligned_depth(pred_disparity: np.ndarray, alignment: Alignment, *,
                  clip_disparity: Optional[float] = None) -> np.ndarray:
    """Metres from the model's map and a fit: ``1 / (s * d_hat + t)`` in disparity space, ``s * d_hat + t``
    in depth space; NaN where that is <= 0 or the fit was refused. Any shape; each value depends on its own
    pixel only, so the values at some pixels are those of the whole map at them. ``clip_disparity`` (the
    release's rule, ``alignment="release"``): ``s * d_hat + t`` raised to at least this before inversion."""
    d_hat = np.asarray(pred_disparity, dtype=np.float32)
    if not alignment.ok:
        return np.full(d_hat.shape, np.nan, dtype=np.float32)
    fitted = alignment.scale * d_hat + alignment.shift  # float32, one new array
    if clip_disparity is not None:
        np.maximum(fitted, np.float32(clip_disparity), out=fitted)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        good = fitted > 0
        good &= fitted < np.inf  # NaN compares False in both
        if alignment.space != "depth":
            np.divide(np.float32(1.0), fitted, out=fitted)
    fitted[~good] = np.nan
    return fitted


#: How fusion treats the glass mask: ``replace`` (the paper's: inside glass the sensor sees through it, so
#: its readings there are replaced by the aligned model depth) or ``fill`` (readings inside the mask are
#: kept; only the pixels the sensor has no reading for are filled).
FUSION_MODES = ("replace", "fill")


def fuse_depth(sensor_depth: SensorDepth, aligned: np.ndarray, mask: Optional[np.ndarray], *,
               mode: str = "replace") -> np.ndarray:
    """Sensor depth where valid and not glass; inside the glass mask, aligned model depth (``replace``)
    or the sensor's reading where it has one and aligned depth where it has none (``fill``).

    Outside the mask, pixels where the sensor is invalid stay NaN (no model depth is invented
    where the sensor is simply blind). Without a mask (a depth-only model: nothing says where the
    glass is, so no reading is replaced) the aligned depth fills only the pixels the sensor has no
    reading for. Returns float32 metres, NaN invalid.
    """
    _check_same_shape(sensor_depth=sensor_depth, aligned=aligned, mask=mask)
    a = np.asarray(aligned, dtype=np.float32).reshape(-1)
    return _fuse(sensor_depth, lambda idx: a[idx], mask, mode)[0].metres()


def _check_fusion(sensor_depth: SensorDepth, mask: Optional[np.ndarray], mode: str) -> None:
    if mode not in FUSION_MODES:
        raise InputError(f"fusion must be one of {', '.join(FUSION_MODES)}, got {mode!r}", code="bad_parameter")
    _check_same_shape(sensor_depth=sensor_depth, mask=mask)


def _fuse(sensor_depth: SensorDepth, aligned_at: Callable[[np.ndarray], np.ndarray], mask: Optional[np.ndarray],
          mode: str, valid: Optional[np.ndarray] = None) -> tuple[FusedDepth, dict[str, int]]:
    """:func:`fuse_depth` and its :func:`fusion_counts`, with the aligned depth asked for at the written
    pixels only (``aligned_at(flat indices)`` -> float32 metres): the other pixels are the sensor's, kept as
    they are until metres or units are asked of the :class:`FusedDepth`. ``valid``: ``valid_depth(sensor)``."""
    _check_fusion(sensor_depth, mask, mode)
    if valid is None:
        valid = valid_depth(sensor_depth)
    m = ~valid if mask is None else np.asarray(mask, dtype=bool)
    if mode == "fill":
        m = np.greater(m, valid)  # m & ~valid
    idx = np.flatnonzero(m)
    a = np.asarray(aligned_at(idx), dtype=np.float32)
    if isinstance(sensor_depth, UnitDepth):
        units = sensor_depth.units_at(idx)
        had = units != 0  # written pixels that had a reading
        sensor_at = unit_metres(units, sensor_depth.scale)  # exactly what its metres() has there
    else:
        sensor_at = np.asarray(sensor_depth, dtype=np.float32).reshape(-1)[idx]
        had = valid.reshape(-1)[idx]
    good = valid_depth(a)  # written pixels that got a depth
    had_good = had & good
    same = int(np.count_nonzero(had_good & (a == sensor_at)))
    n_had, n_had_good = int(np.count_nonzero(had)), int(np.count_nonzero(had_good))
    counts = {"kept": int(np.count_nonzero(valid)) - n_had + same, "replaced": n_had_good - same,
              "filled": int(np.count_nonzero(good)) - n_had_good, "invalidated": n_had - n_had_good}
    return FusedDepth(sensor_depth, valid, idx, np.where(good, a, np.float32(np.nan))), counts


def fusion_counts(sensor_depth: np.ndarray, fused: np.ndarray) -> dict[str, int]:
    """What fusion did to each pixel, so that no sensor data is lost silently: ``kept`` (the sensor's
    reading), ``replaced`` (a reading replaced by model depth), ``filled`` (model depth where the sensor
    had none) and ``invalidated`` (a reading dropped, e.g. inside glass when the fit was refused)."""
    sv, fv = valid_depth(sensor_depth), valid_depth(fused)
    same = sv & fv & (np.asarray(fused) == np.asarray(sensor_depth))
    return {"kept": int(same.sum()), "replaced": int((sv & fv).sum() - same.sum()),
            "filled": int((~sv & fv).sum()), "invalidated": int((sv & ~fv).sum())}


def backproject(
    depth: np.ndarray,
    intrinsics: Intrinsics,
    *,
    stride: int = 1,
    max_depth: float | None = None,
) -> np.ndarray:
    """Depth ``[H, W]`` (m) -> points ``[N, 3]`` float32 in the camera optical frame.

    Invalid (NaN, <= 0, or beyond ``max_depth``) pixels are dropped. ``stride`` subsamples
    rows and columns. Points are ordered row-major.

    >>> backproject(np.ones((2, 3), np.float32), Intrinsics(1, 1, 0, 0)).shape
    (6, 3)
    """
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2:
        raise InputError(f"depth must be 2-D [H, W], got shape {d.shape}")
    if stride < 1:
        raise InputError("stride must be >= 1")
    v, u = np.mgrid[0:d.shape[0]:stride, 0:d.shape[1]:stride]
    z = d[::stride, ::stride]
    keep = valid_depth(z)
    if max_depth is not None:
        keep &= z <= max_depth
    z = z[keep]
    x = (u[keep].astype(np.float32) - intrinsics.cx) * z / intrinsics.fx
    y = (v[keep].astype(np.float32) - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=1).astype(np.float32)


def points_colors(image: np.ndarray, depth: np.ndarray, *, stride: int = 1) -> np.ndarray:
    """RGB ``[N, 3]`` uint8 for the points :func:`backproject` returns for the same depth/stride."""
    z = np.asarray(depth)[::stride, ::stride]
    return np.asarray(image)[::stride, ::stride][valid_depth(z)]


def ply_bytes(points: np.ndarray, colors: np.ndarray | None = None) -> bytes:
    """Binary little-endian PLY of ``[N, 3]`` float32 points with optional ``[N, 3]`` uint8 colours."""
    pts = np.asarray(points, dtype="<f4")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points must be [N, 3], got {pts.shape}")
    props = ["property float x", "property float y", "property float z"]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        cols = np.asarray(colors, dtype=np.uint8)
        if cols.shape != pts.shape:
            raise InputError(f"colors must be [N, 3] like points, got {cols.shape}")
        props += ["property uchar red", "property uchar green", "property uchar blue"]
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.empty(len(pts), dtype=fields)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        rec["red"], rec["green"], rec["blue"] = cols[:, 0], cols[:, 1], cols[:, 2]
    header = "\n".join(["ply", "format binary_little_endian 1.0", f"element vertex {len(pts)}", *props,
                        "end_header"]) + "\n"
    return header.encode("ascii") + rec.tobytes()


def write_ply(path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    with open(path, "wb") as f:
        f.write(ply_bytes(points, colors))


@dataclass
class GlassDepth:
    """Everything the metric-depth step produces for one frame. The aligned map is made when first asked
    for (fusion needs it at the glass pixels only)."""

    alignment: Alignment
    fused: FusedDepth  # .metres(): [H, W] float32 m, NaN invalid; .to_units(scale): uint16
    counts: dict  # fusion_counts(): kept, replaced, filled, invalidated
    fusion: str
    pred_disparity: np.ndarray
    clip_disparity: Optional[float] = None  # the release's rule (``alignment="release"``)

    @cached_property
    def aligned_depth(self) -> np.ndarray:
        """``[H, W]`` float32 m, NaN invalid."""
        return aligned_depth(self.pred_disparity, self.alignment, clip_disparity=self.clip_disparity)

    @property
    def fused_depth(self) -> np.ndarray:
        """``[H, W]`` float32 m, NaN invalid."""
        return self.fused.metres()


def recover_glass_depth(
    pred_disparity: np.ndarray,
    mask: Optional[np.ndarray],
    sensor_depth: SensorDepth,
    *,
    use_mask_filter: bool = True,
    min_points: int = DEFAULT_MIN_POINTS,
    space: str = "disparity",
    fusion: str = "replace",
    fit_select: str = "valid",
    alignment: str = "checked",
) -> GlassDepth:
    """The paper's III-C in one call: fit over background (mask excluded), align, fuse (``fusion``:
    ``replace``, the paper's, or ``fill``; see :func:`fuse_depth`), and count what fusion did.

    ``mask=None`` (a depth-only model): the fit uses every valid pixel and fusion only fills holes.
    ``fit_select``: which pixels the fit may use (:data:`FIT_SELECTIONS`); fusion is the same either way.
    ``alignment``: this project's checks, or the release's rule (:data:`ALIGNMENT_RULES`).
    """
    exclude = mask if (use_mask_filter and mask is not None) else None
    pred = np.asarray(pred_disparity)
    if alignment == "release":
        return _recover_as_released(pred, mask, sensor_depth, exclude, min_points, space, fusion)
    if alignment != "checked":
        raise InputError(f"alignment must be one of {', '.join(ALIGNMENT_RULES)}, got {alignment!r}",
                         code="bad_parameter")
    if fit_select == "release":
        exclude = release_fit_exclusions(pred, sensor_depth, exclude)
    elif fit_select != "valid":
        raise InputError(f"fit_select must be one of {', '.join(FIT_SELECTIONS)}, got {fit_select!r}",
                         code="bad_parameter")
    if jit.AVAILABLE and isinstance(sensor_depth, UnitDepth):  # the compiled passes find the readings themselves
        al = fit_scale_shift(pred, sensor_depth, exclude, min_points=min_points, space=space)
        fused, counts = _fuse_units(sensor_depth, pred, mask, fusion, al)
        return GlassDepth(al, fused, counts, fusion, pred)
    valid = valid_depth(sensor_depth)  # once, for the fit and the fusion
    al = fit_scale_shift(pred, sensor_depth, exclude, min_points=min_points, space=space, valid=valid)
    flat = pred.reshape(-1)
    # a refused fit gives NaN everywhere: glass pixels then stay invalid rather than keep the sensor's
    # wrong readings
    fused, counts = _fuse(sensor_depth, lambda idx: aligned_depth(flat[idx], al), mask, fusion, valid)
    return GlassDepth(al, fused, counts, fusion, pred)


def _recover_as_released(pred: np.ndarray, mask: Optional[np.ndarray], sensor_depth: SensorDepth,
                         exclude: Optional[np.ndarray], min_points: int, space: str, fusion: str) -> GlassDepth:
    """:func:`recover_glass_depth` with the release's rule: its pixel selection, a non-positive scale used as
    fitted, and the aligned disparity clipped at >= 1e-3 (numpy's fusion path: a compatibility mode)."""
    if space != "disparity":
        raise InputError("alignment=release is the release's rule for its disparity map; this model predicts "
                         f"{space}", code="bad_parameter")
    valid = valid_depth(sensor_depth)
    al = fit_scale_shift(pred, sensor_depth, release_fit_exclusions(pred, sensor_depth, exclude),
                         min_points=min_points, space=space, valid=valid)
    if not al.ok and np.isfinite(al.scale) and np.isfinite(al.shift):  # the scale check alone refused it
        al = replace(al, ok=True, reason=f"{al.reason}: used anyway (alignment=release, the release's rule)")
    flat = pred.reshape(-1)
    fused, counts = _fuse(sensor_depth, lambda idx: aligned_depth(flat[idx], al, clip_disparity=RELEASE_FIT_MIN),
                          mask, fusion, valid)
    return GlassDepth(al, fused, counts, fusion, pred, RELEASE_FIT_MIN)


def release_fit_exclusions(pred: np.ndarray, sensor_depth: SensorDepth, exclude: Optional[np.ndarray]) -> np.ndarray:
    """``exclude`` (or nothing) plus the pixels the release's fit leaves out: a prediction not above 1e-3 and
    a sensor reading not above 1e-3 m (a 1 mm reading of a 16-bit frame among them: float32(0.001) is not
    above float32(1e-3))."""
    with np.errstate(invalid="ignore"):
        out = ~(np.asarray(pred, dtype=np.float32) > RELEASE_FIT_MIN)
        metres = sensor_depth.metres() if isinstance(sensor_depth, UnitDepth) else \
            np.asarray(sensor_depth, dtype=np.float32)
        out |= metres <= RELEASE_FIT_MIN  # NaN compares False: an invalid reading is left out anyway
    if exclude is not None:
        out |= np.asarray(exclude, dtype=bool)
    return out


def _fuse_pass(d, raw, mask, fill, ok, scale, shift, disparity, metres, idx, values):  # pragma: no cover - numba
    """:func:`_fuse` for a 16-bit frame in one pass, into ``idx`` / ``values`` (sized by the caller: one per
    written pixel): the written pixels are the mask's (``mask`` empty: the sensor's holes), in ``fill`` mode
    those without a reading; each gets :func:`aligned_depth`'s float32 value (NaN where it has none or the fit
    was refused). Returns the number of pixels it wrote (or would have written, beyond the outputs' size), the
    number of readings, and the counts :func:`fusion_counts` is made of."""
    masked = mask.size > 0
    n_valid = n_written = n_had = n_had_good = n_good = same = 0
    for i in range(d.size):
        u = raw[i]
        has = u != 0
        n_valid += has
        m = mask[i] if masked else not has
        if not m or (fill and has):
            continue
        a = np.float32(np.nan)
        if ok:
            fitted = scale * d[i] + shift  # float32, as numpy computes it
            if fitted > 0 and fitted < np.inf:
                a = np.float32(1.0) / fitted if disparity else fitted
        good = a > 0 and a < np.inf
        if n_written < idx.size:  # (sized by the caller's count of the same rule: checked after the pass)
            idx[n_written] = i
            values[n_written] = a if good else np.float32(np.nan)
        n_good += good
        if has:
            n_had += 1
            if good:
                n_had_good += 1
                same += a == metres[u]
        n_written += 1
    return n_written, n_valid, n_had, n_had_good, n_good, same


_fuse_kernel = jit.compiled(_fuse_pass)


def _fuse_units(sensor: UnitDepth, pred: np.ndarray, mask: Optional[np.ndarray], mode: str,
                al: Alignment) -> tuple[FusedDepth, dict[str, int]]:
    """:func:`_fuse` of a 16-bit frame with :func:`aligned_depth` at the written pixels, by one compiled pass
    (the same values and counts: ``tests/protocol/maths/test_units.py``)."""
    _check_fusion(sensor, mask, mode)
    d = np.ascontiguousarray(pred, dtype=np.float32).reshape(-1)
    raw = np.ascontiguousarray(sensor.raw).reshape(-1)
    m = _NO_PIXELS if mask is None else np.ascontiguousarray(mask, dtype=bool).reshape(-1)
    args = (mode == "fill", bool(al.ok), np.float32(al.scale), np.float32(al.shift), al.space != "depth",
            sensor.targets("depth"))  # each unit's float32 metres
    # the pixels the pass writes (its own rule, counted first to size its outputs)
    if mask is None:
        n = raw.size - np.count_nonzero(raw)  # the sensor's holes
    else:
        n = np.count_nonzero(np.logical_and(m, raw == 0) if mode == "fill" else m)
    idx, values = np.empty(n, np.int64), np.empty(n, np.float32)
    written, n_valid, n_had, n_had_good, n_good, same = _fuse_kernel(d, raw, m, *args, idx, values)
    if written != n:  # the two statements of the rule disagree: a bug here, never the request's
        raise RuntimeError(f"fusion wrote {written} pixels where {n} were counted")
    counts = {"kept": n_valid - n_had + same, "replaced": n_had_good - same, "filled": n_good - n_had_good,
              "invalidated": n_had - n_had_good}
    return FusedDepth(sensor, None, idx, values), counts
