"""The report shows each query's side-by-side figure and its 3D object large, and says how it was decoded."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from sadgs.config import preset
from sadgs.pipeline.report import write_run_report
from sadgs.run_folder import RunFolder


def test_report_shows_query_figures_full_width(tmp_path: Path) -> None:
    run = RunFolder(tmp_path / "run")
    run.save_config(preset("demo"))
    folder = run.query_dir("red mug")
    folder.mkdir(parents=True)
    for name in ("figure.png", "object.png", "frame_00001_overlay.png"):
        Image.fromarray(np.zeros((384, 512, 3), np.uint8)).save(folder / name)
    summary = {"query": "red mug", "relevancy": "scene", "temperature": 0.248, "relevancy_threshold": 0.374,
               "gaussian": {"selected": 5, "total": 10, "relevancy": 0.6}, "object": {"gaussians": 4}, "views": {}}
    (folder / "query.json").write_text(json.dumps(summary))
    report = write_run_report(run).read_text()
    assert '"red mug"** (scene relevancy, T = 0.248)' in report
    assert '<img src="query/red_mug/figure.png" width="100%"' in report
    assert '<img src="query/red_mug/object.png" width="100%"' in report and "4 Gaussians" in report
    assert "![red mug frame_00001_overlay](query/red_mug/frame_00001_overlay.png)" in report
    numbers = json.loads((run.root / "report.json").read_text())
    assert numbers["semantic"]["per_query"] == {} and numbers["semantic"]["relevancy"] is None  # nothing scored yet
