"""Exceptions raised by the SDK. Every service error carries its HTTP status and stable ``code``."""

from __future__ import annotations

from typing import Optional


class SilicaClientError(Exception):
    """Base class of every error the SDK raises on purpose."""


class ConnectionFailed(SilicaClientError):
    """The service could not be reached (after the allowed retries)."""


class APIError(SilicaClientError):
    """The service answered with an error document ``{"error": {"code", "message", "request_id", "retryable"}}``."""

    def __init__(self, status: int, code: str, message: str, request_id: Optional[str] = None,
                 retry_after: Optional[float] = None, attempts: int = 1, retryable: Optional[bool] = None):
        super().__init__(f"{status} {code}: {message}" + (f" (request {request_id})" if request_id else ""))
        self.status = status
        self.code = code
        self.message = message
        self.request_id = request_id
        self.retry_after = retry_after
        self.attempts = attempts
        #: the same request may succeed later unchanged: the server's flag, else status 503
        self.retryable = retryable if retryable is not None else status == 503


class BadRequestError(APIError):
    """4xx: the request itself is wrong (never retried)."""


class AuthError(BadRequestError):
    """401: missing or wrong API key."""


class ServiceUnavailable(APIError):
    """503: queue full, not ready yet, or draining; still 503 after the allowed retries."""


class DeadlineExceeded(APIError):
    """504: the request waited in the queue past its deadline and was never computed."""


def error_for(status: int, code: str, message: str, request_id: Optional[str] = None,
              retry_after: Optional[float] = None, attempts: int = 1, retryable: Optional[bool] = None) -> APIError:
    cls = APIError
    if status == 401:
        cls = AuthError
    elif 400 <= status < 500:
        cls = BadRequestError
    elif status == 503:
        cls = ServiceUnavailable
    elif status == 504:
        cls = DeadlineExceeded
    return cls(status, code, message, request_id, retry_after, attempts, retryable)
