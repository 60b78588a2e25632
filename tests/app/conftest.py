"""Fixtures of the service tests: the real app in-process (TestClient, lifespan runs) and on loopback."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_helpers import Loopback, make_settings, wait_ready

from app.main import create_app
from silica_protocol.wire import codecs


@pytest.fixture(scope="session")
def data(shared_data) -> Path:
    return shared_data


@pytest.fixture(scope="session")
def cleargrasp(data) -> dict:
    g = data / "glass_gt"
    return {"image": (g / "cleargrasp_080_rgb.jpg").read_bytes(),
            "depth": (g / "cleargrasp_080_depth_sensor_mm.png").read_bytes(),
            "intrinsics": "921,921,642,359"}


@pytest.fixture(scope="session")
def small_jpeg(data) -> bytes:
    """A real photo, small: the TUM RGB-D frame downsized to 160x120."""
    from PIL import Image

    im = Image.open(data / "rgbd" / "tum_color.png").convert("RGB").resize((160, 120))
    return codecs.encode_jpeg(np.asarray(im))


@pytest.fixture(scope="session")
def small_depth_png(data) -> bytes:
    """Its registered Kinect depth, 160x120, as a 16-bit PNG in millimetres."""
    from PIL import Image

    d = codecs.decode_depth_png16((data / "rgbd" / "tum_depth_x5000.png").read_bytes(), 5000.0)
    mm = np.nan_to_num(d * 1000.0).astype(np.uint16)
    small = np.asarray(Image.fromarray(mm).resize((160, 120), Image.NEAREST))
    return codecs.encode_depth_png16(small.astype(np.float32) / 1000.0)


@pytest.fixture(scope="module")
def client(small_pipeline):
    """The real app with the embedded model (64 px processing), lifespan running."""
    with TestClient(create_app(make_settings(), pipeline=small_pipeline)) as c:
        wait_ready(c)
        yield c


@pytest.fixture
def loopback():
    """``loopback(app)`` -> a started :class:`Loopback`; stopped after the test."""
    servers = []

    def start(app):
        srv = Loopback(app).__enter__()
        servers.append(srv)
        return srv

    yield start
    for srv in servers:
        srv.__exit__(None, None, None)
