"""The SILICA inference service: FastAPI HTTP + WebSocket API, batch scheduler, metrics and web demo.

By role (docs/architecture.md draws them):

- the frame path, protocol-agnostic: :mod:`.service` (admit, decode, schedule, finish, encode), with
  :mod:`.admission` (pixels in flight) and :mod:`.scheduler` (batches; it knows nothing of the model);
- the ways in: :mod:`.routes` (one module per endpoint), :mod:`.session` (one WebSocket stream session),
  and the HTTP edge around them, :mod:`.http` (connection layer, middleware, auth, ``Accept``, OpenAPI);
- the process: :mod:`.main` (the app), :mod:`.runtime` (load, warm-up, readiness, drain), :mod:`.cli`
  (``silica serve``), :mod:`.settings`, :mod:`.errors` (codes -> statuses), :mod:`.metrics` (every metric).

``app`` knows nothing of U-Nets: it talks to :class:`silica_core.model.pipeline.SilicaPipeline` through
``prepare`` / ``forward`` / ``finish`` and reads requests and writes answers with :mod:`silica_protocol.wire`.
"""
