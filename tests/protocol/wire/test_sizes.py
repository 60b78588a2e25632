"""The image sent downsized beside its depth: the client's long edge (long_edge_to_send, downsized_hw) is one the
service's check (frame_size) accepts, for every frame size, and no larger than it needs to be."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from silica_protocol.errors import InputError
from silica_protocol.wire.sizes import MAX_DOWNSIZE, downsized_hw, frame_size, long_edge_to_send

sides = st.integers(1, 5000)


@given(sides, sides, st.integers(1, 2048))
def test_what_the_client_sends_the_service_accepts(H, W, want):
    edge = long_edge_to_send((H, W), want)
    assert min(max(H, W), want) <= edge <= max(H, W)
    assert frame_size(downsized_hw((H, W), edge), (H, W)) == (H, W)


@given(sides, sides, st.integers(1, 2048))
def test_it_sends_the_models_size_where_that_is_accepted_and_never_more_than_it_must(H, W, want):
    edge = long_edge_to_send((H, W), want)
    if edge > want and edge < max(H, W):  # raised: one pixel less is refused
        with pytest.raises(InputError, match="send depth registered to the image at the same size"):
            frame_size(downsized_hw((H, W), edge - 1), (H, W))


def test_the_examples():
    assert long_edge_to_send((480, 640), 64) == 80  # 640 / 8
    assert long_edge_to_send((480, 640), 512) == 512
    assert long_edge_to_send((480, 640), 1024) == 640  # never enlarged
    assert downsized_hw((480, 640), 80) == (60, 80) and downsized_hw((480, 640), 1000) == (480, 640)
    assert frame_size((60, 80), (480, 640)) == (480, 640)
    with pytest.raises(InputError) as e:
        frame_size((48, 64), (480, 640))  # 10x
    assert e.value.code == "shape_mismatch"
    assert MAX_DOWNSIZE == 8
