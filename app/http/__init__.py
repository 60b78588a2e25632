"""The HTTP edge of the service, around its routes: the connection layer under uvicorn (:mod:`.connection`),
the ASGI middleware (:mod:`.middleware`), API keys (:mod:`.auth`), the ``Accept`` negotiation
(:mod:`.negotiation`) and the OpenAPI document (:mod:`.openapi`). The frame path (``app.service``) knows
none of it."""
