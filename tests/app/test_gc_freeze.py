"""SILICA_GC_FREEZE: once the model is ready, what is alive is out of the cyclic collector's sight, and a
full collection no longer walks the model's objects; shutdown gives them back."""

from __future__ import annotations

import gc

from fastapi.testclient import TestClient
from service_helpers import make_settings, wait_ready

from app.main import create_app


def test_the_ready_service_freezes_what_is_alive_and_unfreezes_at_shutdown(small_pipeline):
    assert gc.get_freeze_count() == 0
    objects = len(gc.get_objects())
    with TestClient(create_app(make_settings(gc_freeze=True), pipeline=small_pipeline)) as client:
        wait_ready(client)  # the load, the warm-up and the collection run in the background
        frozen = gc.get_freeze_count()
        assert frozen >= objects * 0.9  # the test session's objects, the model's and the app's
        walked = len(gc.get_objects())  # what a full collection still walks: what came after
        assert walked < objects / 10
        gc.collect()
        assert len(gc.get_objects()) <= walked + 1000 and gc.get_freeze_count() > frozen * 0.99  # still out of sight
    assert gc.get_freeze_count() == 0


def test_off_leaves_the_collector_as_it_is(small_pipeline):
    with TestClient(create_app(make_settings(gc_freeze=False), pipeline=small_pipeline)) as client:
        wait_ready(client)
        assert gc.get_freeze_count() == 0
