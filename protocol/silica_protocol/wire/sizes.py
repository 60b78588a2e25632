"""How much smaller than its depth a frame's image may be sent, on both sides of the link.

A robot saves its uplink by sending the image downsized (to the model's processing size) beside a
full-size depth; the service answers at the depth's size. The service accepts it when it is the same
picture downsized, at most :data:`MAX_DOWNSIZE` times per side; :func:`long_edge_to_send` gives the client
the long edge it may send, :func:`downsized_hw` the size that long edge gives, :func:`frame_size` the
service's check. ``tests/protocol/wire/test_sizes.py`` holds the three to each other.
"""

from __future__ import annotations

from silica_protocol.errors import depth_size_mismatch

#: how much smaller than its depth an image may be sent, per side (e.g. 2048 px depth, 256 px image)
MAX_DOWNSIZE = 8


def downsized_hw(hw: tuple[int, int], long_edge: int) -> tuple[int, int]:
    """``(H, W)`` with its long edge brought down to ``long_edge`` (aspect kept, rounded down; never enlarged).

    >>> downsized_hw((480, 640), 64)
    (48, 64)
    """
    H, W = hw
    L = max(H, W)
    if long_edge <= 0 or L <= long_edge:
        return H, W
    return max(1, H * long_edge // L), max(1, W * long_edge // L)


def frame_size(image_hw: tuple[int, int], depth_hw: tuple[int, int]) -> tuple[int, int]:
    """The size a frame's outputs are at: the depth's. An image of another size is refused
    (``shape_mismatch``) unless it is the same picture downsized (each side within a pixel of the depth's
    times one factor, at most :data:`MAX_DOWNSIZE`), as a robot sends it to save its uplink.

    >>> frame_size((144, 256), (720, 1280))
    (720, 1280)
    """
    if not _accepted(image_hw, depth_hw):
        raise depth_size_mismatch(depth_hw, image_hw)
    return depth_hw[0], depth_hw[1]


def _accepted(image_hw: tuple[int, int], depth_hw: tuple[int, int]) -> bool:
    (h, w), (H, W) = image_hw, depth_hw
    if (h, w) == (H, W):
        return True
    f = w / W
    return h <= H and w <= W and f * MAX_DOWNSIZE >= 1 and abs(h - H * f) <= 1 and abs(w - W * (h / H)) <= 1


def long_edge_to_send(hw: tuple[int, int], want: int) -> int:
    """The long edge to send an image of size ``hw`` at beside a depth of that size: ``want`` (the model's
    processing size), or more where ``want`` would shrink it beyond :data:`MAX_DOWNSIZE` (a 640 px frame
    for a 64 px model goes at 80 px; :func:`frame_size` accepts what :func:`downsized_hw` makes of it).

    >>> long_edge_to_send((480, 640), 64)
    80
    """
    L = max(hw)
    edge = max(int(want), -(-L // MAX_DOWNSIZE))
    while edge < L and not _accepted(downsized_hw(hw, edge), hw):  # a rounding it refuses: a pixel more
        edge += 1
    return min(edge, L)
