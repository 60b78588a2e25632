"""``Accept`` -> the kind of answer (``json``, ``binary``, ``msgpack``; their media types are the protocol's:
:data:`silica_protocol.wire.MEDIA_TYPES`), as RFC 9110 section 12.5.1 reads it: each media range with its
quality (``q``, its name in any case); a type's quality is that of the most specific range that matches it
(``application/json;q=0`` refuses JSON even beside ``*/*``); the best quality above 0 wins, a type named
outright before one a wildcard let in, then JSON, binary, msgpack."""

from __future__ import annotations

from typing import Optional

from silica_protocol import wire

from ..errors import ServiceError

#: every media type a client may name -> the kind it asks for
ACCEPTED = {media: kind for kind, media in wire.MEDIA_TYPES.items()} | wire.MEDIA_TYPE_ALIASES
#: the kinds in the order they are preferred when the client's qualities tie
KINDS = tuple(wire.MEDIA_TYPES)


def _ranges(accept: str) -> list[tuple[str, float]]:
    out = []
    for part in accept.split(","):
        bits = [b.strip() for b in part.split(";")]
        media = bits[0].lower()
        if not media:
            continue
        q = 1.0
        for b in bits[1:]:
            name, _, value = b.partition("=")
            if name.strip().lower() == "q":
                try:
                    q = min(1.0, max(0.0, float(value.strip())))
                except ValueError:
                    q = 0.0
        out.append((media, q))
    return out


def choose_kind(accept: Optional[str]) -> str:
    """Response kind from an ``Accept`` header (see the module); JSON when it is absent or empty, 406
    ``not_acceptable`` when no kind of ours has a quality above 0."""
    if not accept or not accept.strip():
        return "json"
    ranges = _ranges(accept)
    best = None  # (quality, named outright, -preference), kind
    for kind in KINDS:
        found = None  # (specificity, quality) of the most specific range matching one of the kind's names
        for media in (m for m, k in ACCEPTED.items() if k == kind):
            main = media.split("/")[0]
            for rng, q in ranges:
                specificity = 2 if rng == media else 1 if rng == f"{main}/*" else 0 if rng == "*/*" else -1
                if specificity >= 0 and (found is None or (specificity, q) > found):
                    found = (specificity, q)
        if found is None or found[1] <= 0:
            continue
        key = (found[1], found[0] == 2, -KINDS.index(kind))
        if best is None or key > best[0]:
            best = (key, kind)
    if best is not None:
        return best[1]
    raise ServiceError("not_acceptable", f"cannot answer with {accept[:200]!r}; accept one of {', '.join(ACCEPTED)}")
