"""The link tests' shared fixture."""

from __future__ import annotations

import pytest

from silica_harness.netlink import cleanup_stale, unavailable_reason


@pytest.fixture(scope="module")
def netns():
    """Skip where namespaces cannot be made (not root, no iproute2, no veth / tbf); else clear dead runs'."""
    reason = unavailable_reason()
    if reason:
        pytest.skip(f"network namespaces unavailable: {reason}")
    cleanup_stale()
