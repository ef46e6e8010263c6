"""summary.json/md and the mIoU chart of `sadgs batch`, from scene records with known numbers."""

from __future__ import annotations

import json

import pytest
from PIL import Image

from sadgs.pipeline.batch_summary import scene_record, write_summary


def numbers(miou: float, psnr: float, **stages: float) -> dict:
    return {"stages": stages, "geometry": {"psnr": psnr}, "semantic": {"miou": miou, "loc_acc": miou / 2}}


def test_summary_means_over_complete_scenes_and_lists_errors(tmp_path):
    scenes = {
        "a": scene_record("complete", numbers=numbers(0.5, 20.0, geometry=10.0, priors=2.0, **{"eval-lerf-ovs": 1.0}), attempts=1),
        "b": scene_record("complete", numbers=numbers(0.7, 24.0, geometry=30.0), attempts=2),
        "c": scene_record("failed", error="scenes[2] (c): data /x: scene folder not found (fix its data path in the manifest)"),
        "d": scene_record("interrupted", attempts=1),
    }
    summary = write_summary(tmp_path, tmp_path / "suite.yaml", scenes)
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    assert summary["scenes"]["a"] == {"status": "complete", "error": None, "miou": 0.5, "loc_acc": 0.25, "psnr": 20.0,
                                           "seconds": 13.0, "stages": {"geometry": 10.0, "priors": 2.0, "eval-lerf-ovs": 1.0},
                                           "attempts": 1, "skipped": False, "run": None}
    mean = summary["mean"]
    assert mean["miou"] == pytest.approx(0.6) and mean["loc_acc"] == pytest.approx(0.3) and mean["psnr"] == pytest.approx(22.0)
    assert mean["seconds"] == pytest.approx(21.5) and (mean["complete"], mean["failed"]) == (2, 1)
    table = (tmp_path / "summary.md").read_text()
    assert "| a | complete | 50.0 | 25.0 | 20.00 | 10.0 | 2.0 | – | – | 1.0 | 13.0 |" in table
    assert "| **mean** | 2 complete | 60.0 | 30.0 | 22.00 |" in table
    assert "- **c** (failed, 0 attempts): scenes[2] (c): data /x: scene folder not found" in table
    assert "| d | interrupted |" in table and "![per-scene mIoU](summary_miou.png)" in table
    chart = Image.open(tmp_path / "summary_miou.png")
    assert chart.size[0] >= 800 and chart.size[1] >= 600
