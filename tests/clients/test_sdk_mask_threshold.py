"""`mask_threshold` through the SDK with no SDK code of its own: predict(mask_threshold=...) and
stream(mask_threshold=...) are the request's field, checked before anything is sent, and edge fusion on
the robot cuts the mask at the threshold the service says it used (maps.mask_threshold)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from PIL import Image

from silica_client import SilicaClient
from silica_client.stream import AsyncStream

H, W = 120, 160
EXACT = {"outputs": ["mask", "glass_prob"], "formats": {"glass_prob": "f32.zst"}}


@pytest.fixture(scope="module")
def frame(shared_data):
    """A real RGB-D frame (ClearGrasp 080) at 160x120, depth in millimetres."""
    rgb = np.asarray(Image.open(shared_data / "glass_gt" / "cleargrasp_080_rgb.jpg").convert("RGB")
                     .resize((W, H), Image.BILINEAR))
    mm = np.asarray(Image.open(shared_data / "glass_gt" / "cleargrasp_080_depth_sensor_mm.png"))
    return rgb, np.asarray(Image.fromarray(mm).resize((W, H), Image.NEAREST), dtype=np.uint16)


@pytest.fixture(scope="module")
def threshold(served, frame):
    with SilicaClient(served.url) as c:
        prob = c.predict(frame[0], image_encoding="png", **EXACT).glass_prob
    t = float(np.quantile(prob, 0.4))
    assert 0 < t < 1
    return t


def test_predict_takes_the_field_and_the_service_cuts_the_mask_there(served, frame, threshold):
    with SilicaClient(served.url) as c:
        r = c.predict(frame[0], image_encoding="png", mask_threshold=threshold, **EXACT)
        np.testing.assert_array_equal(r.mask, r.glass_prob > threshold)
        with pytest.raises(ValueError, match=r"mask_threshold.*\[bad_parameter\]"):  # refused before any I/O
            c.predict(frame[0], mask_threshold=1.0)
    assert "mask_threshold" in SilicaClient.predict.__doc__  # the field's own description, listed


def test_stream_takes_it_and_edge_fusion_thresholds_with_the_one_used(served, frame, threshold):
    rgb, mm = frame

    async def run(t, **kw):
        async with AsyncStream(served.url, depth_units="mm", outputs=["mask", "glass_prob", "fused_depth"],
                               image_encoding="png", mask_threshold=t, **kw) as s:
            assert s.server_config["mask_threshold"] == t
            s.send(rgb, mm)
            ev = await s.next_event(timeout=60)
            assert ev.ok, ev
            return ev.result

    server = asyncio.run(run(threshold, formats={"glass_prob": "f32.zst"}))
    np.testing.assert_array_equal(server.mask, server.glass_prob > threshold)
    edges = {t: asyncio.run(run(t, edge_fusion=True)) for t in (threshold, threshold / 2)}
    for t, edge in edges.items():
        maps = edge.document.maps
        assert edge.document.edge_fusion and maps.mask_threshold == t  # the service says the one it used ...
        np.testing.assert_array_equal(edge.mask, edge.glass_prob > t)  # ... and the robot cut its mask there
    assert edges[threshold / 2].mask.sum() > edges[threshold].mask.sum()
    with pytest.raises(ValueError, match=r"mask_threshold.*\[bad_parameter\]"):
        AsyncStream(served.url, mask_threshold=0.0)
