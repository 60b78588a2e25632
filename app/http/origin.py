"""Which browser pages may open ``WS /v1/stream`` (cross-site WebSocket hijacking).

A browser lets any page open a WebSocket to any host, sends that host's cookies and an ``Origin`` header
with it, and leaves the answer to the server: with no API keys set (the default), a page on any site a
robot's operator visits could open sessions on a service it can reach. So a handshake that carries an
``Origin`` is taken only from:

- the service's own pages: the Origin's host (and port, when the ``Host`` header has one: nginx's
  ``$host`` drops it) is the ``Host`` the request came to, as the demo page at ``/`` sends it;
- an origin ``SILICA_CORS_ORIGINS`` lists (exactly, or ``*``): the origins allowed to call the HTTP API
  from a browser may open streams too.

A handshake without ``Origin`` is not from a browser (a robot, the SDK, ``websocat``): the API key, when
keys are set, is what guards it. Refused handshakes get 403 ``origin_not_allowed`` before the socket is
accepted.
"""

from __future__ import annotations

from typing import Iterable, Optional
from urllib.parse import urlsplit

_DEFAULT_PORTS = {"http": 80, "ws": 80, "https": 443, "wss": 443}


def _host_port(netloc: str, scheme: Optional[str] = None) -> tuple[str, Optional[int]]:
    parts = urlsplit("//" + netloc.strip())
    try:
        port = parts.port
    except ValueError:
        port = -1  # not a port: matches nothing
    if port is None and scheme in _DEFAULT_PORTS:
        port = _DEFAULT_PORTS[scheme]
    return (parts.hostname or "").lower(), port


def origin_allowed(origin: Optional[str], host: Optional[str], allowed: Iterable[str]) -> bool:
    """Whether a WebSocket handshake with ``Origin: origin`` to ``Host: host`` is taken (see the module).

    >>> origin_allowed("http://10.0.0.5:8000", "10.0.0.5:8000", [])
    True
    >>> origin_allowed("http://evil.example", "10.0.0.5:8000", [])
    False
    >>> origin_allowed("https://console.example", "svc:8000", ["https://console.example"])
    True
    >>> origin_allowed(None, "svc:8000", [])
    True
    """
    if origin is None:
        return True
    allowed = [a.strip().rstrip("/").lower() for a in allowed]
    origin = origin.strip()
    if "*" in allowed or origin.rstrip("/").lower() in allowed:
        return True
    parts = urlsplit(origin)
    if parts.scheme not in _DEFAULT_PORTS or not parts.netloc or not host:
        return False  # "null" (a sandboxed frame, a file), or no Host to compare with
    o_host, o_port = _host_port(parts.netloc, parts.scheme)
    h_host, h_port = _host_port(host)
    return o_host == h_host and (h_port is None or h_port == o_port)
