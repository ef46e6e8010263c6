"""The report's evaluation section and report.json say which aggregation their mIoU and localization are."""

from __future__ import annotations

import json
from pathlib import Path

from sadgs.config import preset
from sadgs.evaluation.protocols import FrameScore, ProtocolResult, QueryScore
from sadgs.evaluation.run_eval import result_markdown
from sadgs.pipeline.batch_summary import scene_record
from sadgs.pipeline.report import write_run_report
from sadgs.run_folder import RunFolder


def scored_run(root: Path, drop: tuple[str, ...] = ()) -> RunFolder:
    """A run whose eval/lerf-ovs.{json,md} hold 4 queries over 2 frames (query mean 43.75%, frame mean 37.5%);
    `drop` removes summary keys, as in an eval json written before they existed."""
    run = RunFolder(root)
    run.save_config(preset("demo"))
    result = ProtocolResult("lerf-ovs", [
        FrameScore("frame_00001", 0, [QueryScore("cup", 1.0, True, 0, 0, False), QueryScore("bowl", 0.5, True, 0, 0, False),
                                      QueryScore("spoon", 0.0, False, 0, 0, False)]),
        FrameScore("frame_00002", 1, [QueryScore("cup", 0.25, False, 0, 0, False)]),
    ])
    data = {"protocol": "lerf-ovs", "relevancy": "canonical", **result.to_dict()}
    for key in drop:
        del data["summary"][key]
    (run.root / "eval").mkdir(parents=True)
    (run.root / "eval" / "lerf-ovs.json").write_text(json.dumps(data))
    (run.root / "eval" / "lerf-ovs.md").write_text(result_markdown(result, "all", 1.0))
    return run


def test_report_labels_the_query_mean_and_the_frame_mean(tmp_path: Path) -> None:
    run = scored_run(tmp_path / "run")
    report = write_run_report(run).read_text()
    evaluation = report[report.index("## Evaluation"):]
    assert ("Headline (`report.json`, lerf-ovs): mIoU 43.75% and localization 50.00%, the query mean over 4 queries "
            "(labelled (frame, query) pairs)") in evaluation
    assert "scene mean" in evaluation
    assert "| mIoU (%), query mean | loc. acc. (%), query mean | mIoU (%), frame mean | loc. acc. (%), frame mean |" in evaluation
    assert "| lerf-ovs | 2 | 4 | 43.75 | 50.00 | 37.50 | 33.33 | – | 0 |" in evaluation
    numbers = json.loads((run.root / "report.json").read_text())
    assert numbers["semantic"]["queries"] == 4 and numbers["semantic"]["aggregation"] == "query mean"
    assert numbers["eval"]["lerf-ovs"]["frame_mean"] == {"miou": 0.375, "localization_accuracy": 1 / 3, "frames": 2}
    record = scene_record("complete", numbers=numbers)  # what `sadgs batch` reads from report.json
    assert (record["miou"], record["loc_acc"], record["queries"]) == (0.4375, 0.5, 4)


def test_report_reads_an_eval_json_from_before_the_aggregation_keys(tmp_path: Path) -> None:
    run = scored_run(tmp_path / "run", drop=("aggregation", "frame_mean"))
    write_run_report(run)
    semantic = json.loads((run.root / "report.json").read_text())["semantic"]
    assert (semantic["miou"], semantic["queries"], semantic["aggregation"]) == (0.4375, 4, "query mean")
