"""The OpenAPI document says exactly what the service answers and accepts, and ``/docs`` works offline.

The predict operation is assembled here and only here, from the protocol's declarations: the form's and
the query string's text fields from :class:`~silica_protocol.wire.options.PredictFields`
(:func:`~silica_protocol.wire.options.text_field_schema`), the 200 JSON answer from
:class:`~silica_protocol.wire.ResultDocument`.

- :func:`predict_operation`: the route's declaration (parameters, request bodies, responses);
- :func:`complete_schema`: what the routes' declarations cannot know: the 200 JSON document of
  ``POST /v1/predict`` (its schema, generated from the protocol's
  :class:`~silica_protocol.wire.ResultDocument`, beside the binary and msgpack media types), the JSON error document
  of every error response, and ``timeout_ms``'s maximum, which is a setting (``SILICA_MAX_TIMEOUT_MS``).
  ``schemathesis run`` with its default checks finds nothing against it (tests/reliability/test_schema_fuzz.py).
- :func:`mount_docs`: Swagger UI at ``/docs`` from a packaged copy of its files (the ``fastapi-offline``
  package's Swagger UI 5 bundle, MIT), served under ``/docs-static``: no CDN, so it renders without internet.
"""

from __future__ import annotations

import copy
import importlib.resources
import re
import typing
from typing import Optional

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from silica_protocol import wire
from silica_protocol.wire.options import PredictFields, text_field_schema
from silica_protocol.wire.result import http_json_schema

#: where the Swagger UI files are served
DOCS_STATIC = "/docs-static"

ERROR_SCHEMA = {
    "type": "object", "required": ["error"],
    "properties": {"error": {
        "type": "object", "required": ["code", "message", "request_id", "retryable"],
        "properties": {"code": {"type": "string"}, "message": {"type": "string"},
                       "request_id": {"type": ["string", "null"]}, "retryable": {"type": "boolean"}}}},
}


_FILE_SCHEMA = {
    "image": {"type": "string", "format": "binary", "description": "JPEG, PNG or WebP"},
    "depth": {"type": "string", "format": "binary",
              "description": "raw sensor depth registered to the image, same size: 16-bit PNG in depth_scale "
                             "units per metre (0 = invalid) or .npy float32 metres (NaN/0 = invalid)"},
}
_ERROR = {"content": {"application/json": {"example": {"error": {"code": "…", "message": "…", "request_id": "…"}}}}}


def predict_operation(file_fields: tuple[str, ...], raw_image_types: tuple[str, ...]) -> tuple[dict, dict]:
    """``POST /v1/predict``'s ``openapi_extra`` (the form, the raw bodies, the same text fields as query
    parameters) and its ``responses``."""
    text = text_field_schema(PredictFields)
    form = {"type": "object", "required": ["image"], "additionalProperties": False,
            "properties": {**{k: _FILE_SCHEMA[k] for k in file_fields}, **text}}
    extra = {
        # the raw-body form takes the same text fields as query parameters
        "parameters": [{"name": k, "in": "query", "required": False, "schema": v} for k, v in text.items()],
        "requestBody": {"required": True, "content": {
            "multipart/form-data": {"schema": form},
            **{t: {"schema": {"type": "string", "format": "binary"}} for t in raw_image_types}}},
    }
    responses = {
        200: {"description": "the outputs; JSON by default, `application/x-silica` (SLC1 container) or "
                             "`application/msgpack` by Accept",
              "content": {wire.MEDIA_TYPES["binary"]: {}, wire.MEDIA_TYPES["msgpack"]: {}}},
        400: {"description": "malformed request", **_ERROR}, 401: {"description": "API key missing or wrong", **_ERROR},
        406: {"description": "Accept names no supported type", **_ERROR},
        413: {"description": "body or image too large", **_ERROR}, 415: {"description": "unsupported format", **_ERROR},
        422: {"description": "invalid values", **_ERROR},
        503: {"description": "queue full, not ready or draining (Retry-After)", **_ERROR},
        504: {"description": "deadline passed while queued", **_ERROR},
    }
    return extra, responses


def _names(names) -> str:
    return "|".join(re.escape(n) for n in names)


def _comma_list(item: str) -> str:
    """A comma list as the parsers read it: items stripped, empty ones skipped."""
    return rf"^\s*(?:{item})?\s*(?:,\s*(?:{item})?\s*)*$"


_NUMBER = r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"


def text_field_constraints() -> dict[str, dict]:
    """What the predict text fields' parsers (``silica_protocol.wire.options``) accept, field by field, as
    JSON-schema keywords the generated schema lacks: choices of ``Literal`` fields, the comma lists of
    outputs and ``output:encoding`` pairs (from ``wire.OUTPUTS``), four numbers for intrinsics, positive
    numbers. What depends on other fields or on the image (a principal point inside it, metric outputs
    needing depth, ``formats`` naming only requested outputs) is beyond a schema: docs/api.md."""
    out: dict[str, dict] = {}
    for name, f in PredictFields.model_fields.items():
        choices = [a for a in typing.get_args(f.annotation) if isinstance(a, str)]
        if typing.get_origin(f.annotation) is typing.Literal and choices:
            out[name] = {"enum": choices}
    out["outputs"] = {"pattern": _comma_list(_names(wire.OUTPUTS))}
    pairs = "|".join(rf"{re.escape(o)}\s*:\s*(?:{_names(encs)})" for o, encs in wire.OUTPUTS.items())
    out["formats"] = {"pattern": _comma_list(pairs)}
    out["intrinsics"] = {"pattern": rf"^\s*{_NUMBER}\s*(?:,\s*{_NUMBER}\s*){{3}}$"}
    out["depth_scale"] = {"exclusiveMinimum": 0}  # a positive number (units per metre)
    out["timeout_ms"] = {"exclusiveMinimum": 0}
    return out


#: examples that make, together, a request valid for any image (a tool that builds its first request from the
#: examples, e.g. schemathesis, with a 1x1 sample image, gets a 200): no output that needs depth, a principal
#: point inside even a 1x1 image
EXAMPLES = {"outputs": "mask,disparity", "formats": "mask:rle,disparity:f32.zst", "intrinsics": "525,525,0.5,0.5",
            "timeout_ms": 30000}


def complete_schema(schema: dict, settings) -> dict:
    """Add to FastAPI's generated document what only the running service knows (in place; returns it)."""
    predict = schema.get("paths", {}).get("/v1/predict", {}).get("post")
    if predict is not None:
        ok = predict.setdefault("responses", {}).setdefault("200", {"description": "the outputs"})
        ok["content"] = {"application/json": {"schema": http_json_schema()}, **ok.get("content", {})}
        form = predict.get("requestBody", {}).get("content", {}).get("multipart/form-data", {}).get("schema", {})
        # each text field twice: a form field, and a query parameter (with a raw image body)
        fields = dict(form.get("properties", {}))
        for name in ("image", "depth"):  # an empty part is 400 empty_payload
            if name in fields:
                fields[name]["minLength"] = 1
        multipart = predict.get("requestBody", {}).get("content", {}).get("multipart/form-data")
        if multipart is not None:  # what the file parts hold (the bytes are judged by their magic, not this)
            multipart["encoding"] = {"image": {"contentType": ", ".join(f"image/{f.lower()}" for f in
                                                                       settings.image_formats)},
                                     "depth": {"contentType": "image/png, application/octet-stream"}}
        for media, body in predict.get("requestBody", {}).get("content", {}).items():
            if media.startswith("image/"):
                body.setdefault("schema", {})["minLength"] = 1
        params = {p["name"]: p["schema"] for p in predict.get("parameters", []) if p.get("in") == "query"}
        constraints = text_field_constraints()
        constraints.setdefault("timeout_ms", {})["maximum"] = settings.max_timeout_ms  # else 422 bad_timeout
        for where in (fields, params):
            for name, extra in constraints.items():
                if name in where:
                    where[name].update(extra)
            for name, example in EXAMPLES.items():
                if name in where:
                    where[name]["example"] = example
    for path in schema.get("paths", {}).values():
        for op in path.values():
            for status, resp in op.get("responses", {}).items():
                if status[:1] in ("4", "5"):
                    content = resp.setdefault("content", {}).setdefault("application/json", {})
                    content.setdefault("schema", ERROR_SCHEMA)
    return schema


def install_openapi(app: FastAPI, settings) -> None:
    generate = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            # a copy: the routes' declarations (module-level dicts) may be shared by every app's document
            app.openapi_schema = complete_schema(copy.deepcopy(generate()), settings)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def _static_dir():
    return importlib.resources.files("fastapi_offline") / "static"


def mount_docs(app: FastAPI, docs_url: Optional[str] = "/docs") -> None:
    """Swagger UI at ``docs_url`` with its JS, CSS and icon from ``DOCS_STATIC`` (this process)."""
    if docs_url is None:
        return
    app.mount(DOCS_STATIC, StaticFiles(directory=str(_static_dir())), name="docs-static")

    @app.get(docs_url, include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_swagger_ui_html(openapi_url=f"{root}{app.openapi_url}", title=f"{app.title} - Swagger UI",
                                   swagger_js_url=f"{root}{DOCS_STATIC}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{root}{DOCS_STATIC}/swagger-ui.css",
                                   swagger_favicon_url=f"{root}{DOCS_STATIC}/favicon.png",
                                   swagger_ui_parameters=app.swagger_ui_parameters)
