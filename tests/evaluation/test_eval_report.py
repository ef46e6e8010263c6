"""Markdown tables of protocol results."""

from sadgs.evaluation.protocols import FrameScore, ProtocolResult, QueryScore
from sadgs.evaluation.report import category_table, summary_table


def test_tables():
    result = ProtocolResult("lerf-ovs", [
        FrameScore("frame_00001", 0, [QueryScore("cup", 0.5, True, 0, 0, False), QueryScore("a|b", 0.25, False, 0, 0, False)]),
        FrameScore("frame_00002", 1, [QueryScore("cup", 1.0, True, 0, 0, False)]),
    ])
    summary = summary_table([result]).splitlines()
    assert summary[0] == ("| protocol | frames | queries | mIoU (%), query mean | loc. acc. (%), query mean "
                          "| mIoU (%), frame mean | loc. acc. (%), frame mean | pixel acc. (%) | missing |")
    # query mean (0.5 + 0.25 + 1) / 3, hits 2 of 3; frame mean (0.375 + 1) / 2, hit rates (0.5 + 1) / 2
    assert summary[2] == "| lerf-ovs | 2 | 3 | 58.33 | 66.67 | 68.75 | 75.00 | – | 0 |"
    assert summary[4].startswith("*query mean*: every labelled (frame, query) pair is one sample")
    assert "*frame mean*: the mean of the per-frame means" in summary[4] and "*scene mean*" in summary[4]
    categories = category_table(result).splitlines()
    assert categories[2] == "| cup | 2 | 75.00 | 100.00 |"
    assert categories[3] == "| a\\|b | 1 | 25.00 | 0.00 |"
