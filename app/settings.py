"""One pydantic-settings class for the whole service; every field is a ``SILICA_<NAME>`` variable."""

from __future__ import annotations

import os
from typing import Annotated, Literal, Optional

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

_IMAGE_FORMATS = ("JPEG", "PNG", "WEBP")


def _split_list(value):
    """``"a,b"`` or ``'["a", "b"]'`` or a list -> list of stripped non-empty strings."""
    if value is None:
        return []
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            import json

            value = json.loads(text)
        else:
            value = text.split(",")
    return [str(v).strip() for v in value if str(v).strip()]


class Settings(BaseSettings):
    """Service configuration. CLI flags override environment variables, which override defaults."""

    model_config = SettingsConfigDict(env_prefix="SILICA_", extra="ignore", validate_default=True,
                                      protected_namespaces=())

    # --- process and model
    host: str = Field("127.0.0.1", description="bind address of `silica serve`")
    port: int = Field(8000, ge=0, le=65535, description="TCP port of `silica serve` (0 = any free port)")
    model: Optional[str] = Field(None, description="checkpoint directory or hub id `owner/name`; unset = embedded default")
    device: Optional[str] = Field(None, description="`cuda`, `cuda:1`, `cpu`; unset = cuda if available")
    dtype: Optional[str] = Field(None, description="`fp32`, `fp16`, `bf16`; unset = bf16/fp16 on GPU, fp32 on CPU")
    model_family: Optional[str] = Field(
        None, description="`silica`, `lotus-d`, `marigold`; unset = read from the checkpoint (`silica inspect`)")
    model_variant: Optional[str] = Field(
        None, description="weight variant, e.g. `fp16`; unset = plain weights, or the only variant present")
    processing_resolution: Optional[int] = Field(
        None, ge=0, le=4096, description="long edge the model sees (0 = native); unset = the checkpoint's")
    warmup: bool = Field(
        True, description="run 640x480 frames (one, then a full batch) through the model before /readyz turns 200")
    log_level: str = Field("info", description="uvicorn / service log level")
    access_log: bool = Field(True, description="uvicorn access log")

    # --- batch scheduler
    max_batch_size: int = Field(4, ge=1, le=256, description="most frames per model call")
    max_batch_delay_ms: float = Field(5.0, ge=0, le=10_000, description="longest a frame waits for batch mates")
    max_queue: int = Field(64, ge=1, description="frames waiting for the model before new ones get 503")
    max_queue_ms: float = Field(
        0.0, ge=0, le=600_000, description="also refuse a frame (503 `queue_full`) while the frames waiting would take "
                                           "the model this long (in full batches, from the batch times measured so "
                                           "far): a bound on the wait whatever the frame size or device; 0 = only "
                                           "`SILICA_MAX_QUEUE`")
    batches_in_flight: int = Field(
        0, ge=0, le=8, description="batches handed to the model at once: with 2 the next batch is formed and staged "
                                   "while one runs, so a GPU never waits on the host between steps; 0 = auto: 1 on "
                                   "the CPU (a second forward only competes for its cores), 2 on any other device")
    adaptive_batch_delay: bool = Field(
        True, description="a batch's first frame waits `SILICA_MAX_BATCH_DELAY_MS` for mates only while at least half "
                          "of its shape's recent frames came within that delay of the one before: a lone frame goes "
                          "at once, a burst still batches")
    isolate_failures: bool = Field(True, description="when a batch fails, rerun its frames one by one so only the culprit fails")
    default_timeout_ms: int = Field(30_000, ge=1, description="deadline of a POST /v1/predict without timeout_ms")
    max_timeout_ms: int = Field(300_000, ge=1, description="largest timeout_ms / deadline_ms accepted")
    retry_after_s: int = Field(1, ge=0, description="Retry-After seconds on 503")
    cpu_workers: int = Field(0, ge=0, description="threads for decode / geometry / encode; 0 = min(4, cores)")
    gc_freeze: bool = Field(
        True, description="once the model is loaded and warm, move everything alive into Python's permanent GC "
                          "generation (`gc.freeze`): a full collection then walks only what requests allocated, "
                          "instead of the model's half a million objects (0.38 s, on one request's time, here)")
    jpeg_draft: bool = Field(
        True, description="decode a JPEG at 1/2, 1/4 or 1/8 scale when that still leaves `SILICA_JPEG_DRAFT_MARGIN` "
                          "times the model's processing size (less CPU; the model's input differs by under a grey level)")
    jpeg_draft_margin: float = Field(
        1.25, ge=1.0, description="how much larger than the model's processing size a drafted JPEG stays, at least "
                                  "(bench/results/jpeg_draft.json: 1.25 keeps the masks within the accuracy tolerance)")
    http_fairness: Literal["client", "shared"] = Field(
        "client", description="`client`: each HTTP client (its API key, else its address) is its own round-robin "
                              "lane, so one client's backlog cannot delay another's frames; `shared`: one lane for all HTTP")
    forwarded_allow_ips: Annotated[list[str], NoDecode] = Field(
        ["127.0.0.1"], description="proxies trusted for X-Forwarded-For (the client address used for fairness and "
                                   "logs; uvicorn's forwarded_allow_ips); `*` = any, e.g. behind the compose nginx")

    # --- stream
    stream_deadline_ms: int = Field(1000, ge=1, description="per-frame deadline of a stream without deadline_ms")
    max_streams: int = Field(64, ge=1, description="concurrent WebSocket sessions")
    stream_config_timeout_s: float = Field(10.0, gt=0, description="time a new socket has to send its config")
    ws_ping_interval_s: float = Field(20.0, gt=0, description="WebSocket protocol ping interval")
    ws_ping_timeout_s: float = Field(20.0, gt=0, description="close a socket whose pong is this late")
    ws_deflate: bool = Field(False, description="accept permessage-deflate: off, since frames and results are "
                             "compressed already (JPEG, PNG, zstd) and deflating them again costs both ends CPU "
                             "for a few bytes")

    # --- connections (app/http/connection.py: answered before the app runs)
    http_parser: Literal["auto", "httptools", "h11"] = Field(
        "auto", description="uvicorn's HTTP/1.1 parser: `httptools`, `h11`; `auto` = httptools when installed")
    keepalive_timeout_s: float = Field(5.0, gt=0, description="close a kept-alive connection idle this long between requests")
    header_timeout_s: float = Field(
        10.0, gt=0, description="a request head (request line and headers) must arrive within this, from the connection's "
                                "start or the head's first byte: else 408 (a silent new connection is just closed)")
    body_timeout_s: float = Field(
        60.0, gt=0, description="the whole request body must arrive within this of its head: else 408 and close "
                                "(raise it for large uploads over slow links)")
    max_header_bytes: int = Field(32 * 1024, ge=1024, le=1024 * 1024,
                                  description="largest request head (request line and headers): else 431 and close")
    max_connections: int = Field(1000, ge=1, description="open connections (HTTP and WebSocket); one beyond it gets 503 "
                                                         "`too_many_connections` at once and is closed")

    # --- memory
    max_pixels_in_flight: int = Field(
        80_000_000, ge=0, description="image pixels being decoded, queued, computed or encoded at once (HTTP and "
                                      "streams); a frame beyond it waits for room (or 503 `overloaded`); 0 = no bound")
    trim_after_pixels: int = Field(
        4_000_000, ge=0, description="after a frame of at least this many pixels is answered, hand freed heap memory "
                                     "back to the OS (glibc `malloc_trim`); 0 = never")

    # --- limits and security
    max_upload_bytes: int = Field(32 * 1024 * 1024, ge=1024, description="largest request body / WebSocket message")
    max_pixels: int = Field(40_000_000, ge=1, description="largest image (width x height), checked before decoding")
    image_formats: Annotated[list[str], NoDecode] = Field(list(_IMAGE_FORMATS),
                                                          description="accepted image formats (JPEG, PNG, WEBP)")
    point_stride: int = Field(1, ge=1, description="back-project every n-th row and column for `points`")
    api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="comma list; set = /v1/* needs `Authorization: Bearer` or `X-API-Key`")
    metrics_require_key: bool = Field(False, description="also protect /metrics with the API keys")
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list,
                                                         description="comma list of allowed browser origins; empty = CORS off")
    drain_timeout_s: float = Field(30.0, ge=0, description="on SIGTERM, longest wait for queued and in-flight work")

    @field_validator("image_formats", "api_keys", "cors_origins", "forwarded_allow_ips", mode="before")
    @classmethod
    def _lists(cls, value):
        return _split_list(value)

    @field_validator("image_formats")
    @classmethod
    def _formats(cls, value: list[str]) -> list[str]:
        out = [v.upper().replace("JPG", "JPEG") for v in value]
        bad = [v for v in out if v not in _IMAGE_FORMATS]
        if bad or not out:
            raise ValueError(f"image_formats must be a non-empty subset of {', '.join(_IMAGE_FORMATS)}; got {value}")
        return list(dict.fromkeys(out))

    @field_validator("model", "device", "dtype", "model_family", "model_variant", mode="before")
    @classmethod
    def _empty_is_none(cls, value):
        return None if value is None or str(value).strip() in ("", "auto") else value

    @model_validator(mode="after")
    def _bounds(self):
        if self.default_timeout_ms > self.max_timeout_ms:
            raise ValueError("default_timeout_ms must not exceed max_timeout_ms")
        if self.stream_deadline_ms > self.max_timeout_ms:
            raise ValueError("stream_deadline_ms must not exceed max_timeout_ms")
        if self.max_pixels_in_flight and self.max_pixels_in_flight < self.max_pixels:
            raise ValueError("max_pixels_in_flight must be 0 (no bound) or at least max_pixels, or the largest "
                             "accepted image could never be admitted")
        return self

    @property
    def cpu_threads(self) -> int:
        return self.cpu_workers or max(1, min(4, os.cpu_count() or 1))

    def public(self) -> dict:
        """The settings as shown in logs: API keys are never printed."""
        d = self.model_dump()
        d["api_keys"] = f"<{len(self.api_keys)} keys>"
        return d
