"""The SDK's retry policy as a unit (clients/silica_client/retry.py): which statuses are retried, how long
each wait is, and how ``Retry-After`` is read. The waits are checked exactly with a recording random
source; the SDK's use of the policy against a real server is in test_sdk_unit.py."""

from __future__ import annotations

import email.utils
import time

import pytest

from silica_client.retry import RETRY_STATUSES, RetryPolicy, parse_retry_after


class EdgeRandom:
    """A random source that records each ``uniform(a, b)`` and answers one end of the range."""

    def __init__(self, end: str = "high"):
        self.end = end
        self.calls: list[tuple[float, float]] = []

    def uniform(self, a: float, b: float) -> float:
        self.calls.append((a, b))
        return b if self.end == "high" else a


def test_the_defaults():
    p = RetryPolicy()
    assert (p.max_retries, p.backoff_base, p.backoff_max, p.retry_after_max, p.retry_connect_errors) == (
        3, 0.1, 5.0, 30.0, True)
    assert RETRY_STATUSES == frozenset({503})


def test_only_503_is_retried_and_only_max_retries_times():
    p = RetryPolicy(max_retries=2)
    assert [p.should_retry(503, k) for k in range(4)] == [True, True, False, False]
    for status in (200, 400, 404, 422, 429, 500, 502, 504):
        assert not p.should_retry(status, 0), status
    assert not RetryPolicy(max_retries=0).should_retry(503, 0)


def test_backoff_is_equal_jitter_of_a_doubling_capped_base():
    rng = EdgeRandom("high")
    p = RetryPolicy(backoff_base=0.2, backoff_max=1.0, rng=rng)
    assert [p.delay(k) for k in range(5)] == [0.2, 0.4, 0.8, 1.0, 1.0]  # 0.2 * 2**k, capped at 1.0
    assert rng.calls == [(0.1, 0.2), (0.2, 0.4), (0.4, 0.8), (0.5, 1.0), (0.5, 1.0)]  # [backoff / 2, backoff)
    low = EdgeRandom("low")
    p = RetryPolicy(backoff_base=0.2, backoff_max=1.0, rng=low)
    assert [p.delay(k) for k in range(4)] == [0.1, 0.2, 0.4, 0.5]


def test_retry_after_is_waited_plus_jitter_and_capped():
    rng = EdgeRandom("high")
    p = RetryPolicy(backoff_base=0.2, backoff_max=1.0, retry_after_max=30.0, rng=rng)
    assert p.delay(0, 3.0) == pytest.approx(3.2) and rng.calls == [(0.0, 0.2)]
    assert p.delay(2, 3.0) == pytest.approx(3.8) and rng.calls[-1] == (0.0, 0.8)
    assert p.delay(5, 0.0) == pytest.approx(1.0) and rng.calls[-1] == (0.0, 1.0)
    assert p.delay(0, 1000.0) == pytest.approx(30.2)  # capped at retry_after_max, plus the jitter
    assert RetryPolicy(rng=EdgeRandom("low")).delay(1, 7.5) == 7.5


def test_the_default_random_source_stays_in_range():
    p = RetryPolicy(backoff_base=0.2, backoff_max=1.0)
    for k in range(6):
        b = min(1.0, 0.2 * 2 ** k)
        assert b / 2 <= p.delay(k) <= b
        assert 3.0 <= p.delay(k, 3.0) <= 3.0 + b


def test_retry_after_seconds():
    assert parse_retry_after("3") == 3.0 and parse_retry_after(" 2.5 ") == 2.5
    assert parse_retry_after("0") == 0.0 and parse_retry_after("-4") == 0.0  # never negative
    assert parse_retry_after(None) is None
    for bad in ("", "soon", "3 s", "Wed, 99 Oct 2015"):
        assert parse_retry_after(bad) is None, bad


def test_retry_after_http_date():
    date = "Wed, 21 Oct 2015 07:28:10 GMT"  # 1445412490 s after the epoch
    assert parse_retry_after(date, now=1445412480.0) == 10.0
    assert parse_retry_after(f"  {date} ", now=1445412480.0) == 10.0
    assert parse_retry_after(date, now=1445412500.0) == 0.0  # in the past: go now
    soon = email.utils.formatdate(time.time() + 100, usegmt=True)
    assert 95 <= parse_retry_after(soon) <= 100  # against the clock when no `now` is given
