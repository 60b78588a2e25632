"""Schemathesis hooks (``schemathesis.toml``: ``hooks = "silica_harness.schemathesis_hooks"``; the pytest fuzz test
imports it): real images for the media types the predict form's ``encoding`` names, so that generated
requests reach the model instead of stopping at 415 (random bytes are not an image).

``image/png`` is an 8-bit RGB or a 16-bit greyscale PNG (the latter is also a valid depth map), ``image/jpeg``
and ``image/webp`` RGB; the sizes come from a short list, so an image and a depth map often match.
"""

from __future__ import annotations

import io

import numpy as np
import schemathesis
from hypothesis import strategies as st
from PIL import Image

SIZES = ((8, 8), (24, 32))


def _encode(fmt: str, h: int, w: int, seed: int, grey16: bool) -> bytes:
    rng = np.random.default_rng(seed)
    if grey16:
        img = Image.fromarray(rng.integers(300, 5000, (h, w)).astype(np.uint16))
    else:
        img = Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    buf = io.BytesIO()
    img.save(buf, format=fmt)
    return buf.getvalue()


def image_strategy(fmt: str) -> st.SearchStrategy[bytes]:
    grey16 = st.booleans() if fmt == "PNG" else st.just(False)
    return st.builds(lambda hw, seed, g: _encode(fmt, hw[0], hw[1], seed, g), st.sampled_from(SIZES),
                     st.integers(0, 2 ** 16), grey16)


schemathesis.openapi.media_type("image/png", image_strategy("PNG"))
schemathesis.openapi.media_type("image/jpeg", image_strategy("JPEG"))
schemathesis.openapi.media_type("image/webp", image_strategy("WEBP"))
