"""Fuzz the HTTP API from its own OpenAPI schema (schemathesis): whatever schemathesis generates for
every documented operation, the real app on loopback never answers 5xx, and every error is the
service's JSON error document. Bounded: ``MAX_EXAMPLES`` per operation, derandomized (reproducible).

And the ``schemathesis run`` command line, as a user runs it from the checkout (its default checks, the
project's ``schemathesis.toml``), reports nothing: no failure, no warning. Generated images are real
(harness/silica_harness/schemathesis_hooks.py), so most fuzzed predictions reach the model."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import orjson
import pytest
import schemathesis
from hypothesis import HealthCheck, settings

import silica_harness.schemathesis_hooks  # noqa: F401 (registers real images for the image media types)
from app.main import create_app
from app.settings import Settings
from silica_harness.loopback import LoopbackServer as Loopback

from .conftest import make_app

MAX_EXAMPLES = 30
REPO = Path(__file__).resolve().parents[2]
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
    assert n_predict >= 10, SEEN  # predict was fuzzed, with real requests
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


def test_schema_says_what_the_service_accepts():
    """The document carries what the service accepts, field by field (app/http/openapi.py): the 200 JSON
    document, timeout_ms's bounds as configured, choices and comma-list patterns, JSON error bodies."""
    doc = create_app(Settings(warmup=False, max_timeout_ms=120_000)).openapi()
    op = doc["paths"]["/v1/predict"]["post"]
    assert {"application/json", "application/x-silica", "application/msgpack"} <= set(op["responses"]["200"]["content"])
    assert op["responses"]["200"]["content"]["application/json"]["schema"]["required"]
    form = op["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert form["additionalProperties"] is False
    props = form["properties"]
    assert props["timeout_ms"]["maximum"] == 120_000 and props["timeout_ms"]["exclusiveMinimum"] == 0
    query = {p["name"]: p["schema"] for p in op["parameters"]}
    assert query["timeout_ms"]["maximum"] == 120_000
    assert props["fusion"]["enum"] == ["replace", "fill"] and props["depth_scale"]["exclusiveMinimum"] == 0
    for name, good, bad in (("outputs", " mask , disparity,", "mask,xray"), ("formats", "mask : rle", "mask:jpeg"),
                            ("intrinsics", "921,921,642.5,359", "1,2,3")):
        assert re.search(props[name]["pattern"], good) and not re.search(props[name]["pattern"], bad), name
    assert create_app(Settings(warmup=False)).openapi()["paths"]["/v1/predict"]["post"]["requestBody"]["content"][
        "multipart/form-data"]["schema"]["properties"]["timeout_ms"]["maximum"] == 300_000  # per app, not shared
    for status, resp in op["responses"].items():
        if status[0] in "45":
            assert resp["content"]["application/json"]["schema"]["required"] == ["error"], status


CLI_EXAMPLES = 40


def test_schemathesis_cli_with_its_default_checks_reports_nothing(served):
    """``schemathesis run URL/openapi.json`` from the checkout (so with schemathesis.toml), every phase and
    default check, bounded and seeded: exit 0, no failure, no warning."""
    exe = Path(sys.executable).with_name("schemathesis")
    assert exe.exists(), f"no schemathesis next to {sys.executable}"
    cmd = [str(exe), "run", f"{served.url}/openapi.json", "--max-examples", str(CLI_EXAMPLES), "--seed", "1",
           "--request-timeout", "120", "--workers", "1"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    out = proc.stdout + proc.stderr
    assert "schemathesis.toml" in out, out[-3000:]  # the project's configuration was read
    assert proc.returncode == 0, out[-6000:]
    assert "FAILURES" not in out and "WARNINGS" not in out and "warning" not in out.lower(), out[-6000:]
    m = re.search(r"(\d+) generated, (\d+) passed", out)
    assert m and int(m.group(1)) == int(m.group(2)) > 100, out[-3000:]
    print(f"\nschemathesis run (CLI, default checks, schemathesis.toml): {m.group(0)}, exit 0, no warnings")
