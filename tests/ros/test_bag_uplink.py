"""``silica bag --url`` streams with the SDK's default uplink (``uplink="auto"``); ``--uplink fixed`` sends whole
frames. The round trip through a served model is tests/ros/test_ros_bag.py's."""

from __future__ import annotations

import argparse

import pytest

from silica_client.ros.backend import ServiceBackend
from silica_core.cli import bag


def parsed(*extra: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    bag.configure(p)
    return p.parse_args(["in", "out", "--color", "/c", "--depth", "/d", "--info", "/i", "--url", "http://h:1", *extra])


def test_the_bag_streams_with_the_sdks_default_uplink_unless_told():
    assert parsed().uplink == "auto"
    assert bag._backend(parsed(), ("fused_depth",))._config["uplink"] == "auto"
    assert bag._backend(parsed("--uplink", "fixed"), ("fused_depth",))._config["uplink"] == "fixed"
    with pytest.raises(SystemExit):
        parsed("--uplink", "lossy")
    assert ServiceBackend("http://h:1")._config["uplink"] == "auto"
