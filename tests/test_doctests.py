"""Every docstring example in silica_core and silica_protocol runs (a 0 m depth counted as valid fails one of them)."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import silica_core
import silica_protocol

MODULES = sorted(m.name for pkg in (silica_protocol, silica_core)
                 for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."))


def test_the_examples_are_found():
    found = sum(doctest.DocTestFinder().find(importlib.import_module(name)) != [] for name in MODULES)
    assert found >= 1 and "silica_protocol.maths.geometry" in MODULES


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed in {name}"
