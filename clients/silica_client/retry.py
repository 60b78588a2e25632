"""The SDK's retry policy: 503 (and refused connections) are retried a bounded number of times,
waiting at least the server's ``Retry-After`` plus jittered exponential backoff; 4xx never are."""

from __future__ import annotations

import email.utils
import random
import time
from dataclasses import dataclass, field
from typing import Optional

#: Statuses worth retrying: the service says "try again later" with 503 (queue full, warming up,
#: draining). 504 means the deadline already passed; 4xx means the request is wrong.
RETRY_STATUSES = frozenset({503})


def parse_retry_after(value: Optional[str], now: Optional[float] = None) -> Optional[float]:
    """``Retry-After`` as seconds (delta-seconds or an HTTP date); None when absent or unreadable."""
    if value is None:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when is None:
        return None
    return max(0.0, when.timestamp() - (time.time() if now is None else now))


@dataclass
class RetryPolicy:
    """How many times and how long to wait.

    Attributes:
        max_retries: retries after the first attempt (0 = never retry).
        backoff_base: seconds; the backoff of retry ``k`` (0-based) is ``backoff_base * 2**k``.
        backoff_max: cap of the exponential part, seconds.
        retry_after_max: a server ``Retry-After`` above this is capped (seconds).
        retry_connect_errors: also retry when the connection is refused / cannot be opened (the request
            never reached the service, so retrying cannot duplicate work). Read timeouts are never retried.
    """

    max_retries: int = 3
    backoff_base: float = 0.1
    backoff_max: float = 5.0
    retry_after_max: float = 30.0
    retry_connect_errors: bool = True
    rng: random.Random = field(default_factory=random.Random, repr=False, compare=False)

    def should_retry(self, status: int, attempt: int) -> bool:
        """``attempt`` counts retries done so far (0 after the first try)."""
        return status in RETRY_STATUSES and attempt < self.max_retries

    def delay(self, attempt: int, retry_after: Optional[float] = None) -> float:
        """Seconds to wait before retry number ``attempt`` (0-based).

        With a ``Retry-After`` the wait is that value (capped) plus a uniform jitter in
        ``[0, backoff)`` so that clients told the same value do not come back in lockstep; without
        one it is "equal jitter" backoff, uniform in ``[backoff / 2, backoff)``.
        """
        backoff = min(self.backoff_max, self.backoff_base * (2 ** attempt))
        if retry_after is not None:
            return min(retry_after, self.retry_after_max) + self.rng.uniform(0.0, backoff)
        return self.rng.uniform(backoff / 2.0, backoff)
