"""Optional API keys: ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``, compared in constant time; a key
given in the query string (``?api_key=``, for browsers' WebSockets) never reaches a log (:class:`RedactKeys`)."""

from __future__ import annotations

import hashlib
import hmac
import logging
import re
from typing import Iterable, Mapping, Optional

from fastapi import Request

from ..errors import ServiceError


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode("utf-8")).digest()


class ApiKeys:
    """The configured keys, kept as SHA-256 digests (equal lengths, so compare_digest leaks nothing)."""

    def __init__(self, keys: Iterable[str]):
        self._digests = [_digest(k) for k in keys if k]

    @property
    def enabled(self) -> bool:
        return bool(self._digests)

    def check(self, presented: Optional[str]) -> bool:
        if not self._digests:
            return True
        if not presented:
            return False
        d = _digest(presented)
        ok = False
        for k in self._digests:  # no early exit: every key is compared
            ok |= hmac.compare_digest(d, k)
        return ok

    @staticmethod
    def presented(headers: Mapping[str, str], query: Mapping[str, str] | None = None) -> Optional[str]:
        auth = headers.get("authorization")
        if auth:
            scheme, _, token = auth.partition(" ")
            if scheme.lower() == "bearer" and token.strip():
                return token.strip()
        key = headers.get("x-api-key")
        if key:
            return key.strip()
        if query is not None and query.get("api_key"):  # browsers cannot set WebSocket headers
            return query["api_key"]
        return None


UNAUTHORIZED_MESSAGE = "a valid API key is required: send `Authorization: Bearer <key>` or `X-API-Key: <key>`"


def require_api_key(request: Request) -> None:
    """Refuse a request without a valid API key (when keys are configured)."""
    keys: ApiKeys = request.app.state.api_keys
    if not keys.check(ApiKeys.presented(request.headers)):
        raise ServiceError("unauthorized", UNAUTHORIZED_MESSAGE, headers={"WWW-Authenticate": "Bearer"})


async def api_key_required(request: Request) -> None:
    """:func:`require_api_key` as a FastAPI dependency. ``async`` so that FastAPI runs it on the event loop:
    a plain ``def`` dependency costs every request a hop through the thread pool."""
    require_api_key(request)


def client_identity(request: Request) -> str:
    """Who a request is from, for fairness: its API key (as a short digest, never the key) when keys are
    configured (so the key was checked), else its address (after uvicorn's trusted-proxy rewrite of
    X-Forwarded-For). An unchecked key is ignored: made-up keys must not buy a client extra lanes."""
    keys: ApiKeys = request.app.state.api_keys
    key = ApiKeys.presented(request.headers) if keys.enabled else None
    if key:
        return "key:" + _digest(key).hex()[:16]
    host = request.client.host if request.client else None
    return f"addr:{host or 'unknown'}"


#: a query parameter carrying a key, as uvicorn's access log and its WebSocket lines write the path
_KEY_IN_QUERY = re.compile(r"([?&]api_key=)[^&\s\"']*", re.IGNORECASE)
#: the loggers whose lines hold request paths with their query strings
PATH_LOGGERS = ("uvicorn.access", "uvicorn.error")


def redact_keys(text: str) -> str:
    """``text`` with the value of every ``api_key`` query parameter replaced by ``[redacted]``.

    >>> redact_keys('"GET /v1/stream?api_key=s3cret&x=1 HTTP/1.1" 401')
    '"GET /v1/stream?api_key=[redacted]&x=1 HTTP/1.1" 401'
    """
    return _KEY_IN_QUERY.sub(r"\1[redacted]", text)


class RedactKeys(logging.Filter):
    """A log filter that writes every record's message with its ``api_key`` values redacted (uvicorn logs the
    path with its query string: the access log, ``"WebSocket /v1/stream?api_key=..." [accepted]``)."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if "api_key=" in message.lower():
            record.msg, record.args = redact_keys(message), None
        return True


def redact_keys_in_logs(names=PATH_LOGGERS) -> None:
    """Put :class:`RedactKeys` on the loggers ``names`` (once each)."""
    for name in names:
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactKeys) for f in logger.filters):
            logger.addFilter(RedactKeys())
