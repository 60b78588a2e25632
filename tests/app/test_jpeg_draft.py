"""A JPEG is decoded at a reduced scale down to ``SILICA_JPEG_DRAFT_MARGIN`` times the model's input size, and
the default margin is the one bench/jpeg_draft.py measured inside the accuracy tolerance on every shared frame."""

from __future__ import annotations

import importlib.util
import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from app.metrics import Metrics
from app.service import Service
from app.settings import Settings
from silica_core.model.pipeline import DRAFT_MARGIN
from silica_protocol.errors import InputError
from silica_protocol.wire.codecs import decode_image
from silica_protocol.wire.options import PredictFields

ROOT = Path(__file__).resolve().parents[2]


def _jpeg(h: int, w: int) -> bytes:
    """A smooth picture (gradients and a block), as a camera's frames mostly are."""
    y, x = np.mgrid[0:h, 0:w]
    rgb = np.stack([255 * x / w, 255 * y / h, 128 + 100 * np.sin(x / 9.0) * np.cos(y / 7.0)], -1)
    rgb[h // 4:h // 2, w // 3:w // 2] = (250, 30, 60)
    buf = io.BytesIO()
    Image.fromarray(rgb.astype(np.uint8)).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


@pytest.mark.parametrize("margin, drafted", [(1.25, True), (2.0, False)])
def test_the_service_drafts_a_jpeg_down_to_its_margin(small_pipeline, margin, drafted):
    # the 64 px model: 1/2 scale of a 160x120 frame (80x60) is 1.25x its 64x48, not 2x
    data = _jpeg(120, 160)
    svc = Service(Settings(jpeg_draft_margin=margin), small_pipeline, Metrics(4))
    got = svc._decode(data, None, PredictFields.parse({"outputs": "mask"})).prepared
    full = small_pipeline.prepare(decode_image(data))
    assert got.original_size == full.original_size == (120, 160) and got.batch_key == full.batch_key
    assert torch.equal(got.tensor, full.tensor) is not drafted
    if drafted:  # a different decode of the same picture: close, not equal
        assert float((got.tensor - full.tensor).abs().mean()) * 127.5 < 2.0


def test_a_margin_below_one_is_refused(small_pipeline):
    with pytest.raises(InputError, match="at least 1"):
        small_pipeline.draft_size(480, 640, 0.5)
    with pytest.raises(ValueError):
        Settings(jpeg_draft_margin=0.9)


def test_the_default_margin_is_the_measured_one_and_the_docs_show_the_measurement():
    assert Settings().jpeg_draft_margin == DRAFT_MARGIN
    report = json.loads((ROOT / "bench" / "results" / "jpeg_draft.json").read_text())
    assert report["default_margin"] == DRAFT_MARGIN
    at_default = [r for f in report["frames"] for r in f["rows"] if r["margin"] == DRAFT_MARGIN]
    assert len(at_default) == len(report["frames"]) and all(r["within_tolerance"] for r in at_default)
    spec = importlib.util.spec_from_file_location("jpeg_draft_bench", ROOT / "bench" / "jpeg_draft.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.table(report) in (ROOT / "docs" / "benchmarks.md").read_text()
