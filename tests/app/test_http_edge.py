"""The HTTP edge's small rules (issue 26), function by function: the stream's Origin policy, `Accept` per RFC
9110, api_key redaction, relative redirects. The same rules through the real app and uvicorn:
tests/reliability (the corpus, test_limits.py)."""

from __future__ import annotations

import logging

import pytest

from app.errors import ServiceError
from app.http.auth import RedactKeys, redact_keys
from app.http.middleware import _relative
from app.http.negotiation import choose_kind
from app.http.origin import origin_allowed


@pytest.mark.parametrize("origin,host,allowed,ok", [
    (None, "svc:8000", [], True),  # not a browser
    ("http://svc:8000", "svc:8000", [], True),  # the service's own page
    ("http://SVC:8000", "svc:8000", [], True),
    ("https://svc.example", "svc.example", [], True),  # the default port on both sides
    ("https://svc.example:443", "svc.example", [], True),
    ("https://svc.example", "svc.example:8443", [], False),
    ("http://svc.example:8080", "svc.example", [], True),  # behind nginx: $host drops the port
    ("http://svc:9999", "svc:8000", [], False),
    ("http://evil.example", "svc:8000", [], False),
    ("http://svc:8000.evil.example", "svc:8000", [], False),
    ("http://evil.example", "evil.example.svc", [], False),
    ("null", "svc:8000", [], False),  # a sandboxed frame, a file
    ("file://", "svc:8000", [], False),
    ("http://svc:8000", None, [], False),
    ("https://console.example", "svc:8000", ["https://console.example"], True),
    ("https://console.example/", "svc:8000", ["HTTPS://console.example"], True),
    ("https://console.example.evil", "svc:8000", ["https://console.example"], False),
    ("http://console.example", "svc:8000", ["https://console.example"], False),  # another scheme, another origin
    ("https://anything.example", "svc:8000", ["*"], True),
    ("http://svc:abc", "svc:8000", [], False),
])
def test_the_streams_origin_policy(origin, host, allowed, ok):
    assert origin_allowed(origin, host, allowed) is ok


@pytest.mark.parametrize("accept,kind", [
    (None, "json"), ("", "json"), ("*/*", "json"), ("application/*", "json"),
    ("application/x-silica", "binary"), ("APPLICATION/X-SILICA", "binary"),
    ("application/x-silica, */*", "binary"),  # named outright beats a wildcard at the same quality
    ("application/json;q=0, */*", "binary"),  # q=0 refuses JSON even beside */*
    ("application/json; Q=0, application/msgpack", "msgpack"),
    ("application/msgpack;q=0.5, application/json;q=0.4", "msgpack"),
    ("application/json;q=0, application/*;q=0.1", "binary"),
    ("application/vnd.msgpack", "msgpack"),
    ("application/json;q=bogus, application/x-silica;q=0.1", "binary"),  # an unreadable q is 0
])
def test_accept_is_read_as_rfc_9110_says(accept, kind):
    assert choose_kind(accept) == kind


@pytest.mark.parametrize("accept", ["text/html", "application/json;Q=0", "*/*;q=0",
                                    "application/json;q=0,application/x-silica;q=0,application/msgpack;q=0,*/*",
                                    "application/*;q=0, text/*"])
def test_nothing_of_ours_above_q0_is_406(accept):
    with pytest.raises(ServiceError) as e:
        choose_kind(accept)
    assert e.value.code == "not_acceptable" and e.value.status == 406


def test_api_key_values_are_redacted_and_nothing_else():
    assert redact_keys('"GET /v1/stream?api_key=k1&x=2 HTTP/1.1" 200') == '"GET /v1/stream?api_key=[redacted]&x=2 HTTP/1.1" 200'
    assert redact_keys("/v1/info?x=1&API_KEY=k2") == "/v1/info?x=1&API_KEY=[redacted]"
    assert redact_keys("/v1/info?my_api_key=k3") == "/v1/info?my_api_key=k3"  # another parameter
    record = logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d',
                               ("1.2.3.4:5", "GET", "/v1/stream?api_key=s3cret", "1.1", 101), None)
    assert RedactKeys().filter(record) and record.getMessage() == '1.2.3.4:5 - "GET /v1/stream?api_key=[redacted] HTTP/1.1" 101'


@pytest.mark.parametrize("location,host,want", [
    ("http://evil.example/v1/info", "evil.example", "/v1/info"),
    ("http://svc:8000/static/?a=1", "svc:8000", "/static/?a=1"),
    ("https://other.example/x", "svc:8000", "https://other.example/x"),  # not built from this request's Host
    ("/already/relative", "svc", "/already/relative"),
])
def test_redirects_to_the_service_become_paths(location, host, want):
    assert _relative(location, host) == want


def test_head_answers_the_get_headers_without_a_body(small_pipeline):
    from fastapi.testclient import TestClient
    from service_helpers import make_settings

    from app.main import create_app

    with TestClient(create_app(make_settings(), pipeline=small_pipeline)) as c:
        get, head = c.get("/static/style.css"), c.head("/static/style.css")
        assert head.status_code == get.status_code == 200 and head.content == b""
        assert head.headers["content-length"] == get.headers["content-length"] == str(len(get.content))
        assert c.head("/v1/predict").status_code == 405
