"""Depth kept as what it is on the wire: integer units (a sensor's 16-bit frame) and a fused frame that is
the sensor's frame plus the pixels fusion wrote. Float metres, or integer units at another scale, are made
only when something asks for them.

A robot's depth arrives as uint16 millimetres and, for ``fused_depth``, goes back as uint16 millimetres
with only the glass pixels changed: kept as units, those pixels are the only ones converted, and the
encoded millimetres are bitwise those of converting the whole float frame (``tests/protocol/maths/test_units.py``).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Optional

import numpy as np

from silica_protocol import jit
from silica_protocol.errors import InputError

_F32_MAX = float(np.finfo(np.float32).max)
_F32_NORMAL_MIN = float(np.finfo(np.float32).tiny)  # the smallest normal float32


def depth_to_units(depth_m: np.ndarray, scale: float = 1000.0) -> np.ndarray:
    """Float metres (NaN/<=0 = invalid) -> uint16 ``round(depth * scale)``, 0 where invalid or where the
    value does not fit in 16 bits. Any shape.

    >>> depth_to_units(np.array([[1.2344, np.nan, 0.0, 70.0]], np.float32)).tolist()
    [[1234, 0, 0, 0]]
    """
    units = np.multiply(depth_m, scale, dtype=np.float64)  # float64: exact rounding for every float32 depth
    np.rint(units, out=units)  # NaN and inf stay NaN and inf
    with np.errstate(invalid="ignore"):
        units[~((units >= 1) & (units <= 65535))] = 0  # NaN compares False: invalid too
    return units.astype(np.uint16)


def units_to_metres(units: np.ndarray, scale: float) -> np.ndarray:
    """Integer units -> float32 metres, NaN where 0; refuses a scale that is not positive or that overflows
    float32 (``bad_depth``).

    >>> units_to_metres(np.array([0, 1500], np.uint16), 1000.0).tolist()
    [nan, 1.5]
    """
    _check_scale(scale, int(units.max(initial=0)))
    return _metres(units, scale)


def _metres(units: np.ndarray, scale: float) -> np.ndarray:
    """float32 ``units / scale``, NaN where 0, for a checked scale. Divided in float32 where the scale is a
    normal float32; a scale outside that range is divided in float64 and the quotient rounded once (in float32
    a subnormal scale loses its precision, and 1 unit at a scale of 1 / float32-max came out infinite)."""
    out = np.divide(units, scale, dtype=np.float32) if _F32_NORMAL_MIN <= scale <= _F32_MAX else \
        (units / scale).astype(np.float32)
    out[units == 0] = np.nan
    return out


@lru_cache(maxsize=8)
def _unit_tables(scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Every 16-bit unit's float32 metres (NaN at 0) and float64 disparity ``float32(1) / metres``, for a
    checked scale: a lookup is then one gather per pixel, and the values are exactly :func:`_metres`'s."""
    with np.errstate(over="ignore"):  # units above the frame's own top may overflow a tiny scale: never looked up
        metres = _metres(np.arange(65536, dtype=np.uint16), scale)
    with np.errstate(divide="ignore"):
        disparity = (np.float32(1.0) / metres).astype(np.float64)
    metres.flags.writeable = disparity.flags.writeable = False
    return metres, disparity


def unit_metres(units: np.ndarray, scale: float) -> np.ndarray:
    """float32 metres of uint16 units at a checked scale (NaN at 0), by table: exactly :func:`units_to_metres`'s."""
    return _unit_tables(scale)[0].take(units)


def _check_scale(scale: float, top: int) -> None:
    if not (scale > 0 and np.isfinite(scale)):
        raise InputError(f"depth_scale must be a positive number, got {scale}")
    if top / scale > _F32_MAX:  # a scale like 1e-300 overflows
        raise InputError(f"depth_scale {scale:g} turns the readings into infinite metres: wrong depth_scale?",
                         code="bad_depth")


class UnitDepth:
    """A depth frame as integer units: ``raw`` ``[H, W]`` uint16 (0 = no reading), ``scale`` units per metre.

    >>> d = UnitDepth(np.array([[0, 1500]], np.uint16), 1000.0)
    >>> d.shape, d.metres().tolist(), d.valid().tolist()
    ((1, 2), [[nan, 1.5]], [[False, True]])
    """

    def __init__(self, raw: np.ndarray, scale: float):
        raw = np.asarray(raw)
        if raw.ndim != 2 or raw.dtype.kind != "u" or raw.dtype.itemsize > 2:
            raise InputError(f"unit depth must be 2-D uint8 or uint16, got {raw.dtype} {raw.shape}", code="bad_depth")
        self.raw = raw.astype(np.uint16, copy=False)
        self.scale = float(scale)
        self.top = int(self.raw.max(initial=0))
        _check_scale(self.scale, self.top)
        self._metres: Optional[np.ndarray] = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.raw.shape  # type: ignore[return-value]

    def valid(self) -> np.ndarray:
        """Boolean ``[H, W]``: the pixels with a reading."""
        return self.raw != 0

    def metres(self) -> np.ndarray:
        """Float32 metres ``[H, W]``, NaN where there is no reading (made once)."""
        if self._metres is None:
            self._metres = units_to_metres(self.raw, self.scale)
        return self._metres

    def units_at(self, where: np.ndarray) -> np.ndarray:
        """The units of some pixels: ``where`` a boolean ``[H, W]`` or flat indices."""
        return self.raw[where] if where.dtype == bool else self.raw.reshape(-1)[where]

    def metres_at(self, where: np.ndarray) -> np.ndarray:
        """The metres of some pixels only: ``where`` a boolean ``[H, W]`` or flat indices; each value exactly
        what :meth:`metres` has there."""
        if self._metres is not None:
            return self._metres[where] if where.dtype == bool else self._metres.reshape(-1)[where]
        return unit_metres(self.units_at(where), self.scale)

    def target_at(self, where: np.ndarray, space: str) -> np.ndarray:
        """What a fit targets at some pixels, in float64: ``float32(1) / metres`` (``space="disparity"``) or the
        metres (``"depth"``), each exactly the float32 value :meth:`metres` gives."""
        return self.targets(space).take(self.units_at(where)).astype(np.float64, copy=False)

    def targets(self, space: str) -> np.ndarray:
        """What a fit targets for every unit, indexed by unit (:meth:`target_at`'s table): float64 disparity, or
        (``space="depth"``) the float32 metres :meth:`metres` has."""
        metres, disparity = _unit_tables(self.scale)
        return disparity if space == "disparity" else metres

    def to_units(self, scale: float = 1000.0) -> np.ndarray:
        """uint16 units at ``scale``: the frame itself when that is its own scale."""
        return self.raw if scale == self.scale else depth_to_units(self.metres(), scale)

    def __array__(self, dtype=None, copy=None):  # np.asarray(d): the metres
        return _as_array(self.metres(), dtype, copy)


class FusedDepth:
    """A fused frame held as its sensor frame (:class:`UnitDepth` or float metres, NaN invalid) plus the
    pixels fusion wrote: flat indices ``idx`` and their float32 metres ``values`` (NaN: no depth). Made into
    float metres (:meth:`metres`) or integer units (:meth:`to_units`) when asked.
    """

    def __init__(self, sensor, valid: Optional[np.ndarray], idx: np.ndarray, values: np.ndarray):
        # ``valid``: the sensor's readings (``valid_depth``); for a UnitDepth it may be None (its units say it)
        self.sensor, self.valid, self.idx, self.values = sensor, valid, idx, values
        self._metres: Optional[np.ndarray] = None

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.sensor.shape)  # type: ignore[return-value]

    def metres(self) -> np.ndarray:
        """Float32 ``[H, W]``: the sensor where valid, NaN where not, the written pixels' values (made once)."""
        if self._metres is None:
            if isinstance(self.sensor, UnitDepth):
                out = self.sensor.metres().copy()
            else:
                out = np.where(self.valid, np.asarray(self.sensor, dtype=np.float32), np.float32(np.nan))
            out.reshape(-1)[self.idx] = self.values
            self._metres = out
        return self._metres

    def to_units(self, scale: float = 1000.0) -> np.ndarray:
        """uint16 ``round(metres * scale)``, 0 = invalid: from the sensor's own units when they are at
        ``scale`` (only the written pixels converted), else from :meth:`metres`."""
        if isinstance(self.sensor, UnitDepth) and self.sensor.scale == scale:
            out = self.sensor.raw.copy()
            if jit.AVAILABLE:  # (raw is uint16: UnitDepth makes it so)
                _write_units(out.reshape(-1), self.idx, self.values, float(scale))
            else:
                out.reshape(-1)[self.idx] = depth_to_units(self.values, scale)
            return out
        return depth_to_units(self.metres(), scale)

    def __array__(self, dtype=None, copy=None):  # np.asarray(d): the metres
        return _as_array(self.metres(), dtype, copy)


def _units_at(out, idx, values, scale):  # pragma: no cover - compiled by numba (tested through it)
    """``out[idx] = depth_to_units(values, scale)`` in one pass (the same float64 rounding and range)."""
    for k in range(idx.size):
        u = np.rint(np.float64(values[k]) * scale)
        out[idx[k]] = np.uint16(u) if (u >= 1.0 and u <= 65535.0) else np.uint16(0)


_write_units = jit.compiled(_units_at)


def _as_array(m: np.ndarray, dtype, copy) -> np.ndarray:
    return m.astype(dtype or m.dtype, copy=bool(copy)) if (dtype is not None or copy) else m
