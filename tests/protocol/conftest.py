"""Fixtures of the core tests."""

from __future__ import annotations

import pytest

from silica_protocol import jit


@pytest.fixture(params=["compiled", "numpy"])
def cpu_path(request, monkeypatch):
    """The per-pixel loops compiled (the service's, with numba: the fit's sums, fusion, the units written back)
    and numpy's (an install without numba): the tests that use this fixture hold for both."""
    if request.param == "compiled" and not jit.AVAILABLE:  # the tests run on the server extra, which has it
        pytest.fail("numba does not import here: the tests need the server extra (make install-test)")
    monkeypatch.setattr(jit, "AVAILABLE", request.param == "compiled")
    return request.param
