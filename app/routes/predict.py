"""``POST /v1/predict``: one frame in (multipart form or a raw image body), outputs out (JSON,
``application/x-silica`` or msgpack by ``Accept``)."""

from __future__ import annotations

import asyncio
from typing import Optional

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response
from starlette.datastructures import UploadFile
from starlette.requests import ClientDisconnect

from silica_protocol import wire
from silica_protocol.wire.options import PredictFields

from ..errors import ServiceError, error_response, request_id_of, to_service_error
from ..http.auth import api_key_required, client_identity
from ..http.negotiation import choose_kind
from ..http.openapi import predict_operation
from ..runtime import RuntimeDep, SettingsDep

router = APIRouter(tags=["predict"])

RAW_IMAGE_TYPES = ("image/jpeg", "image/png", "image/webp")
FILE_FIELDS = ("image", "depth")
TEXT_FIELDS = tuple(PredictFields.model_fields)  # declared once, in silica_protocol.wire.options

_OPENAPI, _RESPONSES = predict_operation(FILE_FIELDS, RAW_IMAGE_TYPES)
#: the answer's type is chosen by `Accept` (JSON, binary, msgpack): a cache must key on it
VARY = {"Vary": "Accept"}


async def _until_disconnect(receive) -> None:
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            return


async def _read_request(request: Request) -> tuple[bytes, Optional[bytes], dict]:
    """(image bytes, depth bytes or None, text fields) from a multipart form or a raw image body."""
    fields: dict = {}
    for k, v in request.query_params.multi_items():
        if k in FILE_FIELDS:
            raise ServiceError("bad_request", f"{k} cannot be a query parameter")
        if k in fields:  # one value per field: never the last one silently
            raise ServiceError("bad_request", f"{k} was sent twice")
        if k != "api_key":
            fields[k] = v
    in_form: set = set()
    ctype = request.headers.get("content-type", "")
    media = ctype.split(";")[0].strip().lower()
    if media == "multipart/form-data":
        form = await request.form(max_files=len(FILE_FIELDS), max_fields=len(TEXT_FIELDS) + 4,
                                  max_part_size=64 * 1024)
        try:
            files: dict[str, bytes] = {}
            for k, v in form.multi_items():
                if k in FILE_FIELDS:
                    if not isinstance(v, UploadFile):
                        raise ServiceError("missing_image" if k == "image" else "bad_request",
                                           f"{k} must be a file part (filename=...), not a text field")
                    if k in files:
                        raise ServiceError("bad_request", f"{k} was sent twice")
                    files[k] = await v.read()
                else:
                    if k not in TEXT_FIELDS:  # (a file part under another name, e.g. `Image`, is no text field)
                        raise _unknown([k])
                    if k in in_form:
                        raise ServiceError("bad_request", f"{k} was sent twice")
                    in_form.add(k)
                    fields[k] = v if isinstance(v, str) else None
                    if fields[k] is None:
                        raise ServiceError("bad_request", f"{k} must be a text field, not a file")
        finally:
            await form.close()
        if "image" not in files:
            raise ServiceError("missing_image", "the form has no `image` file part")
        image, depth = files["image"], files.get("depth")
    elif media in RAW_IMAGE_TYPES:
        image, depth = await request.body(), None
    else:
        raise ServiceError("unsupported_media_type",
                           f"Content-Type {media or '(none)'!r} is not accepted; send multipart/form-data or "
                           f"a raw {', '.join(RAW_IMAGE_TYPES)} body")
    unknown = sorted(set(fields) - set(TEXT_FIELDS))
    if unknown:
        raise _unknown(unknown)
    return image, depth, fields


def _unknown(names) -> ServiceError:
    return ServiceError("unknown_field", f"unknown fields {sorted(names)}; accepted: {', '.join(FILE_FIELDS + TEXT_FIELDS)}")


@router.post("/v1/predict", operation_id="predict", summary="Glass mask, disparity and metric depth for one frame",
             dependencies=[Depends(api_key_required)], openapi_extra=_OPENAPI, responses=_RESPONSES,
             response_class=Response)
async def predict(request: Request, rt: RuntimeDep, settings: SettingsDep) -> Response:
    rid = request_id_of(request)
    arrival = asyncio.get_running_loop().time()
    with rt.request():  # in flight until answered: draining waits for it
        return await _answer(request, rt, settings, rid, arrival)


async def _answer(request: Request, rt, settings, rid: str, arrival: float) -> Response:
    try:
        service = rt.require_ready()
        kind = choose_kind(request.headers.get("accept"))
        image, depth, f = await _read_request(request)
        options = PredictFields.parse(f).with_deadline(settings.default_timeout_ms, settings.max_timeout_ms)
        head = {"request_id": rid, "frame": options.tags()}
        lane = f"http:{client_identity(request)}" if settings.http_fairness == "client" else "http"
        work = asyncio.create_task(service.predict(image, depth, options, kind=kind, head=head, arrival=arrival,
                                                   lane=lane))
        gone = asyncio.create_task(_until_disconnect(request.receive))
        try:
            await asyncio.wait({work, gone}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            gone.cancel()
        if not work.done():  # the client went away: drop its queued frame
            work.cancel()
            try:
                await work
            except BaseException:
                pass
            return Response(status_code=499)
        body = work.result()
        return Response(body, media_type=wire.MEDIA_TYPES[kind], headers=VARY)
    except ClientDisconnect:  # gone while uploading: nobody to answer
        return Response(status_code=499)
    except Exception as exc:
        resp = error_response(to_service_error(exc, rid, retry_after_s=settings.retry_after_s), rid)
        resp.headers.update(VARY)
        return resp
