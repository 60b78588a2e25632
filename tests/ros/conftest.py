"""Fixtures of the ROS tests: the embedded model at a small processing size and the real app on loopback."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from ros_helpers import PROCESSING

from silica_harness.loopback import LoopbackServer

#: the node package's pure-Python modules (silica_ros.sync, .settings) are tested without rclpy
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "clients" / "ros2"))


@pytest.fixture(scope="session")
def ros_pipeline():
    from silica_core.model.pipeline import SilicaPipeline

    return SilicaPipeline.from_pretrained(device="cpu", processing_resolution=PROCESSING)


@pytest.fixture(scope="module")
def served(ros_pipeline):
    from app.main import create_app
    from app.settings import Settings

    app = create_app(Settings(warmup=False, access_log=False, log_level="warning"), pipeline=ros_pipeline)
    with LoopbackServer(app) as srv:
        yield srv
