"""``Accept`` -> the kind of answer (``json``, ``binary``, ``msgpack``; their media types are the protocol's:
:data:`silica_protocol.wire.MEDIA_TYPES`)."""

from __future__ import annotations

from typing import Optional

from silica_protocol import wire

from ..errors import ServiceError

#: every media type a client may name -> the kind it asks for
ACCEPTED = {media: kind for kind, media in wire.MEDIA_TYPES.items()} | wire.MEDIA_TYPE_ALIASES


def choose_kind(accept: Optional[str]) -> str:
    """Response kind from an ``Accept`` header (q-values honoured); JSON when anything goes, 406
    ``not_acceptable`` when nothing named is ours."""
    if not accept or not accept.strip():
        return "json"
    best, best_q, wildcard = None, -1.0, False
    for part in accept.split(","):
        bits = [b.strip() for b in part.split(";")]
        media = bits[0].lower()
        q = 1.0
        for b in bits[1:]:
            if b.startswith("q="):
                try:
                    q = float(b[2:])
                except ValueError:
                    q = 0.0
        if q <= 0:
            continue
        if media in ACCEPTED and q > best_q:
            best, best_q = ACCEPTED[media], q
        elif media in ("*/*", "application/*"):
            wildcard = True
    if best is not None:
        return best
    if wildcard:
        return "json"
    raise ServiceError("not_acceptable", f"cannot answer with {accept!r}; accept one of {', '.join(ACCEPTED)}")
