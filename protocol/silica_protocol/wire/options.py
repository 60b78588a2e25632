"""A request's meaning, in one room: the options of a frame, their rules, and what they resolve to.

``POST /v1/predict`` (form fields or query parameters) and the stream's session config share the frame
options below. Everything that reads a request reads these models: the service parses and validates a
request with them and its frame path consumes the parsed object itself (:meth:`FrameFields.check`,
:meth:`FrameFields.outputs_for`, :attr:`FrameFields.timeout_s`); the OpenAPI schema of the predict form is
generated from them (:func:`text_field_schema`); the SDK's keyword arguments and the stream's config are
these fields, checked by these models before anything is sent. Adding an option is one field here (its
type, bounds and description: the rule), the code that uses its value, and its line in ``docs/api.md``.

Every field is parsed from text as a form sends it or from JSON as the stream config sends it; a bad
value raises :class:`~silica_protocol.errors.InputError` with the field's stable error code
(:data:`ERROR_CODES`, ``bad_parameter`` when not listed), never a generic validation error. Numbers are
plain: as text, ASCII digits only (Python's ``int()`` / ``float()`` also read ``"1_0"``, Arabic-Indic and
full-width digits); from JSON (``parse(..., json=True)``: what the service reads off a stream, its config and
frame tags), JSON numbers only (pydantic's strict mode: not ``true`` for 1, not ``"7"``); never a boolean. The
SDK's keyword arguments are Python values, read as text is (a numpy scalar is a number).
"""

from __future__ import annotations

import math
import numbers
import typing
from typing import Any, ClassVar, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

from silica_protocol.errors import InputError
from silica_protocol.maths.geometry import Intrinsics
from silica_protocol.wire.outputs import ANY_MODEL, METRIC_OUTPUTS, OUTPUTS, ModelOutputs, check_format

#: field -> the error code a bad value of it gets (any other field: ``bad_parameter``)
ERROR_CODES = {"outputs": "bad_outputs", "formats": "bad_format", "intrinsics": "bad_intrinsics",
               "depth_scale": "bad_depth_scale", "timeout_ms": "bad_timeout", "deadline_ms": "bad_timeout",
               "frame_id": "bad_parameter", "seq": "bad_parameter", "stamp": "bad_parameter",
               "fusion": "bad_parameter", "resolution": "bad_parameter"}


def _split(value: Any, what: str, code: str) -> Optional[list]:
    if value is None or value == "":
        return None
    if isinstance(value, str):
        return [v.strip() for v in value.split(",") if v.strip()]
    if isinstance(value, (list, tuple)):
        return list(value)
    raise InputError(f"{what} must be a comma list or a list", code=code)


class _Fields(BaseModel):
    """Parsing from text / JSON with stable error codes, and back to form fields."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    unknown_code: ClassVar[str] = "unknown_field"

    @classmethod
    def numeric(cls) -> frozenset:
        """The fields read as numbers from text (their type says so): Python's int() / float(), and
        pydantic, would take "1_0" as 10."""
        found = cls.__dict__.get("_numeric")
        if found is None:
            found = frozenset(name for name, f in cls.model_fields.items() if _is_numeric(f.annotation))
            setattr(cls, "_numeric", found)
        return found

    @classmethod
    def parse(cls, data: dict, *, json: bool = False):
        """Validate text or Python values (``json=False``: form fields, query parameters, the SDK's keywords) or
        JSON (``json=True``: what the service reads off a stream); a bad one raises :class:`InputError` with
        its stable code."""
        unknown = sorted(set(data) - set(cls.model_fields))
        if unknown:
            raise InputError(f"unknown fields {unknown}; accepted: {', '.join(cls.model_fields)}",
                             code=cls.unknown_code)
        numeric = cls.numeric()
        for name, value in data.items():
            if name not in numeric:
                continue
            code = ERROR_CODES.get(name, "bad_parameter")
            if isinstance(value, bool):
                raise InputError(f"{name}: {value!r} is not a number", code=code)
            if isinstance(value, str) and "_" in value:
                raise InputError(f"{name}: {value!r} is not a plain number (no '_' separators)", code=code)
            if isinstance(value, str) and not value.isascii():
                raise InputError(f"{name}: {value[:64]!r} is not a plain number (ASCII digits only)", code=code)
        try:
            return cls.model_validate({k: v for k, v in data.items() if v is not None}, strict=json,
                                      context={"json": json})
        except ValidationError as exc:
            e = exc.errors()[0]
            name = str(e["loc"][0]) if e.get("loc") else ""
            raise InputError(f"{name}: {e['msg']} (got {e.get('input')!r})", code=ERROR_CODES.get(name, "bad_parameter"))

    def to_fields(self) -> dict[str, str]:
        """The form fields of these options, as text (fields left at their default are left out)."""
        out: dict[str, str] = {}
        for name in self.model_fields_set:
            value = getattr(self, name)
            if value is None or name == "type":
                continue
            if name == "outputs":
                out[name] = ",".join(value)
            elif name == "formats":
                if value:
                    out[name] = ",".join(f"{k}:{v}" for k, v in value.items())
            elif name == "intrinsics":
                out[name] = ",".join(repr(float(v)) for v in value)
            elif isinstance(value, float):
                out[name] = str(int(value)) if value.is_integer() and abs(value) < 1e15 else repr(value)
            else:
                out[name] = str(value)
        return out


class FrameMeta(_Fields):
    """What a client tags a frame with, echoed in its answer (HTTP: under ``frame``; stream: flat)."""

    frame_id: Optional[str] = Field(None, max_length=256, description="echoed with the answer (at most 256 chars)")
    seq: Optional[int] = Field(None, ge=-(2 ** 63), le=2 ** 63 - 1, description="echoed with the answer (int64)")
    stamp: Optional[float] = Field(None, allow_inf_nan=False, description="echoed with the answer (finite)")

    def tags(self) -> dict:
        """The tags as the answer echoes them (``frame``): each of the three, null where not sent."""
        return {"frame_id": self.frame_id, "seq": self.seq, "stamp": self.stamp}


class FrameFields(_Fields):
    """The options of one frame, shared by HTTP predict requests and stream sessions."""

    outputs: Optional[tuple[str, ...]] = Field(
        None, description="comma list of " + ", ".join(OUTPUTS) + " (those the model has: see /v1/info); "
        "default mask,disparity (depth-only models: depth_map), + fused_depth with depth, + points with intrinsics",
        examples=["mask,fused_depth"])
    formats: dict[str, str] = Field(
        default_factory=dict, description="comma list output:encoding (defaults: the first encoding of each output)",
        examples=["mask:rle,fused_depth:f32.zst"])
    intrinsics: Optional[tuple[float, float, float, float]] = Field(
        None, description="fx,fy,cx,cy in pixels of the image as sent (needed for points)", examples=["921,921,642,359"])
    depth_scale: float = Field(1000.0, description="16-bit PNG depth units per metre (1000 = millimetres)")
    fusion: Literal["replace", "fill"] = Field(
        "replace", description="inside the glass mask: `replace` the sensor's readings with the aligned model depth "
        "(the paper's rule), or `fill` only the pixels the sensor has no reading for (keeps every reading)")
    resolution: Literal["input", "model"] = Field(
        "input", description="`input`: outputs at the image's (or the depth's) size; `model`: the maps (mask, "
        "glass_prob, disparity, depth_map) at the model's processing size, with `maps` in the answer saying how to "
        "enlarge them (edge fusion: the robot aligns and fuses itself); metric outputs need `input`")
    mask_threshold: Optional[float] = Field(
        None, gt=0, lt=1, allow_inf_nan=False, description="glass where glass_prob > mask_threshold, in (0, 1); "
        "default: the checkpoint's (/v1/info model.mask_threshold); with resolution=model, `maps.mask_threshold`")
    alignment: Literal["checked", "release"] = Field(
        "checked", description="`checked`: a fit with a non-positive scale is refused and a pixel whose aligned "
        "disparity is not positive has no depth; `release`: the paper authors' release's rule (its pixel selection, "
        "any fitted scale used, the aligned disparity clipped at >= 1e-3: every glass pixel gets a depth, up to "
        "1000 m); disparity models only (docs/models.md)")

    @field_validator("outputs", mode="before")
    @classmethod
    def _outputs(cls, value):
        names = _split(value, "outputs", "bad_outputs")
        if not names:
            return None
        names = [str(n).strip() for n in names]
        for n in names:
            if n not in OUTPUTS:
                raise InputError(f"unknown output {n!r}; choose from {', '.join(OUTPUTS)}", code="bad_outputs")
        return tuple(dict.fromkeys(names))

    @field_validator("formats", mode="before")
    @classmethod
    def _formats(cls, value):
        if value is None or value == "":
            return {}
        if isinstance(value, str):
            pairs = {}
            for part in _split(value, "formats", "bad_format") or ():
                if ":" not in part:
                    raise InputError(f"formats entries are 'output:encoding', got {part!r}", code="bad_format")
                k, v = part.split(":", 1)
                if k.strip() in pairs:
                    raise InputError(f"formats names {k.strip()!r} twice", code="bad_format")
                pairs[k.strip()] = v.strip()
            value = pairs
        if not isinstance(value, dict):
            raise InputError("formats must be 'output:encoding,...' or an object", code="bad_format")
        for k, v in value.items():
            check_format(str(k), str(v))
        return {str(k): str(v) for k, v in value.items()}

    @model_validator(mode="after")
    def _formats_name_requested_outputs(self):
        extra = sorted(set(self.formats) - set(self.outputs)) if self.outputs is not None else []
        if extra:
            raise InputError(f"formats names {', '.join(extra)}, which outputs does not ask for "
                             f"({', '.join(self.outputs)})", code="bad_format")
        return self

    @field_validator("intrinsics", mode="before")
    @classmethod
    def _intrinsics(cls, value):
        if value is None or value == "":
            return None
        if isinstance(value, Intrinsics):
            value = (value.fx, value.fy, value.cx, value.cy)
        if isinstance(value, str):
            i = Intrinsics.parse(value)
            return i.fx, i.fy, i.cx, i.cy
        if not isinstance(value, (list, tuple)) or len(value) != 4:
            raise InputError("intrinsics must be four numbers [fx, fy, cx, cy]", code="bad_intrinsics")
        if not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in value):  # (np.bool_ is not Real)
            raise InputError(f"intrinsics are not numbers: {value!r}", code="bad_intrinsics")
        i = Intrinsics(*(float(v) for v in value))
        return i.fx, i.fy, i.cx, i.cy

    @field_validator("depth_scale", mode="before")
    @classmethod
    def _depth_scale(cls, value, info: ValidationInfo):
        scale = _positive(value, "depth_scale", "units per metre", "bad_depth_scale", _from_json(info))
        return 1000.0 if scale is None else scale

    # --- the rules between fields, and against the model: what holds for every frame of these options

    def check(self, model: ModelOutputs = ANY_MODEL) -> None:
        """The outputs are the model's (else ``output_unavailable``), points come with intrinsics
        (``intrinsics_required``), and ``resolution=model`` names maps only (``bad_parameter``). The service
        checks a stream's config with it once, and every frame (:meth:`outputs_for`)."""
        missing = [o for o in (self.outputs or ()) if o not in model.available]
        if missing:
            raise InputError(f"this model cannot give {', '.join(missing)}: "
                             + ("it has no glass head (a depth-only checkpoint); "
                                if "mask" not in model.available else "")
                             + f"available: {', '.join(model.available)}", code="output_unavailable")
        if self.outputs is not None and "points" in self.outputs and self.intrinsics is None:
            raise InputError("points need intrinsics 'fx,fy,cx,cy'", code="intrinsics_required")
        if self.alignment == "release" and "disparity" not in model.available:
            raise InputError("alignment=release is the paper's release's rule for a disparity map; this model "
                             "predicts depth", code="bad_parameter")
        if self.resolution == "model":
            metric = [o for o in (self.outputs or ()) if o in METRIC_OUTPUTS]
            if self.outputs is None or metric:
                raise InputError("resolution=model gives the maps only: name them in `outputs` (mask, glass_prob, "
                                 f"disparity, depth_map){'; not ' + ', '.join(metric) if metric else ''}",
                                 code="bad_parameter")

    def outputs_for(self, has_depth: bool, model: ModelOutputs = ANY_MODEL) -> tuple[str, ...]:
        """The outputs of one frame: :meth:`check`, then metric outputs need depth (``depth_required``);
        none named: the model's default (``model.base``), + ``fused_depth`` with depth, + ``points`` with
        depth and intrinsics."""
        self.check(model)
        if self.outputs is None:
            outs = list(model.base)
            if has_depth:
                outs.append("fused_depth")
                if self.intrinsics is not None:
                    outs.append("points")
            return tuple(outs)
        missing_depth = [o for o in self.outputs if o in METRIC_OUTPUTS]
        if missing_depth and not has_depth:
            raise InputError(f"{', '.join(missing_depth)} need sensor depth: send `depth` with the image",
                             code="depth_required")
        return self.outputs

    def intrinsics_obj(self) -> Optional[Intrinsics]:
        return Intrinsics(*self.intrinsics) if self.intrinsics is not None else None

    # --- the deadline: a field of the request, its default and its bound the service's settings

    #: the field holding the deadline in milliseconds (``timeout_ms`` over HTTP, ``deadline_ms`` in a stream)
    timeout_field: ClassVar[str] = "timeout_ms"

    def with_deadline(self, default_ms: float, max_ms: float):
        """These options with the deadline resolved: the timeout field as sent, which must lie in
        (0, ``max_ms``] (``bad_timeout``), or ``default_ms``."""
        ms = getattr(self, self.timeout_field)
        if ms is None:
            return self.model_copy(update={self.timeout_field: float(default_ms)})
        if not 0 < ms <= max_ms:
            raise InputError(f"{self.timeout_field} must lie in (0, {max_ms:g}], got {ms:g}", code="bad_timeout")
        return self

    @property
    def timeout_s(self) -> float:
        """The deadline in seconds from the frame's arrival (:meth:`with_deadline` resolves it)."""
        ms = getattr(self, self.timeout_field)
        if ms is None:
            raise ValueError(f"{type(self).__name__}: no deadline yet (with_deadline resolves it)")
        return ms / 1000.0

    def echo(self) -> dict:
        """What the service took these options as, JSON-ready (the stream's ``ready`` message): every frame
        option, null where not given, the deadline resolved."""
        out = {name: _jsonable(getattr(self, name)) for name in FrameFields.model_fields}
        ms = getattr(self, self.timeout_field)
        out[self.timeout_field] = round(ms, 3) if ms is not None else None
        return out


def _jsonable(value):
    return list(value) if isinstance(value, tuple) else dict(value) if isinstance(value, dict) else value


def _is_numeric(annotation) -> bool:
    """int or float (optional), or a tuple of floats."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    kind = args[0] if typing.get_origin(annotation) is typing.Union and len(args) == 1 else annotation
    if kind in (int, float):
        return True
    return typing.get_origin(kind) is tuple and all(a in (int, float) for a in typing.get_args(kind))


def _from_json(info: ValidationInfo) -> bool:
    return bool((info.context or {}).get("json"))


def _positive(value, name: str, unit: str, code: str, json: bool = False) -> Optional[float]:
    """A finite number > 0 from text or JSON (None when not given), else :class:`InputError` ``code``. From
    JSON, only a JSON number; never a boolean."""
    if value is None or (value == "" and not json):
        return None
    try:
        if isinstance(value, bool) or (json and not isinstance(value, (int, float))):
            raise TypeError(f"{type(value).__name__} is not a number")
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number ({unit}), got {value!r}", code=code)
    if not (math.isfinite(x) and x > 0):
        raise InputError(f"{name} must be a positive number ({unit}), got {value!r}", code=code)
    return x


def _finite_ms(value, name: str, json: bool = False) -> Optional[float]:
    return _positive(value, name, "milliseconds", "bad_timeout", json)


class PredictFields(FrameFields, FrameMeta):
    """``POST /v1/predict``'s text fields (multipart form fields, or query parameters with a raw body)."""

    timeout_ms: Optional[float] = Field(
        None, gt=0, description="deadline in ms from arrival, at most SILICA_MAX_TIMEOUT_MS (default "
        "SILICA_DEFAULT_TIMEOUT_MS); still queued past it -> 504, never computed")

    @field_validator("timeout_ms", mode="before")
    @classmethod
    def _timeout(cls, value, info: ValidationInfo):
        return _finite_ms(value, "timeout_ms", _from_json(info))


class StreamConfig(FrameFields):
    """``WS /v1/stream``'s first message: the session's options (every frame shares them)."""

    timeout_field: ClassVar[str] = "deadline_ms"
    unknown_code: ClassVar[str] = "bad_config"

    type: Literal["config"] = Field("config", description="always `config`")
    deadline_ms: Optional[float] = Field(
        None, gt=0, description="per-frame deadline in ms from arrival (default SILICA_STREAM_DEADLINE_MS)")

    @field_validator("deadline_ms", mode="before")
    @classmethod
    def _deadline(cls, value, info: ValidationInfo):
        return _finite_ms(value, "deadline_ms", _from_json(info))

    @classmethod
    def parse(cls, data: Any, *, json: bool = False) -> "StreamConfig":
        if not isinstance(data, dict):
            raise InputError("the first message must be a JSON object (the session config)", code="bad_config")
        if data.get("type", "config") != "config":
            raise InputError("the first message must be the session config", code="bad_config")
        return super().parse(data, json=json)  # type: ignore[return-value]

    def to_message(self) -> dict:
        """The config message, as JSON-ready values (what the SDK's stream sends)."""
        msg: dict[str, Any] = {"type": "config"}
        for name in self.model_fields_set - {"type"}:
            value = getattr(self, name)
            if value is not None:
                msg[name] = list(value) if isinstance(value, tuple) else value
        return msg


def text_field_schema(model: type[_Fields]) -> dict[str, dict]:
    """OpenAPI schemas of a model's fields as they travel in a form or a query string (text): comma lists
    are strings, numbers keep their bounds; descriptions and examples are the fields' own."""
    out: dict[str, dict] = {}
    for name, f in model.model_fields.items():
        if name == "type":
            continue
        args = [a for a in typing.get_args(f.annotation) if a is not type(None)] or [f.annotation]
        kind = args[0]
        if kind is float:
            schema: dict[str, Any] = {"type": "number"}
        elif kind is int:
            schema = {"type": "integer"}
        else:
            schema = {"type": "string"}
        for meta in f.metadata:
            if getattr(meta, "gt", None) is not None:
                schema["exclusiveMinimum"] = meta.gt
            if getattr(meta, "ge", None) is not None:
                schema["minimum"] = meta.ge
            if getattr(meta, "lt", None) is not None:
                schema["exclusiveMaximum"] = meta.lt
            if getattr(meta, "le", None) is not None:
                schema["maximum"] = meta.le
            if getattr(meta, "max_length", None) is not None:
                schema["maxLength"] = meta.max_length
        if isinstance(f.default, (int, float, str)) and not isinstance(f.default, bool):
            schema["default"] = f.default
        if f.description:
            schema["description"] = f.description
        if f.examples:
            schema["example"] = f.examples[0]
        out[name] = schema
    return out


def describe(model: type[_Fields], names, indent: int = 4) -> str:
    """``names``' descriptions from ``model``, one line each, for a docstring (the SDK's keyword arguments
    are the request's fields: their docs are the fields' own)."""
    return "\n".join(f"{' ' * indent}{name}: {model.model_fields[name].description}" for name in names)
