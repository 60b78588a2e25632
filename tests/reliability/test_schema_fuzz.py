"""Fuzz the HTTP API from its own OpenAPI schema (schemathesis): whatever schemathesis generates for
every documented operation, the real app on loopback never answers 5xx, and every error is the
service's JSON error document. Bounded: ``MAX_EXAMPLES`` per operation, derandomized (reproducible)."""

from __future__ import annotations

import orjson
import pytest
import schemathesis
from hypothesis import HealthCheck, settings

from app.main import create_app
from app.settings import Settings
from app.testing.loopback import LoopbackServer as Loopback

from .conftest import make_app

MAX_EXAMPLES = 30
#: (method path, status) -> count, printed at the end of the module (figures for the report)
SEEN: dict = {}

# the schema the service publishes at /openapi.json (built without loading any model)
schema = schemathesis.openapi.from_dict(create_app(Settings(warmup=False)).openapi())


@pytest.fixture(scope="module")
def served(small_pipeline):
    with Loopback(make_app(small_pipeline)) as srv:
        yield srv


def test_schema_covers_the_api():
    ops = {(op.method.upper(), op.path) for op in (r.ok() for r in schema.get_all_operations())}
    assert {("POST", "/v1/predict"), ("GET", "/v1/info"), ("GET", "/readyz"), ("GET", "/healthz")} <= ops, ops


@pytest.fixture(scope="module")
def seen():
    """Collects (operation, status) of every fuzzed request; once the module's fuzz cases are done,
    whatever order they ran in: no 5xx, and predict (when it was fuzzed) got real requests."""
    yield SEEN
    if not SEEN:
        return
    assert not [k for k in SEEN if k[1] >= 500 and k[1] != 504]  # 504: a deadline the fuzzer set to 1 ms
    n_predict = sum(v for k, v in SEEN.items() if k[0] == "POST /v1/predict")
    assert n_predict == 0 or n_predict >= 10, SEEN
    print("\nschemathesis:", sum(SEEN.values()), "requests;", dict(sorted(SEEN.items())))


@schema.parametrize()
@settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
def test_no_5xx_from_fuzzed_requests(case, served, seen):
    response = case.call(base_url=served.url, timeout=60)
    key = (f"{case.method} {case.path}", response.status_code)
    seen[key] = seen.get(key, 0) + 1
    if response.status_code == 504:  # the contract for a deadline the caller chose too short (timeout_ms=1)
        assert orjson.loads(response.content)["error"]["code"] == "deadline_exceeded", response.text[:300]
        assert "timeout_ms" in case.as_curl_command(), case.as_curl_command()
        return
    assert response.status_code < 500, (response.status_code, response.text[:300], case.as_curl_command())
    if response.status_code >= 400:
        err = orjson.loads(response.content)["error"]
        assert err["code"] and err["message"] and err["request_id"], response.text[:300]
