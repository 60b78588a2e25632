"""Compiled loops (numba) for the per-pixel work numpy has no vector form for, compiled on first use.

numba is a server dependency (the ``server`` extra); a client-only install has none, and every caller keeps
its numpy (or libpng) path for that case: :data:`AVAILABLE` says which one runs.
"""

from __future__ import annotations

from typing import Callable

try:
    import numba
except ImportError:  # pragma: no cover - depends on the install
    numba = None

AVAILABLE = numba is not None


def compiled(fn: Callable) -> Callable:
    """``fn`` compiled lazily: the first call compiles it (a second or two per signature) or loads it from
    numba's cache (``NUMBA_CACHE_DIR``, else next to the source or in the user's cache directory); the GIL
    is released while it runs."""
    kernel = None

    def call(*args):
        nonlocal kernel
        if kernel is None:
            try:
                kernel = numba.njit(cache=True, nogil=True, boundscheck=False)(fn)
            except RuntimeError:  # no writable cache directory: compiled in each process
                kernel = numba.njit(cache=False, nogil=True, boundscheck=False)(fn)
        return kernel(*args)

    call.__wrapped__ = fn
    call.__doc__ = fn.__doc__
    return call
