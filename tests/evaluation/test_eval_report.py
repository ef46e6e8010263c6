"""Markdown tables of protocol results."""

from sadgs.evaluation.protocols import FrameScore, ProtocolResult, QueryScore
from sadgs.evaluation.report import category_table, summary_table


def test_tables():
    result = ProtocolResult("lerf-ovs", [
        FrameScore("frame_00001", 0, [QueryScore("cup", 0.5, True, 0, 0, False), QueryScore("a|b", 0.25, False, 0, 0, False)]),
        FrameScore("frame_00002", 1, [QueryScore("cup", 1.0, True, 0, 0, False)]),
    ])
    summary = summary_table([result]).splitlines()
    assert summary[0] == "| protocol | frames | pairs | mIoU (%) | loc. acc. (%) | pixel acc. (%) | missing |"
    assert summary[2] == "| lerf-ovs | 2 | 3 | 58.33 | 66.67 | – | 0 |"
    categories = category_table(result).splitlines()
    assert categories[2] == "| cup | 2 | 75.00 | 100.00 |"
    assert categories[3] == "| a\\|b | 1 | 25.00 | 0.00 |"
