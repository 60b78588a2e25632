"""Fixtures of the client tests: a contract server, the real app in-process and on loopback."""

from __future__ import annotations

import pytest
from client_helpers import ContractServer, make_app

from silica_harness.loopback import LoopbackServer


@pytest.fixture
def contract_server():
    return ContractServer()


@pytest.fixture(scope="module")
def served(small_pipeline):
    """One real app on loopback for a test module (64 px processing: fast, same code path)."""
    with LoopbackServer(make_app(small_pipeline)) as srv:
        yield srv


@pytest.fixture(scope="session")
def data_dir(shared_data):
    return shared_data
