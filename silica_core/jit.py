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


def fma(a, b, c):
    """``a * b + c`` rounded once, as a C compiler's fused multiply-add gives it (torch's kernels are built
    with them): an LLVM ``fma`` in a compiled kernel. Run as plain Python (``NUMBA_DISABLE_JIT=1``) the float64
    product of two float32 values is exact and only the sum may round twice."""
    return type(c)(float(a) * float(b) + float(c))


_registered = False


def _register() -> None:
    """Teach numba :func:`fma` (once, before the first kernel compiles)."""
    global _registered
    if _registered:
        return
    from numba.core import types
    from numba.extending import intrinsic, overload

    def _codegen(_context, builder, _signature, args):
        return builder.fma(*args)

    @intrinsic
    def _fma(_typingctx, a, b, c):
        return a(a, b, c), _codegen

    @overload(fma)
    def _fma_overload(a, b, c):
        if isinstance(a, types.Float) and a == b == c:  # one float type: what LLVM's fma takes
            return lambda a, b, c: _fma(a, b, c)
        return None

    _registered = True


def compiled(fn: Callable) -> Callable:
    """``fn`` compiled lazily: the first call compiles it (a second or two per signature) or loads it from
    numba's cache (``NUMBA_CACHE_DIR``, else next to the source or in the user's cache directory); the GIL
    is released while it runs."""
    kernel = None

    def call(*args):
        nonlocal kernel
        if kernel is None:
            import numba

            _register()
            try:
                kernel = numba.njit(cache=True, nogil=True, boundscheck=False)(fn)
            except RuntimeError:  # no writable cache directory: compiled in each process
                kernel = numba.njit(cache=False, nogil=True, boundscheck=False)(fn)
        return kernel(*args)

    call.__wrapped__ = fn
    call.__doc__ = fn.__doc__
    return call
