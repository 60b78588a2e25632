"""The SILICA inference service: FastAPI HTTP + WebSocket API, batch scheduler, metrics and web demo.

``app`` knows nothing of U-Nets: it talks to :class:`silica_core.model.pipeline.SilicaPipeline` through
``prepare`` / ``forward`` / ``finish`` and to :mod:`silica_protocol.wire` for encodings.
"""
