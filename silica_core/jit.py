"""Compiled loops (numba) for the per-pixel work numpy has no vector form for, compiled on first use.

numba is a server dependency (the ``server`` extra); a client-only install has none, and every caller keeps
its numpy (or libpng) path for that case: :data:`AVAILABLE` says which one runs. numba itself is imported
only when a kernel first runs, so importing the package costs nothing more.
"""

from __future__ import annotations

import importlib.util
from typing import Callable

#: numba is installed: callers take their compiled paths
AVAILABLE = importlib.util.find_spec("numba") is not None


def compiled(fn: Callable) -> Callable:
    """``fn`` compiled lazily: the first call compiles it (a second or two per signature) or loads it from
    numba's cache (``NUMBA_CACHE_DIR``, else next to the source or in the user's cache directory); the GIL
    is released while it runs."""
    kernel = None

    def call(*args):
        nonlocal kernel
        if kernel is None:
            import numba

            try:
                kernel = numba.njit(cache=True, nogil=True, boundscheck=False)(fn)
            except RuntimeError:  # no writable cache directory: compiled in each process
                kernel = numba.njit(cache=False, nogil=True, boundscheck=False)(fn)
        return kernel(*args)

    call.__wrapped__ = fn
    call.__doc__ = fn.__doc__
    return call
