"""silica_protocol.ros.pairing: one-to-one nearest-stamp matching within the slop, and the nearest camera info."""

from __future__ import annotations

import pytest

from silica_protocol.ros.pairing import nearest, pair_by_stamp

MS = 1_000_000


def test_each_frame_gets_its_nearest_partner_within_the_slop():
    color = [("c0", 0), ("c1", 100 * MS), ("c2", 200 * MS), ("c3", 300 * MS)]
    depth = [("d0", 4 * MS), ("d1", 98 * MS), ("d2", 260 * MS), ("d3", 301 * MS)]
    p = pair_by_stamp(color, depth, 20 * MS)
    assert p.pairs == [("c0", "d0", 4 * MS), ("c1", "d1", 2 * MS), ("c3", "d3", 1 * MS)]
    assert p.unpaired_color == ["c2"] and p.unpaired_depth == ["d2"]


def test_a_partner_is_never_taken_twice_and_the_closer_claim_wins():
    # d0 is within the slop of both; c1 is nearer to it, so c0 gets nothing rather than stealing it
    p = pair_by_stamp([("c0", 0), ("c1", 30 * MS)], [("d0", 25 * MS)], 40 * MS)
    assert p.pairs == [("c1", "d0", 5 * MS)] and p.unpaired_color == ["c0"] and p.unpaired_depth == []
    # two depth frames near one colour frame: the nearer is paired, the other left over
    p = pair_by_stamp([("c", 100)], [("far", 130), ("near", 90)], 50)
    assert p.pairs == [("c", "near", 10)] and p.unpaired_depth == ["far"]


def test_slop_is_inclusive_and_order_of_input_does_not_matter():
    p = pair_by_stamp([("c1", 200), ("c0", 100)], [("d1", 210), ("d0", 90)], 10)
    assert p.pairs == [("c0", "d0", 10), ("c1", "d1", 10)]
    assert pair_by_stamp([("c", 0)], [("d", 11)], 10).pairs == []
    assert pair_by_stamp([], [("d", 0)], 10).unpaired_depth == ["d"]
    with pytest.raises(ValueError, match="slop must be >= 0"):
        pair_by_stamp([], [], -1)


def test_nearest_camera_info():
    stamps = [10, 20, 40]
    assert [nearest(stamps, s) for s in (0, 10, 14, 15, 16, 35, 100)] == [0, 0, 0, 0, 1, 2, 2]
    assert nearest([], 5) == -1


@pytest.mark.parametrize("offset, paired", [(50 * MS, True), (50 * MS + 1, False), (-50 * MS, True),
                                            (-50 * MS - 1, False)])
def test_both_edges_of_the_slop_window(offset, paired):
    p = pair_by_stamp([("c", 10**9)], [("d", 10**9 + offset)], 50 * MS)
    assert p.pairs == ([("c", "d", abs(offset))] if paired else [])
    assert p.unpaired_depth == ([] if paired else ["d"])
