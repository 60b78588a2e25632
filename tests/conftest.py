"""Shared fixtures: the real sample data beside the checkout and the embedded default pipeline."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from model_cache import default_pipeline

REPO = Path(__file__).resolve().parents[1]

# The hundreds of apps the tests start in this process (and the servers they spawn) leave the collector
# alone: gc.freeze's full collection at start-up takes a few hundred ms with the test session's heap.
# tests/app/test_gc_freeze.py turns it on and checks it.
os.environ.setdefault("SILICA_GC_FREEZE", "false")


def _shared_data() -> Path:
    env = os.environ.get("SILICA_SHARED_DATA")
    if env:
        return Path(env)
    return REPO.parent / "shared" / "data"


SHARED_DATA = _shared_data()


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not (SHARED_DATA / "manifest.json").exists():
        raise FileNotFoundError(f"real sample data not found at {SHARED_DATA}; set SILICA_SHARED_DATA")
    return SHARED_DATA


@pytest.fixture(scope="session")
def manifest(shared_data) -> dict:
    return json.loads((shared_data / "manifest.json").read_text())


@pytest.fixture(scope="session")
def pipeline():
    """The embedded default model on CPU, loaded once per test session (per process: tests/model_cache.py)."""
    return default_pipeline()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def small_pipeline():
    """The default model processing at 64 px: same code path, a fraction of the CPU time."""
    return default_pipeline(processing_resolution=64)
