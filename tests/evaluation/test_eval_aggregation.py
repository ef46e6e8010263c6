"""The two headline aggregations on hand-made scores where they differ (numbers worked out by hand)."""

import pytest

from sadgs.evaluation.aggregation import mean_of_means, pooled_mean
from sadgs.evaluation.protocols import FrameScore, ProtocolResult, QueryScore


def query(category, iou, hit):
    return QueryScore(category, iou, hit, 0, 0, False)


def uneven_result() -> ProtocolResult:
    """Frame a labels three queries, frame b one."""
    return ProtocolResult("lerf-ovs", [
        FrameScore("frame_00001", 0, [query("cup", 1.0, True), query("bowl", 0.5, True), query("spoon", 0.0, False)]),
        FrameScore("frame_00002", 1, [query("cup", 0.25, False)]),
    ])


def test_query_mean_is_the_protocols_number_and_frame_mean_counts_each_frame_once():
    result = uneven_result()
    # query mean: (1 + 0.5 + 0 + 0.25) / 4 = 0.4375, hits 2 of 4
    assert result.miou == pytest.approx(0.4375) and result.localization_accuracy == pytest.approx(0.5)
    # frame mean: frame a (1 + 0.5 + 0) / 3 = 0.5, frame b 0.25 → 0.375; hit rates 2/3 and 0 → 1/3
    assert result.frame_mean() == {"miou": pytest.approx(0.375), "localization_accuracy": pytest.approx(1 / 3), "frames": 2}
    summary = result.summary()
    assert summary["aggregation"] == "query mean" and summary["pairs"] == 4
    assert summary["miou"] == pytest.approx(0.4375) and summary["frame_mean"]["miou"] == pytest.approx(0.375)
    assert result.to_dict()["summary"]["frame_mean"]["frames"] == 2


def test_frame_mean_without_localization_and_without_queries():
    closed = ProtocolResult("3d-ovs", [FrameScore("00", 0, [QueryScore("bed", 0.5, None, 0, None, False)], 0.9),
                                       FrameScore("01", 1, [])])
    assert closed.frame_mean() == {"miou": 0.5, "localization_accuracy": None, "frames": 1}
    assert ProtocolResult("lerf-ovs", []).frame_mean() == {"miou": None, "localization_accuracy": None, "frames": 0}


def test_scene_mean_and_query_mean_over_groups():
    # scene A: mIoU 0.5 over 10 queries, scene B: 0.8 over 30
    assert mean_of_means([0.5, 0.8, None]) == pytest.approx(0.65)
    assert pooled_mean([0.5, 0.8, None], [10, 30, 5]) == pytest.approx((5 + 24) / 40)
    assert pooled_mean([0.5, 0.8], [10, None]) == pytest.approx(0.5)  # a group without a count cannot be pooled
    assert mean_of_means([None]) is None and pooled_mean([0.5], [0]) is None
