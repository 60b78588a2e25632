"""Compiled loops (numba) for the per-pixel work numpy has no vector form for or does in several passes
(PNG's row filters, the fit's sums, fusion, the maps' enlargement), compiled on first use.

numba is a server dependency (the ``server`` extra); a client-only install has none, and every caller keeps
its numpy (or libpng) path for that case: :data:`AVAILABLE` says which one runs. It is decided when first
read, by importing numba (so importing the package costs nothing more): an installed numba that does not
import, as one built for another numpy refuses to, counts as none.
"""

from __future__ import annotations

import functools
import importlib.util
import threading
from typing import Callable

_lock = threading.RLock()


def __getattr__(name: str):
    """``AVAILABLE``: numba is installed and imports (read once; tests set it to pick a path)."""
    if name != "AVAILABLE":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    with _lock:
        if "AVAILABLE" not in globals():
            ok = importlib.util.find_spec("numba") is not None
            if ok:
                try:
                    import numba  # noqa: F401
                except Exception:  # installed but unusable (an ImportError, or numba's own version check)
                    ok = False
            globals()["AVAILABLE"] = ok
    return globals()["AVAILABLE"]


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

    @functools.wraps(fn)
    def call(*args):
        nonlocal kernel
        if kernel is None:
            with _lock:  # two pool threads' first frames: one dispatcher, and numba taught fma once
                if kernel is None:
                    import numba

                    _register()
                    try:
                        kernel = numba.njit(cache=True, nogil=True, boundscheck=False)(fn)
                    except RuntimeError:  # no writable cache directory: compiled in each process
                        kernel = numba.njit(cache=False, nogil=True, boundscheck=False)(fn)
        return kernel(*args)

    return call
